r"""The campaign report: one self-contained HTML file (figures embedded as PNG).

:func:`write_report` renders, for a posterior (a :class:`~stiffbayes.inference.posterior.Posterior`
or its netCDF file) and optionally the campaign store it came from:

1. the per-joint summary: median, the equal-tailed credible interval at ``prob``
   (0.95) and its relative half-width (k_hi − k_lo) / (2 k_med), the campaign's
   stopping quantity; r_hat, ESS, identified flag;
2. each joint's posterior of k (histogram of the draws) with its interval;
3. the interval half-width of every joint against the number of experiments (the
   Laplace updates the campaign stored), with the target;
4. the chosen poses and loads: TCP positions coloured by load, and a table of the
   experiments with why each was chosen;
5. the dexterity map (seed 000 §5.2.1, :mod:`stiffbayes.kinematics.dexterity`: k_F(J_N)⁻¹ over
   joints 2 and 3 with the others at the thesis's values) with the poses' (q2, q3)
   on it, each coloured by its own k_F⁻¹;
6. diagnostics (r_hat, ESS, divergences, warnings) and the refused motions;
7. "Does the model fit the data?": the fit's model checks
   (:mod:`stiffbayes.inference.checks`: verdict, χ² p-values, Pareto k̂, outliers,
   diagnosis) and the standardized residuals against experiment index, load magnitude
   and each joint's gravity torque;
8. the measurement table (DESIGN §7).

Everything is embedded (``data:image/png;base64``); the file needs no network and no
other file. A store alone can be given: the newest stored posterior is used (or a
Laplace fit of its measurement table when none is stored).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from stiffbayes.errors import ConfigurationError, DataError

__all__ = ["write_report", "report_html", "load_source"]

_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1150px;color:#222;background:#fff}
h1{font-size:26px;margin-bottom:4px} h2{font-size:20px;border-bottom:2px solid #3b6ea8;padding-bottom:3px;margin-top:34px}
table{border-collapse:collapse;font-size:13px;margin:8px 0} th,td{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#e8eef6} td.l,th.l{text-align:left} tr.ok td{background:#e6f4e6} tr.no td{background:#fbe9e7}
.meta{color:#555;font-size:14px} .warn{color:#a33} img{max-width:100%;border:1px solid #ddd;margin:6px 0}
.scroll{max-height:420px;overflow:auto;border:1px solid #ddd}
"""


# ----------------------------------------------------------------- sources
def _is_sqlite(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(16) == b"SQLite format 3\x00"
    except OSError:
        return False


def _store_arg(store):
    """A store argument as given: None, a store location object (a campaign of a fleet
    store, which opens itself: :func:`stiffbayes.campaign.store.open_campaign_store`), or a path."""
    if store is None or _is_location(store):
        return store
    return Path(store)


def _is_location(x) -> bool:
    return hasattr(x, "open") and hasattr(x, "session")


def load_source(source, store=None):
    """Resolve a report source into (posterior, store or None).

    ``source``: a Posterior, a CampaignResult, a ``.nc`` path, a store path, or a store
    location object (a campaign of a fleet store on PostgreSQL); ``store`` likewise.
    """
    from stiffbayes.inference.posterior import Posterior

    if hasattr(source, "posterior") and hasattr(source, "store_path"):  # CampaignResult
        return source.posterior, _store_arg(source.store_path if store is None else store)
    if isinstance(source, Posterior):
        return source, _store_arg(store)
    if _is_location(source):
        return _posterior_from_store(source), source
    if not isinstance(source, (str, os.PathLike)):
        raise ConfigurationError(f"argument 'source': expected a Posterior, a .nc file or a store, got {type(source).__name__}")
    p = Path(source)
    if not p.is_file():
        raise DataError(f"{p}: file not found")
    if _is_sqlite(p):
        return _posterior_from_store(p), p
    return Posterior.from_netcdf(p), _store_arg(store)


def _posterior_from_store(path):
    from stiffbayes.campaign.store import open_campaign_store
    from stiffbayes.inference.posterior import Posterior

    with open_campaign_store(path, create=False) as st:
        fits = [f for f in st.fits() if f["posterior"] is not None or f["posterior_path"]]
        frame, side = st.readings_table()
    fits.sort(key=lambda f: (f["step"], f["method"] != "laplace", f["created"]))
    if fits:
        f = fits[-1]
        if f["posterior"] is not None:
            with tempfile.TemporaryDirectory() as d:
                nc = Path(d) / "posterior.nc"
                nc.write_bytes(f["posterior"])
                post = Posterior.from_netcdf(nc)
            return post
        return Posterior.from_netcdf(f["posterior_path"])
    if len(frame) == 0:
        raise DataError(f"{path}: the store holds no measured experiment and no posterior to report")
    from stiffbayes.data.sidecar import Meta
    from stiffbayes.data.table import Dataset
    from stiffbayes.inference.fits import fit
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.sensors import sensor_from_dict

    robot = load_robot(side["robot"])
    sensors = {k: sensor_from_dict(v, n_joints=robot.n_joints, where=f"{path}: sensor {k!r}") for k, v in side["sensors"].items()}
    ds = Dataset(frame=frame, meta=Meta(robot=robot, robot_ref=side["robot"], sensors=sensors))
    return fit(ds, method="laplace", progress=False)


# ----------------------------------------------------------------- figures
def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _figure(w, h):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), layout="constrained")


