"""CLI commands of the fleet's population model (added to ``stiffbayes fleet`` by :mod:`stiffbayes.cli.fleet`).

- ``stiffbayes fleet simulate --robots 12 --out DIR [--age N --loss 0.15 --years 3] [--store URL]``
- ``stiffbayes fleet fit --model ur5 --store DIR|STORE.db|URL [...] --out population.nc``
- ``stiffbayes fleet prior --model ur5 (--population population.nc | --store ...) --out prior.toml``
- ``stiffbayes fleet wear --store ... [--drop 0.05]``
- ``stiffbayes fleet report --store ... [--population population.nc] --out fleet.html``

``--store`` is repeatable: SQLite campaign stores, folders of them (a simulated fleet's
folder with its ``fleet.json``), or a fleet store URL ``postgresql://...``. Errors a user
can cause end in one line with exit status 2 (``cli.main``); every file is written
atomically (nothing half-written).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

__all__ = ["add_commands"]

_STORE_HELP = "campaign stores: SQLite files, folders of them, or a fleet store URL postgresql://... (repeatable)"


def _records(stores, model):
    from stiffbayes.errors import DataError
    from stiffbayes.fleet.population import load_records

    recs = load_records(list(stores), model=model)
    if not recs:
        raise DataError(f"no finished campaign{' of model ' + repr(model) if model else ''} in {', '.join(map(str, stores))}")
    return recs


def _fit(stores, model, which, chains, samples, warmup, seed):
    from stiffbayes.fleet.population import fit_population

    return fit_population(_records(stores, model), model=model, which=which, num_chains=chains, num_samples=samples,
                          num_warmup=warmup, seed=seed)


def _print_population(pop, echo=typer.echo) -> None:
    import numpy as np

    s = pop.summary()
    echo(f"population of {len(pop.robot_ids)} {pop.model} robots (NUTS, {pop.info.get('divergences', 0)} divergences, "
         f"max r_hat {pop.info.get('r_hat_max', float('nan')):.3f})")
    echo(f"{'joint':>5} {'e^mu [Nm/rad]':>14} {'95% low':>11} {'95% high':>11} {'tau':>7} {'new robot ±sd':>14}")
    for r in s.itertuples(index=False):
        echo(f"{r.joint:>5} {np.exp(r.mu):>14.5g} {np.exp(r.mu_low):>11.5g} {np.exp(r.mu_high):>11.5g} {r.tau:>7.3f} "
             f"{100 * np.sqrt(np.expm1(r.pred_sd**2)):>13.1f}%")


def simulate_cmd(
    robots: int = typer.Option(12, "--robots", help="robots to draw from the hidden population"),
    out: Path = typer.Option(..., "--out", help="folder of the SQLite stores and of fleet.json (the truth)"),
    store: Optional[str] = typer.Option(None, "--store", help="a fleet store URL postgresql://... to run the campaigns into instead "
                                        "(run again, it keeps the campaigns finished there and resumes the others)"),
    seed: int = typer.Option(0, "--seed", help="seed of the population, the robots and the noise"),
    spread: float = typer.Option(0.15, "--spread", help="relative spread of k between robots"),
    age: int = typer.Option(0, "--age", help="how many robots age (the first N)"),
    loss: float = typer.Option(0.15, "--loss", help="stiffness an aged joint loses over --years (fraction)"),
    years: float = typer.Option(3.0, "--years", help="simulated years between the first and the last campaign"),
    visits: Optional[int] = typer.Option(None, "--visits", help="campaigns per robot over [0, years] (default 2 with --age, else 1)"),
    joint: Optional[int] = typer.Option(None, "--joint", help="the aged joint, 1-based (default: random per robot)"),
    target: float = typer.Option(0.10, "--target", help="each campaign's relative half-width target"),
    max_experiments: int = typer.Option(60, "--max-experiments", help="each campaign's budget"),
    final_method: str = typer.Option("laplace", "--final-method", help="laplace (fast) | nuts"),
) -> None:
    """Simulate a fleet: robots drawn from a hidden population (some ageing), their campaigns into stores."""
    from stiffbayes.fleet.simulate import simulate_fleet

    man = simulate_fleet(out, n_robots=robots, seed=seed, spread=spread, n_aged=age, loss=loss, years=years, visits=visits, aged_joint=joint,
                         target=target, max_experiments=max_experiments, final_method=final_method, store_url=store, progress=typer.echo)
    typer.echo(f"{len(man['campaigns'])} campaigns of {robots} robots; truth in {Path(out) / 'fleet.json'}")


def fit_cmd(
    store: List[str] = typer.Option(..., "--store", help=_STORE_HELP),
    model: Optional[str] = typer.Option(None, "--model", help="the robot model (e.g. ur5); required when the stores hold several"),
    out: Path = typer.Option(..., "--out", help="the population posterior (netCDF)"),
    which: str = typer.Option("first", "--which", help="first (each robot as delivered) | latest | all"),
    chains: int = typer.Option(4, "--chains"),
    samples: int = typer.Option(2000, "--samples"),
    warmup: int = typer.Option(1000, "--warmup"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Fit the population model log k_{r,j} ~ N(mu_j, tau_j^2) (NUTS) to the robots' campaigns."""
    pop = _fit(store, model, which, chains, samples, warmup, seed)
    path = pop.to_netcdf(out)
    _print_population(pop)
    typer.echo(f"population posterior -> {path}")


