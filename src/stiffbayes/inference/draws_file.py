"""The log k draws of a posterior file, read without ArviZ (for commands that need only them).

``stiffbayes design`` needs the draws of log k and nothing else of a posterior; reading
them through :meth:`stiffbayes.inference.posterior.Posterior.from_netcdf` imports ArviZ
(with SciPy's statistics and matplotlib, about a second of a warm command). The file is
netCDF-4 (HDF5) as :meth:`~stiffbayes.inference.posterior.Posterior.to_netcdf` writes it:
group ``posterior``, variable ``log_k`` (chain, draw, joint), attribute ``stiffbayes``.
h5netcdf (already the package's netCDF engine) reads that group directly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stiffbayes.errors import DataError

__all__ = ["read_log_k_draws"]


def read_log_k_draws(path) -> np.ndarray:
    """All draws of log k of a posterior file, shape (S, n), S = chains × draws.

    The same array, in the same order, as ``Posterior.from_netcdf(path).log_k_draws()``.
    """
    import h5netcdf

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: file not found")
    try:
        with h5netcdf.File(path, "r") as f:
            group = f.groups.get("posterior")
            if group is None or "stiffbayes" not in group.attrs:
                raise DataError(f"{path}: not a stiffbayes posterior (no 'stiffbayes' attribute in the posterior group)")
            var = group.variables.get("log_k")
            if var is None or tuple(var.dimensions[:2]) != ("chain", "draw") or var.ndim != 3:
                raise DataError(f"{path}: the posterior group has no log_k (chain, draw, joint) variable")
            a = np.asarray(var[...], dtype=np.float64)
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - h5py/h5netcdf raise several types for a bad file
        raise DataError(f"{path}: not a posterior netCDF file ({type(exc).__name__})") from None
    return a.reshape(-1, a.shape[-1])
