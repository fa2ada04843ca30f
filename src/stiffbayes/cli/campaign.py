"""CLI commands of the campaign area: campaign run/resume/export, report, demo.

- ``stiffbayes campaign run --config campaign.toml [--store S] [--dry-run] [--armed] [--allow-driver M:F]``
- ``stiffbayes campaign resume STORE [--armed] [--allow-driver M:F | --rig RIG.toml]``
- ``stiffbayes campaign export STORE --out data.csv``
- ``stiffbayes report post.nc|store.db --out report.html``

(STORE: a file, or a fleet store URL ``postgresql://...?campaign=NAME``, for resume,
export and report alike.)
- ``stiffbayes demo [--seed S] [--out DIR] [--realistic]``

Errors a user can cause end in one line on stderr with exit status 2 (``cli.main``).
A store never names code to run: resume, report and export refuse a store whose rig
names a driver that is not installed (or a raw ``module:callable`` not allowed on the
command line, :mod:`stiffbayes.hardware.drivers`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional
from urllib.parse import urlsplit

import typer

from stiffbayes.errors import ConfigurationError

__all__ = ["register", "print_summary"]

campaign_app = typer.Typer(help="Run, resume and export stiffness campaigns.", no_args_is_help=True, add_completion=False)


def print_summary(result_or_posterior, *, prob: float = 0.95, target: float | None = None, echo=typer.echo) -> None:
    """Print the per-joint summary table (k in Nm/rad, interval at ``prob``)."""
    post = getattr(result_or_posterior, "posterior", result_or_posterior)
    df = post.summary(prob, warn=False)
    echo(f"{'joint':>5} {'median [Nm/rad]':>16} {'ci low':>12} {'ci high':>12} {'±rel':>8}  identified")
    for r in df.itertuples(index=False):
        mark = ""
        if target is not None and r.identified:
            mark = "  ok" if r.rel_halfwidth <= target else "  > target"
        echo(f"{r.joint:>5} {r.median:>16.5g} {r.ci_low:>12.5g} {r.ci_high:>12.5g} {100 * r.rel_halfwidth:>7.1f}%  "
             f"{'yes' if r.identified else 'no (prior)'}{mark}")
    for w in df.attrs.get("warnings", []):
        echo(f"warning: {w}")


def _echo_err(msg: str) -> None:
    typer.echo(msg, err=True)


_ALLOW_HELP = ("a raw 'module:callable' force-rig driver the rig names, allowed to be imported (a driver under "
               "development; installed drivers are named by their entry point); repeatable")


def _check_store(path) -> None:
    """Refuse a campaign store naming a driver nobody installed or allowed (imports nothing)."""
    from stiffbayes.campaign.backends import check_store_drivers

    if not isinstance(path, Path):  # a fleet store location: it opens itself (or says what is missing)
        check_store_drivers(path)
        return
    try:
        with open(path, "rb") as f:
            is_store = f.read(16) == b"SQLite format 3\x00"
    except OSError:
        return  # the command names the missing file itself
    if is_store:
        check_store_drivers(path)


def _store_location(store):
    """A store file (Path) or, for a ``postgresql://`` URL, a fleet store location (:func:`stiffbayes.fleet.store_pg.locate`)."""
    if store is None or not isinstance(store, str):
        return store
    if "://" in store:
        from stiffbayes.fleet.store_pg import locate

        return locate(store)
    return Path(store)


def _finish(result, prob: float) -> None:
    typer.echo(f"campaign {result.strategy}: {result.n_experiments} experiments, stopped: {result.stopped_reason}, "
               f"target ±{100 * result.target:g}% {'reached' if result.reached_target else 'NOT reached'} ({result.wall_s:.1f} s)")
    if result.unexcitable:
        typer.echo("joints the rig cannot excite (prior only): " + ", ".join(str(j + 1) for j in result.unexcitable))
    print_summary(result, prob=prob, target=result.target)
    typer.echo(f"store: {result.store_path}")


