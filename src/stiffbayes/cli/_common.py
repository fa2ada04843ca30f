"""Helpers shared by the CLI modules: parsing vectors, printing JSON."""

from __future__ import annotations

import json
import math

import numpy as np
from typer.core import TyperCommand

from stiffbayes.errors import ConfigurationError

__all__ = ["OneLineCommand", "parse_vector", "print_json", "to_jsonable"]


def parse_vector(text: str, name: str, *, n: int | None = None, deg: bool = False) -> np.ndarray:
    """Parse ``"0.1,0.2,..."`` (commas and/or spaces) into a float64 array (rad if ``deg``)."""
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ConfigurationError(f"option {name}: cannot parse {text!r} as numbers") from None
    if n is not None and values.size != n:
        raise ConfigurationError(f"option {name}: expected {n} values, got {values.size}")
    if not np.all(np.isfinite(values)):
        raise ConfigurationError(f"option {name}: values must be finite")
    return np.deg2rad(values) if deg else values


def to_jsonable(obj):
    """Convert arrays/NumPy scalars recursively to JSON-ready Python objects (NaN -> None)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return to_jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def print_json(obj) -> None:
    """Print ``obj`` as indented JSON on stdout."""
    print(json.dumps(to_jsonable(obj), indent=2))


class OneLineCommand(TyperCommand):
    """A command whose usage errors (bad option, missing value) are one-line errors (exit 2).

    ``cli.main`` already turns usage errors into one line; this keeps them one line
    also when a command is invoked through typer's test runner or another entry point.
    """

    def parse_args(self, ctx, args):
        try:
            return super().parse_args(ctx, args)
        except Exception as exc:
            if hasattr(exc, "format_message") and getattr(exc, "exit_code", None) == 2:
                raise ConfigurationError(f"stiffbayes {self.name}: {exc.format_message()}") from None
            raise
