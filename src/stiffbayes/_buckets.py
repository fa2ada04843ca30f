"""Bucket sizes: pad a batch to one of a few lengths so that XLA compiles few executables.

Every distinct array shape that reaches a jitted function is a compilation (seconds
each on a CPU), and the persistent cache keeps one executable per shape. A campaign
grows its data one experiment at a time, a candidate pool shrinks after the safety
filter, a report maps a grid: padding each such batch to the next power of two
(at least ``minimum``) turns dozens of shapes into a handful. Padded rows repeat a
real row, so every padded computation is finite, and the caller slices them off.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bucket", "pad_rows"]

#: the smallest bucket: below it, padding costs nothing measurable
MIN_BUCKET = 64
#: batches larger than this keep their own size (padding them could cost up to 2x the
#: work, and such batches are few: a throughput benchmark, a dense dexterity map)
MAX_BUCKET = 16384


def bucket(n: int, minimum: int = MIN_BUCKET, maximum: int | None = MAX_BUCKET) -> int:
    """The bucket of a batch of ``n`` rows: the next power of two >= max(n, minimum), or
    ``n`` itself above ``maximum`` (:data:`MAX_BUCKET`; None: always a power of two)."""
    n = max(int(n), 1)
    if maximum is not None and n > maximum:
        return n
    m = max(n, int(minimum))
    return 1 << (m - 1).bit_length()


def pad_rows(x, size: int):
    """``x`` (N, ...) padded to ``size`` rows by repeating its last row (NumPy in, NumPy out)."""
    x = np.asarray(x)
    n = x.shape[0]
    if n == size:
        return x
    if n == 0:
        raise ValueError("pad_rows: cannot pad an empty batch")
    if n > size:
        raise ValueError(f"pad_rows: {n} rows do not fit a bucket of {size}")
    return np.concatenate([x, np.broadcast_to(x[-1:], (size - n,) + x.shape[1:])], axis=0)