def _fig_posteriors(post, summ, prob, truth=None) -> str:
    k = post.k_draws()
    n = k.shape[1]
    cols = 3 if n > 4 else n
    rows = int(np.ceil(n / cols))
    fig = _figure(3.6 * cols, 2.6 * rows)
    for j in range(n):
        ax = fig.add_subplot(rows, cols, j + 1)
        r = summ.iloc[j]
        x = k[:, j]
        lo, hi = np.quantile(x, [0.002, 0.998])
        ax.hist(x[(x >= lo) & (x <= hi)], bins=50, color="#7aa6d6" if r["identified"] else "#c9c9c9", edgecolor="none")
        ax.axvspan(r["ci_low"], r["ci_high"], color="#f4a261", alpha=0.25, label=f"{100 * prob:.0f}% interval")
        ax.axvline(r["median"], color="#1d3557", lw=1.6, label="median")
        if truth is not None:
            ax.axvline(truth[j], color="#d62828", lw=1.4, ls="--", label="simulated truth")
        ax.set_title(f"joint {j + 1}: ±{100 * r['rel_halfwidth']:.1f}%" + ("" if r["identified"] else " (not identified)"), fontsize=10)
        ax.set_xlabel("k [Nm/rad]", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 3))
        ax.set_yticks([])
        if j == 0:
            ax.legend(fontsize=7, loc="upper right")
    return _png(fig)


