"""The optional compiled CPU kernel of ``jacobian_base`` (an XLA FFI target).

``stiffbayes.kinematics._kinematics_cpu`` is built from ``_kinematics_cpu.cc`` at install time
(``setup.py``) when a C++17 compiler and jaxlib's FFI headers are present. It computes
the same chain as the pure-JAX core of :mod:`stiffbayes.kinematics.chain`, with the same
formulas in the same order (the two agree to a few ulp; tests: 1e-14), about three
times faster on a CPU: XLA compiles the structure-of-arrays core into many small
kernels, one per elementwise step, with the intermediate rows going through memory,
while the C++ loop keeps a block of 64 configurations in registers and L1.

It is used only for the forward value on the CPU backend; derivatives (``jax.jvp``,
``jax.grad``) and other backends use the pure-JAX core. ``STIFFBAYES_NATIVE=0`` in the
environment disables it (for comparisons and for tests of the fallback).
"""

from __future__ import annotations

import functools
import os

import jax

TARGET = "stiffbayes_jacobian_base"
MAX_JOINTS = 16  # the kernel's fixed-size buffers; larger chains use the JAX core


@functools.cache
def available() -> bool:
    """Whether the compiled kernel is built, enabled and registered with XLA (once per process)."""
    if os.environ.get("STIFFBAYES_NATIVE", "1").strip() in ("0", "false", "no", "off"):
        return False
    try:
        from stiffbayes.kinematics import _kinematics_cpu
    except ImportError:
        return False
    jax.ffi.register_ffi_target(TARGET, _kinematics_cpu.jacobian_base_handler(), platform="cpu")
    return True


def jacobian_base_call(q, offsets, a, a_rz, t):
    """J (..., 6, n) from the compiled kernel: q (..., n), offsets (n,), a, a_rz (n+1, 4), t (n+1, 3).

    Unbatched chain constants only (kinematics wraps this in a custom_vmap that sends
    batched robots to the JAX core).
    """
    out = jax.ShapeDtypeStruct(q.shape[:-1] + (6, q.shape[-1]), q.dtype)
    return jax.ffi.ffi_call(TARGET, out)(q, offsets, a, a_rz, t)
