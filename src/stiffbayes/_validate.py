"""Small argument checks shared by the modules (one-line errors naming the argument)."""

from __future__ import annotations

import jax
import numpy as np

from stiffbayes.errors import ConfigurationError

__all__ = ["as_finite_array", "check_last_dim", "device_array", "is_traced", "vector3"]


def is_traced(*xs) -> bool:
    """Whether any leaf of ``xs`` is a JAX tracer (inside jit/vmap/grad: no value checks then)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def device_array(x, dtype=None):
    """``x`` as a JAX array, as ``jnp.asarray(x, dtype)``, without compiling anything.

    ``jnp.asarray`` of a NumPy value stages a one-operation program per shape and dtype
    (~10 ms each in a fresh process, even from the compilation cache); a model, robot or
    design built from files does dozens. For a concrete value this copies it with
    ``jax.device_put`` instead (same dtype: x64 is on); a JAX array or tracer goes
    through ``jnp.asarray``.
    """
    if isinstance(x, jax.Array):
        return jax.numpy.asarray(x, dtype=dtype)
    return jax.device_put(np.asarray(x, dtype=dtype))


def vector3(x, name: str, where: str) -> np.ndarray:
    """``x`` as a finite float64 3-vector, or a one-line ConfigurationError naming ``where`` and ``name``."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{where}: argument {name!r} is not numeric") from None
    if arr.shape != (3,):
        raise ConfigurationError(f"{where}: argument {name!r} must be a 3-vector, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigurationError(f"{where}: argument {name!r} has a non-finite value")
    return arr


def as_finite_array(x, name: str, *, ndim_min: int = 0) -> np.ndarray:
    """Return ``x`` as a float64 array, refusing NaN/inf and non-numeric input.

    Only for concrete (non-traced) inputs at API edges; traced JAX values pass through
    the pure functions unchecked.
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"argument {name!r}: not a numeric array ({exc})") from None
    if arr.ndim < ndim_min:
        raise ConfigurationError(f"argument {name!r}: expected at least {ndim_min} dimension(s), got a scalar")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ConfigurationError(f"argument {name!r}: non-finite value at index {bad}")
    return arr


def check_last_dim(arr: np.ndarray, n: int, name: str) -> None:
    """Refuse an array whose last dimension is not ``n``."""
    if arr.ndim == 0 or arr.shape[-1] != n:
        got = "a scalar" if arr.ndim == 0 else f"shape {arr.shape}"
        raise ConfigurationError(f"argument {name!r}: last dimension must be {n}, got {got}")