def _fig_history(hist_n, hist, target) -> str:
    fig = _figure(7.5, 3.8)
    ax = fig.add_subplot()
    for j in range(hist.shape[1]):
        ax.plot(hist_n, 100 * hist[:, j], marker="o", ms=3, lw=1.3, label=f"joint {j + 1}")
    if target is not None:
        ax.axhline(100 * target, color="k", ls="--", lw=1, label=f"target ±{100 * target:g}%")
    ax.set_yscale("log")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("measured experiments")
    ax.set_ylabel("relative half-width of the interval [%]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    return _png(fig)


def _fig_poses(robot, exps, load_names) -> str:
    from stiffbayes.kinematics.chain import fk

    q = np.stack(exps["q"].to_numpy())
    tcp = np.asarray(fk(robot, q))[:, :3, 3]
    li = exps["load_key"].to_numpy()
    fig = _figure(9.0, 3.8)
    axes = [fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)]
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    for c, name in enumerate(load_names):
        sel = li == c
        if not np.any(sel):
            continue
        axes[0].scatter(tcp[sel, 0], tcp[sel, 1], color=cmap(c % 10), s=28, label=name, edgecolor="k", lw=0.4)
        axes[1].scatter(tcp[sel, 0], tcp[sel, 2], color=cmap(c % 10), s=28, edgecolor="k", lw=0.4)
    for i, (x, y, z) in enumerate(tcp):
        axes[0].annotate(str(exps["experiment"].iloc[i]), (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
        axes[1].annotate(str(exps["experiment"].iloc[i]), (x, z), fontsize=6, xytext=(2, 2), textcoords="offset points")
    axes[0].scatter([0], [0], marker="+", color="k", s=80)
    axes[0].set_xlabel("TCP x [m]"), axes[0].set_ylabel("TCP y [m]"), axes[0].set_title("top view (base frame)", fontsize=10)
    axes[1].set_xlabel("TCP x [m]"), axes[1].set_ylabel("TCP z [m]"), axes[1].set_title("side view", fontsize=10)
    axes[1].axhline(0, color="#8b5a2b", lw=2)
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    return _png(fig)


def _fig_dexterity(robot, q) -> str | None:
    try:
        from stiffbayes.kinematics.dexterity import dexterity_map, inverse_condition, normalized_jacobian
    except ImportError:  # pragma: no cover - dexterity is part of the package
        return None
    from stiffbayes.kinematics.chain import jacobian_base

    if robot.n_joints < 3:
        return None
    dmap = dexterity_map(robot, (1, 2), n=81)
    own = np.asarray(inverse_condition(normalized_jacobian(jacobian_base(robot, q), dmap.length)))
    fig = _figure(7.0, 5.0)
    ax = fig.add_subplot()
    a, b = np.rad2deg(dmap.values_a), np.rad2deg(dmap.values_b)
    cs = ax.contourf(a, b, np.asarray(dmap.inverse_condition).T, levels=20, cmap="Greys")
    fig.colorbar(cs, ax=ax, label=r"map: $k_F(J_N)^{-1}$ ($q_1 = 0$, $q_{4..6} = 45°$)")

    def wrap(x, lo, hi):
        return lo + np.mod(x - lo, 2 * np.pi) if hi - lo >= 2 * np.pi - 1e-9 else x

    qa = np.rad2deg(wrap(q[:, 1], dmap.values_a[0], dmap.values_a[-1]))
    qb = np.rad2deg(wrap(q[:, 2], dmap.values_b[0], dmap.values_b[-1]))
    sc = ax.scatter(qa, qb, c=own, cmap="viridis", vmin=0, vmax=max(1e-3, float(np.max(own))), s=40, edgecolor="r", lw=0.8)
    fig.colorbar(sc, ax=ax, label=r"pose's own $k_F(J_N)^{-1}$")
    ax.set_xlabel("q2 [deg]"), ax.set_ylabel("q3 [deg]")
    ax.set_title(f"{robot.name}: dexterity map (seed 000 §5.2.1) and the measured poses", fontsize=10)
    return _png(fig)


# ----------------------------------------------------------------- html bits
def _fig_residuals(checks: dict) -> str | None:
    """LOO-standardized residuals against experiment index, load magnitude and each joint's gravity torque."""
    rd = checks.get("readings") or {}
    r = np.asarray(rd.get("residual_loo") or rd.get("residual") or [], dtype=np.float64)
    if r.size == 0:
        return None
    out = np.isin(np.asarray(rd["experiment"]), checks.get("outliers") or [])
    panels = [("experiment index", np.asarray(rd["experiment_index"], dtype=np.float64))]
    if rd.get("load") is not None:
        panels.append(("load magnitude |f| [N]", np.asarray(rd["load"], dtype=np.float64)))
    if rd.get("gravity_torque") is not None:
        tg = np.asarray(rd["gravity_torque"], dtype=np.float64)
        panels += [(f"gravity torque of joint {j + 1} [Nm]", tg[:, j]) for j in range(tg.shape[1])]
    cols = min(4, len(panels))
    rows = int(np.ceil(len(panels) / cols))
    fig = _figure(3.3 * cols, 2.4 * rows)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    thr = checks.get("outlier_threshold")
    for ax, (label, x) in zip(axes, panels):
        ax.scatter(x[~out], r[~out], s=9, color="C0")
        if np.any(out):
            ax.scatter(x[out], r[out], s=16, color="C3", label="outlier experiment")
        ax.axhline(0.0, color="0.5", lw=0.8)
        for sgn in (-2, 2):
            ax.axhline(sgn, color="0.7", lw=0.6, ls=":")
        if thr:
            for sgn in (-thr, thr):
                ax.axhline(sgn, color="C3", lw=0.6, ls="--")
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("LOO std. residual", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    return _png(fig)


def _checks_section(post) -> list[str]:
    """The report section "Does the model fit the data?" (issue 12)."""
    c = post.checks
    parts = ["<h2>Does the model fit the data?</h2>"]
    if not c:
        parts.append("<p>This posterior carries no model checks (it was written before stiffbayes computed them).</p>")
        return parts
    if not c.get("checkable", True):
        verdict = f'<p>No verdict: {_e(c.get("note"))}.</p>'
    elif c.get("misfit"):
        verdict = f'<p class="warn"><b>No.</b> {_e(c.get("message"))}.</p>'
    else:
        verdict = "<p class=\"ok\"><b>Yes</b>: no check finds a misfit at its false-alarm level.</p>"
    parts.append(verdict)
    per = c.get("ppc_p_per_sensor") or {}
    rows = [("", ["posterior predictive χ² p-value (all readings)", _num(c.get("ppc_p"), "{:.3g}")])]
    rows += [("", [f"… sensor {_e(k)}", _num(v, "{:.3g}")]) for k, v in per.items()]
    rows += [("", ["largest Pareto k̂ (PSIS-LOO)", _num(c.get("pareto_k_max"), "{:.2f}")]),
             ("", ["experiments with k̂ > 0.7", _e(", ".join(map(str, c.get("khat_experiments") or [])) or "none")]),
             ("no" if c.get("outliers") else "", ["outlier experiments (|LOO residual| > %s)" % _num(c.get("outlier_threshold"), "{:.2f}"),
                                                   _e(", ".join(map(str, c.get("outliers") or [])) or "none")]),
             ("", ["residuals follow", _e(c.get("diagnosis") or "nothing significant")]),
             ("", ["elpd_loo / p_loo", f"{_num(c.get('elpd_loo'), '{:.1f}')} / {_num(c.get('p_loo'), '{:.1f}')}"])]
    parts.append(_table(["check", "value"], rows, left=(0, 1)))
    fig = _fig_residuals(c)
    if fig is not None:
        parts.append(_img(fig, "standardized residuals"))
    parts.append('<p class="meta">Leave-one-out standardized residual of every reading, (y − E<sub>loo</sub>[μ]) / √(E<sub>loo</sub>[σ²] + '
                 "Var<sub>loo</sub>[μ]) (PSIS weights), against the experiment index (drift), the load magnitude and each joint's gravity torque; dotted ±2, dashed the outlier threshold (Bonferroni "
                 "over the readings at 1 %), red the outlier experiments. A trend says where the linear-spring model is wrong.</p>")
    return parts


def _e(x) -> str:
    return html.escape(str(x))


def _num(x, fmt="{:.4g}") -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return _e(x)
    return "–" if not np.isfinite(v) else fmt.format(v)


def _table(header, rows, left=()) -> str:
    h = "".join(f'<th class="{"l" if i in left else ""}">{_e(c)}</th>' for i, c in enumerate(header))
    body = []
    for cls, cells in rows:
        tds = "".join(f'<td class="{"l" if i in left else ""}">{c}</td>' for i, c in enumerate(cells))
        body.append(f'<tr class="{cls}">{tds}</tr>')
    return f"<table><thead><tr>{h}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{b64}">'


def _store_parts(store_path):
    from stiffbayes.campaign.store import open_campaign_store

    with open_campaign_store(store_path, create=False) as st:
        camp = st.campaign()
        exps = st.experiments()
        fits = st.fits()
        refusals = st.refusals()
        frame, _ = st.readings_table()
    return camp, exps, fits, refusals, frame


def report_html(source, *, store=None, prob: float = 0.95, title: str | None = None, truth=None, max_rows: int = 400) -> str:
    """The report as an HTML string (see :func:`write_report`)."""
    post, store_path = load_source(source, store)
    summ = post.summary(prob, warn=False)
    diag = post.diagnostics()
    robot = post.robot
    camp = exps = fits = refusals = frame = None
    settings = {}
    if store_path is not None:
        camp, exps, fits, refusals, frame = _store_parts(store_path)
        settings = (camp["config"] or {}).get("campaign", {}) or {}
    target = settings.get("target")
    n = post.n_joints
    truth = None if truth is None else np.asarray(truth, dtype=np.float64).reshape(n)
    now = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_e(title or 'stiffbayes report')}</title><style>{_CSS}</style></head><body>"]
    parts.append(f"<h1>{_e(title or 'Joint-stiffness identification report')}</h1>")
    sens = ", ".join(f"{_e(k)} ({_e(getattr(s, 'kind', type(s).__name__))}, σ = {_num(getattr(s, 'sigma', None))})" for k, s in post.sensors.items())
    meta = [f"robot <b>{_e(post.robot_ref)}</b>", f"fit <b>{_e(post.method)}</b> ({post.num_chains} chain(s) × {post.num_draws} draws)",
            f"sensors {sens or '–'}", f"generated {now} by stiffbayes"]
    if camp is not None:
        meas = int((exps.status == "measured").sum()) if len(exps) else 0
        meta.insert(1, f"campaign store <code>{_e(store_path)}</code>: status <b>{_e(camp['status'])}</b>, "
                       f"strategy <b>{_e(settings.get('strategy', '?'))}</b>, criterion {_e(settings.get('criterion', '?'))}, "
                       f"{meas} measured experiments (budget {_e(settings.get('max_experiments', '?'))}), target ±{_num(100 * target if target else None, '{:g}')}%")
    parts.append('<p class="meta">' + "<br>".join(meta) + "</p>")

    # 1. summary
    parts.append(f"<h2>Stiffness per joint ({100 * prob:g}% credible intervals)</h2>")
    rows = []
    for r in summ.itertuples(index=False):
        ok = target is not None and r.identified and r.rel_halfwidth <= target
        cls = "" if target is None else ("ok" if ok else "no")
        cells = [str(r.joint), _num(r.median), _num(r.ci_low), _num(r.ci_high), f"±{100 * r.rel_halfwidth:.1f}%", _num(r.sd),
                 _num(r.r_hat, "{:.3f}"), _num(r.ess_bulk, "{:.0f}"), "yes" if r.identified else "<b>no</b> (prior)"]
        if truth is not None:
            cells.append(_num(truth[r.joint - 1]))
        rows.append((cls, cells))
    hdr = ["joint", "median k [Nm/rad]", "ci low", "ci high", "rel. half-width", "sd", "r_hat", "ESS bulk", "identified"]
    if truth is not None:
        hdr.append("simulated truth")
    parts.append(_table(hdr, rows))
    if truth is not None:
        parts.append('<p class="meta">The simulated truth was hidden from the estimator; it is shown here only to check the result.</p>')

    # 2. posteriors
    parts.append("<h2>Posterior of each joint</h2>")
    parts.append(_img(_fig_posteriors(post, summ, prob, truth), "posterior histograms"))

    # 3. history
    hist = [(f["n_experiments"], f["summary"]["rel_halfwidth"]) for f in (fits or []) if f["method"] == "laplace" and isinstance(f["summary"], dict)
            and "rel_halfwidth" in f["summary"] and f["n_experiments"] is not None]
    if hist:
        parts.append("<h2>Interval half-width against the number of experiments</h2>")
        hn = np.array([h[0] for h in hist])
        hh = np.array([h[1] for h in hist], dtype=np.float64)
        parts.append(_img(_fig_history(hn, hh, target), "half-width history"))
        parts.append('<p class="meta">Laplace approximation after each measured experiment (the campaign\'s stopping quantity); the table above is the final fit.</p>')

    # 4. poses and loads
    measured = None
    if exps is not None and len(exps):
        measured = exps[exps.status == "measured"].copy()
    if measured is not None and len(measured) and robot is not None:
        keys = [json.dumps(l, sort_keys=True) for l in measured["load"]]
        uniq = list(dict.fromkeys(keys))
        measured["load_key"] = [uniq.index(k) for k in keys]
        names = [(json.loads(k).get("label") or f"load {i}") for i, k in enumerate(uniq)]
        parts.append("<h2>Chosen poses and loads</h2>")
        parts.append(_img(_fig_poses(robot, measured, names), "TCP positions of the experiments"))
        rows = []
        for r in exps.itertuples(index=False):
            lab = (r.load or {}).get("label") or (r.load or {}).get("type", "")
            cls = {"measured": "", "refused": "no", "failed": "no"}.get(r.status, "")
            rows.append((cls, [str(r.experiment), _e(r.status), " ".join(f"{v:.1f}" for v in np.rad2deg(r.q)), _e(lab), _e(r.criterion or ""),
                               _num(r.score), _e(r.reason or "")]))
        parts.append('<div class="scroll">' + _table(["#", "status", "q [deg]", "load", "chosen by", "score", "why / reason"], rows, left=(2, 3, 4, 6)) + "</div>")
        dex = _fig_dexterity(robot, np.stack(measured["q"].to_numpy()))
        if dex is not None:
            parts.append("<h2>Dexterity map with the measured poses</h2>")
            parts.append(_img(dex, "dexterity map"))
            parts.append('<p class="meta">Background: the inverse Frobenius condition number of the normalised Jacobian (seed 000 eq. 89, 118-119) over '
                         "(q2, q3) with q1 = 0 and q4 = q5 = q6 = 45°, as in the thesis; dots: the measured poses at their (q2, q3), coloured by their own "
                         "value (their other joints differ from the map's).</p>")

    # 5. diagnostics
    parts.append("<h2>Diagnostics</h2>")
    keys = ["method", "num_chains", "num_draws", "divergences", "max_r_hat", "min_ess_bulk", "min_ess_tail", "converged", "wall_s"]
    parts.append(_table(["quantity", "value"], [("", [_e(k), _num(diag.get(k)) if isinstance(diag.get(k), float) else _e(diag.get(k))]) for k in keys if k in diag], left=(0,)))
    sig = post.sigma_summary(prob)
    if sig:
        rows = [("", [_e(nm), "inferred" if d.get("inferred") else "fixed", _num(d.get("median", d.get("value")))]) for nm, d in sig.items()]
        parts.append(_table(["sensor", "σ", "value / median [SI]"], rows, left=(0, 1)))
    warns = diag.get("warnings") or []
    parts.append("<ul>" + "".join(f'<li class="warn">{_e(w)}</li>' for w in warns) + "</ul>" if warns else "<p>No convergence warning.</p>")
    if refusals is not None and len(refusals):
        parts.append("<h3>Motions refused by the safety layer</h3>")
        parts.append(_table(["experiment", "reason"], [("no", [_e(r.experiment), _e(r.reason)]) for r in refusals.itertuples(index=False)], left=(1,)))

    # 6. model checks
    parts += _checks_section(post)

    # 7. data
    if frame is None:
        frame = _frame_from_posterior(post)
    if frame is not None and len(frame):
        parts.append(f"<h2>Measurement table ({len(frame)} readings)</h2>")
        shown = frame.head(max_rows)
        cols = list(shown.columns)
        rows = [("", [_num(v, "{:.6g}") if isinstance(v, (float, np.floating)) else _e(v) for v in rec]) for rec in shown.itertuples(index=False)]
        parts.append('<div class="scroll">' + _table(cols, rows) + "</div>")
        if len(frame) > max_rows:
            parts.append(f'<p class="meta">First {max_rows} of {len(frame)} rows; export all with <code>stiffbayes campaign export</code>.</p>')
    parts.append("</body></html>")
    return "\n".join(parts)


def _frame_from_posterior(post) -> pd.DataFrame | None:
    """The observed readings stored in the posterior (values only), if any."""
    idata = post.idata
    if "observed_data" not in idata.groups() or "obs" not in idata.observed_data:
        return None
    v = np.asarray(idata.observed_data["obs"].values).reshape(-1)
    return pd.DataFrame({"reading": np.arange(v.size), "value": v})


def write_report(source, out_html, *, store=None, prob: float = 0.95, title: str | None = None, truth=None) -> Path:
    """Write the self-contained HTML report (module docstring) atomically.

    Parameters
    ----------
    source : Posterior, CampaignResult, a posterior ``.nc`` path, or a campaign store path
    out_html : the HTML file to write
    store : the campaign store of ``source`` (history, poses, data), optional
    prob : probability of the credible intervals
    title : report title
    truth : (n,) simulated true stiffness to show beside the estimates (simulation only)

    Returns
    -------
    Path of the written file.
    """
    out = Path(out_html)
    if not out.parent.exists():
        raise ConfigurationError(f"{out}: folder {out.parent} does not exist")
    text = report_html(source, store=store, prob=prob, title=title, truth=truth)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; a report is for reading
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out