@campaign_app.command("run")
def run_cmd(
    config: Path = typer.Option(..., "--config", help="campaign TOML (rig, [campaign], [simulation], store) or a rig TOML"),
    store: Optional[str] = typer.Option(None, "--store", help="store file, or a fleet store URL postgresql://...?serial=SN "
                                        "(default: the config's 'store')"),
    strategy: Optional[str] = typer.Option(None, "--strategy", help="adaptive | random | offline | thesis | oracle | plan | batched"),
    criterion: Optional[str] = typer.Option(None, "--criterion", help="A | D | worst | eig | task"),
    target: Optional[float] = typer.Option(None, "--target", help="relative half-width to reach (0.10 = ±10 %)"),
    max_experiments: Optional[int] = typer.Option(None, "--max-experiments", help="budget of measured experiments"),
    seed: Optional[int] = typer.Option(None, "--seed", help="seed of the proposals"),
    dry_run: bool = typer.Option(False, "--dry-run", help="print the planned motions without moving anything"),
    armed: bool = typer.Option(False, "--armed", help="allow a real robot to move (asks for confirmation)"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show the progress bar"),
    report: Optional[Path] = typer.Option(None, "--report", help="also write the HTML report here"),
    allow_driver: Optional[List[str]] = typer.Option(None, "--allow-driver", help=_ALLOW_HELP),
) -> None:
    """Run a new campaign from a config file into its store."""
    from stiffbayes.campaign.hardware_session import dry_run as _dry_run
    from stiffbayes.campaign.hardware_session import run_campaign
    from stiffbayes.campaign.loop import as_campaign_config

    cfg = as_campaign_config(config)
    if dry_run:
        over = {k: v for k, v in dict(strategy=strategy, criterion=criterion, max_experiments=max_experiments, seed=seed).items() if v is not None}
        if over:
            import dataclasses

            cfg = dataclasses.replace(cfg, settings=cfg.settings.replace(**over))
        _dry_run(cfg, out=typer.echo)
        return
    if store is None and isinstance(cfg.store, str) and urlsplit(cfg.store).password is not None:
        raise ConfigurationError(f"{config}: key 'store': no password in a campaign file; give it in PGPASSWORD or ~/.pgpass")
    result = run_campaign(cfg, _store_location(store if store is not None else cfg.store), strategy=strategy, criterion=criterion, target=target, max_experiments=max_experiments, seed=seed,
                          armed=armed, progress=progress, out=_echo_err, allow_drivers=tuple(allow_driver or ()))
    _finish(result, cfg.settings.prob)
    if report is not None:
        from stiffbayes.campaign.report import write_report

        typer.echo(f"report: {write_report(result, report)}")


@campaign_app.command("resume")
def resume_cmd(
    store: str = typer.Argument(..., help="the campaign store (a file, or a fleet store URL postgresql://...?campaign=NAME)"),
    armed: bool = typer.Option(False, "--armed", help="allow a real robot to move (asks for confirmation)"),
    max_experiments: Optional[int] = typer.Option(None, "--max-experiments", help="raise the budget"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show the progress bar"),
    report: Optional[Path] = typer.Option(None, "--report", help="also write the HTML report here"),
    allow_driver: Optional[List[str]] = typer.Option(None, "--allow-driver", help=_ALLOW_HELP),
    rig: Optional[Path] = typer.Option(None, "--rig", help="the rig (or campaign) TOML the campaign was run with: allows "
                                       "the raw 'module:callable' force rig it declares, if the store's is the same"),
) -> None:
    """Resume a killed or stopped campaign from its store (no completed reading is lost)."""
    from stiffbayes.campaign.hardware_session import resume_campaign
    from stiffbayes.campaign.store_schema import StoreError

    loc = _store_location(store)
    if isinstance(loc, Path) and not loc.is_file():
        raise StoreError(f"{store}: store file not found")
    result = resume_campaign(loc, armed=armed, progress=progress, out=_echo_err, max_experiments=max_experiments,
                             allow_drivers=tuple(allow_driver or ()), rig=rig)
    _finish(result, 0.95)
    if report is not None:
        from stiffbayes.campaign.report import write_report

        typer.echo(f"report: {write_report(result, report)}")


@campaign_app.command("export")
def export_cmd(
    store: str = typer.Argument(..., help="the campaign store (a file, or a fleet store URL postgresql://...?campaign=NAME)"),
    out: Path = typer.Option(..., "--out", help="table to write (.csv or .parquet); the sidecar .toml goes beside it"),
) -> None:
    """Export the measurement table (DESIGN §7) of a store, with its sidecar."""
    loc = _store_location(store)
    _check_store(loc)
    from stiffbayes.campaign.export import export_table

    table, side = export_table(loc, out)
    typer.echo(f"wrote {table} and {side}")


def report_cmd(
    source: str = typer.Argument(..., help="posterior .nc file, campaign store, or fleet store URL postgresql://...?campaign=NAME"),
    out: Path = typer.Option(..., "--out", help="HTML file to write"),
    store: Optional[str] = typer.Option(None, "--store", help="the campaign store of a .nc posterior (poses, history, data): "
                                        "a file or a fleet store URL"),
    prob: float = typer.Option(0.95, "--prob", help="probability of the credible intervals"),
    title: Optional[str] = typer.Option(None, "--title", help="report title"),
) -> None:
    """Write the self-contained HTML report of a posterior or a campaign store."""
    source, store = _store_location(source), _store_location(store)
    for p in (source, store):
        if p is not None:
            _check_store(p)
    from stiffbayes.campaign.report import write_report

    typer.echo(f"wrote {write_report(source, out, store=store, prob=prob, title=title)}")


def demo_cmd(
    seed: int = typer.Option(0, "--seed", help="seed of the hidden truth, the noise and the proposals"),
    out: Path = typer.Option(Path("demo-out"), "--out", help="folder for store.db, posterior.nc, report.html"),
    max_experiments: int = typer.Option(40, "--max-experiments", help="budget of experiments"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show the progress bar"),
    realistic: bool = typer.Option(False, "--realistic", help="simulate a real robot: harmonic-drive curves, lost motion, "
                                   "compliant links, fixture and load errors, drift, outliers (stiffbayes.hardware.sim_effects)"),
) -> None:
    """Adaptive campaign on a simulated UR5 with a laser tracker until ±10 % (or 40 experiments)."""
    from stiffbayes.campaign.loop import DEMO_DESCRIPTION, demo_config, run_campaign
    from stiffbayes.campaign.report import write_report

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    store = out / "store.db"
    for suffix in ("", "-wal", "-shm"):
        p = Path(str(store) + suffix)
        if p.exists():
            p.unlink()
    cfg = demo_config(seed, max_experiments=max_experiments, realistic=realistic)
    typer.echo(DEMO_DESCRIPTION)
    if realistic:
        typer.echo("realistic simulator: " + ", ".join(sorted(cfg.simulation.get("effects", {})))
                   + " (the estimator still assumes ideal springs; the truth printed below is the curves' middle slope K2)")
    result = run_campaign(cfg, store, progress=progress, out=_echo_err)
    _finish(result, 0.95)
    post_path = result.posterior.to_netcdf(out / "posterior.nc")
    rep = write_report(result, out / "report.html", title="stiffbayes demo: adaptive campaign on a simulated UR5",
                       truth=cfg.simulation["k_true"])
    typer.echo("simulated truth (hidden from the estimator) [Nm/rad]: " + ", ".join(f"{k:.4g}" for k in cfg.simulation["k_true"]))
    typer.echo(f"wrote {store}, {post_path}, {rep} in {time.perf_counter() - t0:.1f} s")


def register(app: typer.Typer) -> None:
    """Add the campaign commands to the ``stiffbayes`` app."""
    app.add_typer(campaign_app, name="campaign")
    app.command("report")(report_cmd)
    app.command("demo")(demo_cmd)
