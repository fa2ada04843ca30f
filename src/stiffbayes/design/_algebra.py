"""Small dense algebra of the design criteria: packed quadratic forms and unrolled Cholesky.

The linearised criteria need traces and log-determinants of millions of small M×M
SPD matrices (M = rows of one experiment's readings) per design call; LAPACK per
matrix is far slower than these trace-time unrolled, elementwise-batched forms.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["pairs", "pack", "packed_quadratic", "packed_inverse_logdet", "spd_inverse_logdet"]


def pairs(m: int) -> list[tuple[int, int]]:
    """Index pairs (a, b), a <= b, of the packed upper triangle of an m×m matrix."""
    return [(a, b) for a in range(m) for b in range(a, m)]


def pack(mats) -> np.ndarray:
    """Symmetric (..., n, n) -> packed upper triangles (K, ...), K = n(n+1)/2."""
    n = mats.shape[-1]
    iu, ju = np.triu_indices(n)
    return np.moveaxis(np.asarray(mats)[..., iu, ju], -1, 0)


def packed_quadratic(h, v):
    r"""Quadratic forms h_a Q_s h_bᵀ for every row pair (a ≤ b), shape (P, S, X).

    ``h`` (X, M, n); ``v`` (K, S) the packed upper triangles of S symmetric n×n
    matrices Q_s. With f_{ab,ij} = h_ai h_bj + h_aj h_bi (i < j), h_ai h_bi (i = j),
    h_a Q h_bᵀ = Σ_{i≤j} f_{ab,ij} Q_ij: one matrix product (P·X, K) @ (K, S)
    for all candidates and draws at once.
    """
    m, n = h.shape[-2], h.shape[-1]
    iu, ju = np.triu_indices(n)
    off = jnp.asarray((iu != ju).astype(np.float64))
    hi, hj = h[..., iu], h[..., ju]  # (X, M, K)
    feats = jnp.stack([hi[:, a] * hj[:, b] + off * hi[:, b] * hj[:, a] for a, b in pairs(m)], 0)  # (P, X, K)
    return jnp.einsum("pxk,ks->psx", feats, v)


def packed_inverse_logdet(entries: dict, m: int):
    """Inverse (packed dict) and log-determinant of SPD matrices given by their entries.

    ``entries[(a, b)]`` (a <= b) are arrays of one batch shape. A trace-time unrolled
    Cholesky S = L Lᵀ, then S⁻¹ = L⁻ᵀ L⁻¹: elementwise over the batch, far faster
    than per-matrix LAPACK calls for millions of small (M×M) systems.
    """
    el = {}
    for j in range(m):
        acc = entries[(j, j)]
        for k in range(j):
            acc = acc - el[(j, k)] ** 2
        d = jnp.sqrt(acc)
        el[(j, j)] = d
        for i in range(j + 1, m):
            acc = entries[(j, i)]
            for k in range(j):
                acc = acc - el[(i, k)] * el[(j, k)]
            el[(i, j)] = acc / d
    logdet = 2.0 * sum(jnp.log(el[(i, i)]) for i in range(m))
    li = {}
    for i in range(m):
        li[(i, i)] = 1.0 / el[(i, i)]
        for j in range(i):
            acc = el[(i, j)] * li[(j, j)]
            for k in range(j + 1, i):
                acc = acc + el[(i, k)] * li[(k, j)]
            li[(i, j)] = -acc / el[(i, i)]
    inv = {}
    for a, b in pairs(m):
        acc = li[(b, a)] * li[(b, b)]
        for k in range(b + 1, m):
            acc = acc + li[(k, a)] * li[(k, b)]
        inv[(a, b)] = acc
    return inv, logdet


def spd_inverse_logdet(s):
    """Inverse and log-determinant of SPD matrices (..., M, M) (dense in, dense out)."""
    m = s.shape[-1]
    inv, logdet = packed_inverse_logdet({(a, b): s[..., a, b] for a, b in pairs(m)}, m)
    rows = [jnp.stack([inv[(min(a, b), max(a, b))] for b in range(m)], -1) for a in range(m)]
    return jnp.stack(rows, -2), logdet
