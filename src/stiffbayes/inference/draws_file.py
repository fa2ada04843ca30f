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

__all__ = ["read_log_k_draws", "read_design_draws"]


def read_log_k_draws(path) -> np.ndarray:
    """All draws of log k of a posterior file, shape (S, n), S = chains × draws.

    The same array, in the same order, as ``Posterior.from_netcdf(path).log_k_draws()``.
    """
    return read_design_draws(path)[0]


def read_design_draws(path) -> tuple[np.ndarray, np.ndarray | None, tuple]:
    """What the design needs of a posterior file: (log k (S, n), δg (S, p) or None, nuisance terms).

    δg are the fixture draws of a fit with the ``fixture`` term, as
    ``Posterior.from_netcdf(path).fixture_draws()``; the nuisance terms are the fit's
    (``info["nuisance"]``), so the design marginalises what the fit had.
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
            info = _info(group.attrs["stiffbayes"])
            fz = group.variables.get("fixture")
            z = None if fz is None or fz.ndim != 3 else np.asarray(fz[...], dtype=np.float64)
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - h5py/h5netcdf raise several types for a bad file
        raise DataError(f"{path}: not a posterior netCDF file ({type(exc).__name__})") from None
    sd = info.get("fixture_sd")
    fixture = None
    if z is not None and isinstance(sd, list) and len(sd) == z.shape[-1]:
        fixture = z.reshape(-1, z.shape[-1]) * np.asarray(sd, dtype=np.float64)[None, :]
    nuisance = info.get("nuisance")
    return a.reshape(-1, a.shape[-1]), fixture, tuple(str(t) for t in nuisance) if isinstance(nuisance, list) else ()


def _info(attr) -> dict:
    """The ``info`` of the file's ``stiffbayes`` attribute (JSON), {} where unreadable."""
    import json

    try:
        meta = json.loads(attr if isinstance(attr, str) else bytes(attr).decode())
    except (TypeError, ValueError):
        return {}
    info = meta.get("info") if isinstance(meta, dict) else None
    return info if isinstance(info, dict) else {}
