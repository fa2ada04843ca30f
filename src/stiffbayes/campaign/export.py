"""The measurement table out of a campaign store: CSV or Parquet plus its sidecar (DESIGN §7).

:func:`export_table` reads a store (without its session lock: a running campaign may
go on writing) and writes the good readings of its measured experiments,
:meth:`stiffbayes.campaign.store.CampaignStore.readings_table`, through
:func:`stiffbayes.data.table.write_table` (validated, atomic).
"""

from __future__ import annotations

from pathlib import Path

from stiffbayes.campaign.store import open_campaign_store

__all__ = ["export_table"]


def export_table(store_path, out) -> tuple[Path, Path]:
    """Write a store's measurement table (CSV or Parquet by suffix) and its sidecar.

    Parameters
    ----------
    store_path : the campaign store: a file, or a store location object (a campaign of a
        fleet store on PostgreSQL, :func:`stiffbayes.campaign.store.open_campaign_store`)
    out : the table path (``.csv`` or ``.parquet``); the sidecar TOML goes beside it
        (``data.csv`` -> ``data.toml``, :func:`stiffbayes.data.sidecar.sidecar_path`).

    Written by :func:`stiffbayes.data.table.write_table` (validated, atomic). The ``sigma``
    column is left out when no reading has one. An experiment whose load a force meter
    measured has the measured wrench in ``fx_N .. mz_Nm`` and, when any has one, the
    table carries ``sd_fx_N .. sd_mz_Nm`` (0 for a load taken at its nominal wrench;
    :meth:`~stiffbayes.campaign.store.CampaignStore.readings_table`). Returns (table path,
    sidecar path).
    """
    from stiffbayes.data import table as _data
    from stiffbayes.data.sidecar import Meta
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import load_from_dict
    from stiffbayes.mechanics.sensors import sensor_from_dict

    where = str(store_path)
    with open_campaign_store(store_path, create=False) as store:
        frame, sidecar = store.readings_table()
    if frame["sigma"].isna().all():
        frame = frame.drop(columns=["sigma"])
    robot = load_robot(sidecar["robot"])
    sensors = {
        name: sensor_from_dict(table, n_joints=robot.n_joints, where=f"{where}: campaign sensor {name!r}")
        for name, table in sidecar["sensors"].items()
    }
    loads = {name: load_from_dict(table, where=f"{where}: {name}") for name, table in sidecar.get("loads", {}).items()}
    meta = Meta(robot=robot, robot_ref=sidecar["robot"], sensors=sensors, loads=loads, source=None)
    return _data.write_table(_data.Dataset(frame=frame.reset_index(drop=True), meta=meta), out)
