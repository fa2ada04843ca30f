"""CLI commands of the fleet area: ``stiffbayes fleet ...``.

- ``stiffbayes fleet import STORE.db [...] --store URL --serial SN [--model M] [--controller V] [--site S]``
- ``stiffbayes fleet list --store URL [--model M]``

plus the population commands (``simulate``, ``fit``, ``prior``, ``report``) of
:mod:`stiffbayes.cli.fleet_population` when it is there (its ``add_commands(app)`` adds
them to this group). Nothing here imports a database driver or JAX until a command runs.
A fleet store URL is ``postgresql://[user@]host[:port]/dbname``; the password comes
from the URL, ``PGPASSWORD`` or ``~/.pgpass`` (:mod:`stiffbayes.fleet.store_pg`).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["register", "fleet_app"]

fleet_app = typer.Typer(help="Fleets of robots: a shared PostgreSQL store of their campaigns.", no_args_is_help=True,
                        add_completion=False)

_URL_HELP = "the fleet store: postgresql://[user@]host[:port]/dbname (password: PGPASSWORD or ~/.pgpass)"


@fleet_app.command("import")
def import_cmd(
    stores: List[Path] = typer.Argument(..., help="SQLite campaign stores of one robot"),
    store: str = typer.Option(..., "--store", help=_URL_HELP),
    serial: str = typer.Option(..., "--serial", help="the robot's serial number (its name in the fleet)"),
    model: Optional[str] = typer.Option(None, "--model", help="the robot model (default: the campaign's robot, e.g. ur5)"),
    controller: Optional[str] = typer.Option(None, "--controller", help="the controller's software version"),
    site: Optional[str] = typer.Option(None, "--site", help="where the robot stands"),
) -> None:
    """Import SQLite campaign stores into a fleet store (importing one twice adds nothing)."""
    from stiffbayes.fleet.import_sqlite import import_sqlite
    from stiffbayes.fleet.store_pg import RobotIdentity, locate

    loc = locate(store)
    robot = RobotIdentity(serial, model, controller, site)
    for path in stores:
        r = import_sqlite(path, loc, robot=robot)
        typer.echo(f"{path}: {r.status} as campaign {r.campaign!r} of robot {r.serial} "
                   f"({r.n_experiments} measured experiments, {r.n_readings} readings)")


@fleet_app.command("list")
def list_cmd(
    store: str = typer.Option(..., "--store", help=_URL_HELP),
    model: Optional[str] = typer.Option(None, "--model", help="only robots of this model"),
) -> None:
    """List the campaigns of a fleet store with their robot (a resume names one: ?campaign=NAME)."""
    from stiffbayes.fleet.store_pg import FleetStore

    with FleetStore.connect(store) as fleet:
        df = fleet.campaigns(model=model)
    typer.echo(f"{'campaign':<36} {'serial':<14} {'model':<8} {'site':<10} {'started (UTC)':<19} {'status':<9} {'exps':>5} {'readings':>8}")
    for r in df.itertuples(index=False):
        typer.echo(f"{r.name:<36} {r.serial:<14} {r.model:<8} {r.site or '-':<10} {r.started:%Y-%m-%d %H:%M:%S} "
                   f"{r.status or '-':<9} {r.n_measured:>5} {r.n_readings:>8}")


def _add_population_commands() -> None:
    # the population commands live in their own module (another area of work); added if present
    if importlib.util.find_spec("stiffbayes.cli.fleet_population") is not None:
        from stiffbayes.cli import fleet_population

        fleet_population.add_commands(fleet_app)


def register(app: typer.Typer) -> None:
    """Add the ``fleet`` command group to the ``stiffbayes`` app."""
    _add_population_commands()
    app.add_typer(fleet_app, name="fleet")
