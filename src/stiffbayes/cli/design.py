"""CLI command of the design area: ``stiffbayes design``.

``stiffbayes design post.nc --rig rig.toml [--n-candidates N] [--criterion A|D|eig|worst|worst_rel|task]
[--seed S] [--n-draws S] [--no-refine] [--json]`` reads a posterior (netCDF written by
:meth:`stiffbayes.inference.posterior.Posterior.to_netcdf`) and a rig (:func:`stiffbayes.campaign.rig.load_rig`),
and prints the next experiment :func:`stiffbayes.design.proposals.next_experiment` proposes: the
pose (rad and deg), the load, the score and why. A posterior whose fit had the nuisance
terms ``loads`` or ``fixture`` is designed with them marginalised (the linearised
criteria; :mod:`stiffbayes.design.criteria`). Bad input ends in one line on stderr
and exit status 2.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from stiffbayes.cli._common import OneLineCommand, print_json
from stiffbayes.errors import ConfigurationError

__all__ = ["register", "design_command"]

CRITERION_CHOICES = ("A", "D", "eig", "worst", "worst_rel", "task")


def _positive_int(value: int, name: str) -> int:
    if value < 1:
        raise ConfigurationError(f"option {name}: must be a positive integer, got {value}")
    return int(value)


def _fmt(v, digits: int) -> str:
    return "[" + ", ".join(f"{x:.{digits}f}" for x in np.asarray(v)) + "]"


def design_command(
    posterior: str = typer.Argument(..., help="Posterior netCDF file (stiffbayes fit ... --out post.nc)."),
    rig: str = typer.Option(..., "--rig", help="Rig TOML: robot, sensors, load cases, safety envelope (examples/rig_sim.toml)."),
    n_candidates: int = typer.Option(2000, "--n-candidates", help="Random safe poses to score (each with every load case)."),
    criterion: str = typer.Option("A", "--criterion", help="A | D | eig | worst | worst_rel | task."),
    seed: int = typer.Option(0, "--seed", help="Seed of the candidate poses and the draw subset."),
    n_draws: int = typer.Option(64, "--n-draws", help="Posterior draws the linearised criteria average over."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Polish the best candidates by gradient through the kinematics."),
    as_json: bool = typer.Option(False, "--json", help="Print the proposal as JSON."),
) -> None:
    """Propose the next experiment (pose and load) from a posterior and a rig."""
    from stiffbayes.campaign.rig import load_rig
    from stiffbayes.design.proposals import next_experiment
    from stiffbayes.inference.draws_file import read_design_draws
    from stiffbayes.inference.models import LOAD_FACTOR_SD

    if criterion not in CRITERION_CHOICES:
        raise ConfigurationError(f"option --criterion: must be one of {', '.join(CRITERION_CHOICES)}, got {criterion!r}")
    n_candidates = _positive_int(n_candidates, "--n-candidates")
    n_draws = _positive_int(n_draws, "--n-draws")
    if seed < 0:
        raise ConfigurationError(f"option --seed: must be >= 0, got {seed}")
    the_rig = load_rig(rig)
    draws, fixture, nuisance = read_design_draws(Path(posterior))  # without ArviZ: the design needs only the draws
    n = the_rig.robot.n_joints
    if draws.shape[1] != n:
        raise ConfigurationError(f"{posterior}: the posterior has {draws.shape[1]} joints but the rig's robot {the_rig.robot.name!r} has {n}")
    if draws.shape[0] < 2:
        raise ConfigurationError(f"{posterior}: the posterior has {draws.shape[0]} draw(s); the design needs at least 2")
    linear = criterion != "eig"  # the fit's nuisance terms are marginalised by the linearised criteria
    prop = next_experiment(draws, the_rig, criterion=criterion, n_candidates=n_candidates, n_draws=n_draws, seed=seed, refine=refine,
                           load_sd=LOAD_FACTOR_SD if linear and "loads" in nuisance else 0.0, fixture=fixture if linear else None)
    if as_json:
        out = prop.to_dict()
        out.update({"posterior": str(posterior), "rig": str(rig), "load_label": prop.load.label, "seed": seed})
        print_json(out)
        return
    typer.echo(f"next experiment (criterion {criterion}, {prop.n_candidates} candidate poses x {the_rig.n_loads} load cases{', refined' if prop.refined else ''}):")
    typer.echo(f"  q [rad]: {_fmt(prop.q, 5)}")
    typer.echo(f"  q [deg]: {_fmt(np.rad2deg(prop.q), 2)}")
    typer.echo(f"  load {prop.load_index} {prop.load_name!r}: {prop.load.label}")
    typer.echo(f"  score: {prop.score:.6g}")
    typer.echo(f"  why: {prop.why}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to ``app``."""
    app.command("design", cls=OneLineCommand)(design_command)
