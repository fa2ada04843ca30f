"""CLI commands of the kinematics area: robots, fk, jacobian, dexterity."""

from __future__ import annotations

import typer

from ..robots import list_robots, load_robot

__all__ = ["register"]


def robots() -> None:
    """List the built-in robots with their joint count and source."""
    for name in list_robots():
        r = load_robot(name)
        typer.echo(f"{name:10s} {r.n_joints} joints  payload {r.payload_max:g} kg  {r.source.split(';')[0][:70]}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to ``app``."""
    app.command("robots")(robots)
