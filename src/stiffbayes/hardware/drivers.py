"""Plug-in drivers named in a rig file (force rigs, instruments)."""

from __future__ import annotations

import importlib

from stiffbayes.errors import ConfigurationError


def _resolve(spec: str, where: str):
    mod, _, attr = spec.partition(":")
    try:
        obj = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise ConfigurationError(f"{where}: cannot import driver {spec!r} ({exc})") from None
    return obj