def prior_cmd(
    out: Path = typer.Option(..., "--out", help="the [prior] TOML of a new robot"),
    model: Optional[str] = typer.Option(None, "--model", help="the robot model (e.g. ur5)"),
    population: Optional[Path] = typer.Option(None, "--population", help="a population posterior written by 'fleet fit'"),
    store: Optional[List[str]] = typer.Option(None, "--store", help=_STORE_HELP + "; fitted here when no --population"),
    inflate: float = typer.Option(1.0, "--inflate", help="multiply the prior's sd (>= 1: a robot may be unlike its fleet)"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Write the predictive prior of a new robot of the model: the prior table a campaign TOML (or data.toml) reads."""
    from stiffbayes._io import atomic_write_text
    from stiffbayes.errors import ConfigurationError
    from stiffbayes.fleet.population import PopulationPosterior, _model_key

    if not inflate >= 1.0:
        raise ConfigurationError(f"argument '--inflate': must be >= 1, got {inflate!r}")
    if population is not None:
        pop = PopulationPosterior.from_netcdf(population)
        if model is not None and _model_key(pop.model) != _model_key(model):
            raise ConfigurationError(f"{population}: a population of {pop.model!r}, not {model!r}")
    elif store:
        pop = _fit(store, model, "first", 4, 1000, 1000, seed)
    else:
        raise ConfigurationError("fleet prior: give --population FILE or --store ...")
    atomic_write_text(out, pop.prior_toml(inflate=inflate))
    _print_population(pop)
    typer.echo(f"prior of a new {pop.model} -> {out}")


def wear_cmd(
    store: List[str] = typer.Option(..., "--store", help=_STORE_HELP),
    model: Optional[str] = typer.Option(None, "--model"),
    population: Optional[Path] = typer.Option(None, "--population", help="a population posterior (for the z against the fleet)"),
    drop: float = typer.Option(0.05, "--drop", help="the relative drop a flag is about"),
    prob: float = typer.Option(0.95, "--prob", help="posterior probability above which a drop is flagged"),
) -> None:
    """Print every robot's joints against their own history; flagged: P(drop > --drop) > --prob."""
    from stiffbayes.fleet.population import PopulationPosterior
    from stiffbayes.fleet.wear import wear_table

    pop = PopulationPosterior.from_netcdf(population) if population is not None else None
    wt = wear_table(_records(store, model), pop, drop=drop, prob=prob)
    typer.echo(f"{'robot':<20} {'joint':>5} {'campaigns':>9} {'k latest':>11} {'drop':>7} {'P(drop>f)':>9}  flag")
    for r in wt.itertuples(index=False):
        typer.echo(f"{r.robot_id:<20} {r.joint:>5} {r.n_campaigns:>9} {r.k_latest:>11.5g} {100 * r.drop_median:>6.1f}% {r.p_drop:>9.3f}  "
                   f"{'FLAG' if r.flagged else ''}")
    typer.echo(f"{int(wt.flagged.sum())} joint(s) flagged (drop > {100 * drop:g} % with probability > {prob:g})")


def report_cmd(
    out: Path = typer.Option(..., "--out", help="the HTML report"),
    store: List[str] = typer.Option(..., "--store", help=_STORE_HELP),
    model: Optional[str] = typer.Option(None, "--model"),
    population: Optional[Path] = typer.Option(None, "--population", help="a population posterior (default: fitted here)"),
    drop: float = typer.Option(0.05, "--drop"),
    prob: float = typer.Option(0.95, "--prob"),
    title: Optional[str] = typer.Option(None, "--title"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """The fleet report: forest plot of every robot and joint on the population band, trends, wear flags."""
    from stiffbayes.fleet.population import PopulationPosterior, fit_population, select_records
    from stiffbayes.fleet.report import write_fleet_report

    recs = _records(store, model)
    if population is not None:
        pop = PopulationPosterior.from_netcdf(population)
    elif len(select_records(recs)) >= 2:
        pop = fit_population(recs, model=model, seed=seed)
    else:
        pop = None
    path = write_fleet_report(recs, out, pop, drop=drop, prob=prob, title=title)
    typer.echo(f"fleet report -> {path}")


def add_commands(app: typer.Typer) -> None:
    """Add simulate, fit, prior, wear and report to the ``fleet`` group."""
    app.command("simulate")(simulate_cmd)
    app.command("fit")(fit_cmd)
    app.command("prior")(prior_cmd)
    app.command("wear")(wear_cmd)
    app.command("report")(report_cmd)
