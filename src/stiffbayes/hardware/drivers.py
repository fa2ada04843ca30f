"""Plug-in drivers (force rigs, instruments), looked up by name among installed entry points.

A rig file names a driver by its entry-point name::

    [hardware.force_rig]
    driver = "fake-ur-force-rig"     # an entry point of the group "stiffbayes.drivers"
    host = "127.0.0.2"               # the other keys are passed to it

A driver is installed code: a package registers it in its ``pyproject.toml``
(``[project.entry-points."stiffbayes.drivers"] my-rig = "my_pkg.rig:MyRig"``) and
:func:`resolve_driver` finds it through :func:`importlib.metadata.entry_points`.
stiffbayes registers its own (:func:`list_drivers`).

Data never names code. A raw ``"module:callable"`` in a rig file (a driver under
development, not yet a package) is imported only when the caller passes it in
``allow`` — the command line's ``--allow-driver module:callable`` (or the rig file
given again with ``--rig`` on resume); a store, a table or a sidecar never allows one
(:func:`check_stored_drivers`). Nothing here imports anything before the name is
accepted.
"""

from __future__ import annotations

import importlib
import re
from importlib import metadata

from stiffbayes.errors import ConfigurationError

__all__ = [
    "GROUP",
    "is_raw_spec",
    "check_driver_syntax",
    "list_drivers",
    "check_driver",
    "resolve_driver",
    "driver_names",
    "check_stored_drivers",
]

#: the entry-point group of stiffbayes drivers
GROUP = "stiffbayes.drivers"

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")
_IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
_RAW = re.compile(rf"{_IDENT}(\.{_IDENT})*:{_IDENT}(\.{_IDENT})*")


def is_raw_spec(name) -> bool:
    """True for a raw ``"module:callable"`` spec (not an entry-point name)."""
    return isinstance(name, str) and ":" in name


def check_driver_syntax(name, where: str) -> str:
    """``name`` if it is an entry-point name or a well-formed ``"module:callable"``; imports nothing.

    Raises ConfigurationError naming ``where`` and the key otherwise.
    """
    if isinstance(name, str) and (_NAME.fullmatch(name) or _RAW.fullmatch(name)):
        return name
    raise ConfigurationError(f"{where}: key 'driver' must be the name of an installed driver (entry-point group "
                             f"{GROUP!r}: {', '.join(list_drivers()) or 'none installed'}), got {name!r}")


def list_drivers() -> dict[str, str]:
    """The installed drivers: entry-point name -> its target ``"module:attr"`` (sorted by name).

    The package's own (``pyproject.toml``): ``fake-ur-force-rig``
    (:class:`stiffbayes.testing.fake_ur.PlantForceRig`, the fake controller's force rig),
    ``serial`` (:class:`stiffbayes.hardware.serial_sensor.SerialSensor`), the network
    trackers and the force meters ``ur-wrist-ft``, ``ati-netft``, ``modbus-loadcell``
    (:mod:`stiffbayes.hardware.force_meters`).
    """
    return {ep.name: ep.value for ep in sorted(metadata.entry_points(group=GROUP), key=lambda e: e.name)}


def _installed(where: str, name: str) -> str:
    names = list_drivers()
    hint = ", ".join(names) if names else "none: is stiffbayes installed (pip install -e .)?"
    return (f"{where}: driver {name!r} is not an installed driver (installed: {hint}; a driver package registers one "
            f"in the entry-point group {GROUP!r})")


def check_driver(name, where: str, *, allow=()) -> str:
    """Accept a driver name without importing anything; returns how it resolves.

    Returns ``"entry point"`` for an installed entry-point name, ``"allowed"`` for a raw
    ``"module:callable"`` listed in ``allow`` (the caller's explicit permission).

    Raises
    ------
    ConfigurationError
        One line naming ``where`` and the driver: a raw spec not in ``allow`` (data never
        names code), an entry-point name nobody installed, a malformed name.
    """
    check_driver_syntax(name, where)
    if is_raw_spec(name):
        if name in tuple(allow):
            return "allowed"
        raise ConfigurationError(f"{where}: driver {name!r} names code to import (a raw 'module:callable'); it is imported "
                                 f"only when allowed on the command line (--allow-driver {name}, or the rig file that names "
                                 "it given again with --rig); installed drivers are named by their entry point "
                                 f"({', '.join(list_drivers()) or 'none installed'})")
    if name not in list_drivers():
        raise ConfigurationError(_installed(where, name))
    return "entry point"


def resolve_driver(name, where: str, *, allow=()):
    """The driver object (a class or factory) a rig names: :func:`check_driver`, then load it.

    An entry-point name loads its entry point; a raw spec (only when in ``allow``) is
    imported with :func:`importlib.import_module`. Raises ConfigurationError (one line,
    naming ``where``) when the name is refused or its code cannot be imported.
    """
    how = check_driver(name, where, allow=allow)
    try:
        if how == "entry point":
            ep = next(iter(metadata.entry_points(group=GROUP, name=name)))
            return ep.load()
        mod, _, attr = name.partition(":")
        obj = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj
    except (ImportError, AttributeError, ValueError) as exc:
        raise ConfigurationError(f"{where}: cannot load driver {name!r} ({exc})") from None


def driver_names(hardware) -> list[tuple[str, object]]:
    """Every ``driver`` key of a ``[hardware]`` table: (its table, the name) pairs.

    ``[hardware.force_rig]``, ``[hardware.force_meter]``, ``[hardware.sensor]`` and
    ``[hardware.sensors.<name>]`` (the instruments' tables) are looked at; nothing is validated or imported.
    """
    out = []
    if not isinstance(hardware, dict):
        return out
    tables = [("[hardware.force_rig]", hardware.get("force_rig")), ("[hardware.force_meter]", hardware.get("force_meter")),
              ("[hardware.sensor]", hardware.get("sensor"))]
    sensors = hardware.get("sensors")
    if isinstance(sensors, dict):
        tables += [(f"[hardware.sensors.{k}]", v) for k, v in sensors.items()]
    for label, t in tables:
        if isinstance(t, dict) and "driver" in t:
            out.append((label, t["driver"]))
    return out


def check_stored_drivers(hardware, where: str, *, recorded=()) -> None:
    """Refuse a stored ``[hardware]`` table whose drivers are not installed entry points.

    For the commands that read a store without driving its rig (report, export): they
    resolve nothing, and they refuse a store naming a driver nobody installed or a raw
    ``"module:callable"`` the campaign was not run with (``recorded``: the raw specs the
    store says ``--allow-driver`` allowed when it was created; that record never allows
    anything to be imported — resume asks for the permission again).

    Raises ConfigurationError (one line naming ``where``, the table and the driver).
    """
    for label, name in driver_names(hardware):
        w = f"{where} {label}"
        if is_raw_spec(name) and name in tuple(recorded):
            check_driver_syntax(name, w)
            continue
        check_driver(name, w)
