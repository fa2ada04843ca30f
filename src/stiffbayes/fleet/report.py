"""The fleet report: one static HTML page for every robot of one model.

Sections: the population (μ_j, τ_j, the predictive prior of a new robot); a **forest
plot** per joint (every robot's latest stiffness, median and 95 % interval, on the
population's band: the 95 % interval of e^μ_j and the 95 % predictive band of a new
robot); the **trend** of every robot over time per joint; the **wear flags**
(:mod:`stiffbayes.fleet.wear`) and the full per-joint table.

Like the campaign report (:mod:`stiffbayes.campaign.report`): figures are embedded PNGs
(``data:image/png;base64``), every string from a store (robot ids, models, paths) goes
through ``html.escape``, and the page holds no script and loads nothing.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
from pathlib import Path

import numpy as np

__all__ = ["fleet_report_html", "write_fleet_report"]

_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1150px;color:#222;background:#fff}
h1{font-size:26px;margin-bottom:4px} h2{font-size:20px;border-bottom:2px solid #3b6ea8;padding-bottom:3px;margin-top:34px}
table{border-collapse:collapse;font-size:13px;margin:8px 0} th,td{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#e8eef6} td.l,th.l{text-align:left} tr.flag td{background:#fbe9e7} tr.ok td{background:#e6f4e6}
.meta{color:#555;font-size:14px} img{max-width:100%;border:1px solid #ddd;margin:6px 0}
"""
_FLAG = "#d62828"
_BAND = "#f4a261"
_MU = "#2a9d8f"
_PT = "#3b6ea8"


def _e(x) -> str:
    return html.escape(str(x))


def _num(x, fmt="{:.4g}") -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return _e(x)
    return "–" if not np.isfinite(v) else fmt.format(v)


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _figure(w, h, nrows=1, ncols=1):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{b64}">'


def _fig_forest(wear, population, n) -> str:
    robots = sorted(wear.robot_id.unique())
    ncols = 3
    nrows = -(-n // ncols)
    fig, ax = _figure(12, max(3.0, 0.22 * len(robots) + 1.6) * nrows, nrows, ncols)
    pm = ps = None
    if population is not None:
        pm, ps = population.predictive()
        mlo, mhi = population.interval("mu")
    y = np.arange(len(robots))
    for j in range(n):
        a = ax[j // ncols][j % ncols]
        d = wear[wear.joint == j + 1].set_index("robot_id").reindex(robots)
        if pm is not None:
            a.axvspan(np.exp(pm[j] - 1.96 * ps[j]), np.exp(pm[j] + 1.96 * ps[j]), color=_BAND, alpha=0.25, lw=0, label="new robot, 95 %")
            a.axvspan(np.exp(mlo[j]), np.exp(mhi[j]), color=_MU, alpha=0.35, lw=0, label="e^μ, 95 %")
        flag = d.flagged.fillna(False).to_numpy(bool)
        col = np.where(flag, _FLAG, _PT)
        a.hlines(y, d.k_latest_low, d.k_latest_high, colors=col, lw=1.6)
        a.scatter(d.k_latest, y, c=col, s=16, zorder=3)
        a.set_yticks(y, [str(r) for r in robots], fontsize=7)
        a.invert_yaxis()
        a.set_title(f"joint {j + 1}", fontsize=10)
        a.set_xlabel("k [Nm/rad] (latest campaign)", fontsize=8)
        a.tick_params(axis="x", labelsize=7)
        if j == 0 and pm is not None:
            a.legend(fontsize=7, loc="best")
    for j in range(n, nrows * ncols):
        ax[j // ncols][j % ncols].set_axis_off()
    return _png(fig)


def _fig_trend(records, wear, n) -> str:
    import matplotlib

    by: dict = {}
    for r in records:
        by.setdefault(r.robot_id, []).append(r)
    ncols = 3
    nrows = -(-n // ncols)
    fig, ax = _figure(12, 3.0 * nrows, nrows, ncols)
    cmap = matplotlib.colormaps["tab20"]
    flagged = {(r.robot_id, r.joint) for r in wear.itertuples() if r.flagged}
    for i, rid in enumerate(sorted(by)):
        hist = sorted(by[rid], key=lambda r: r.time)
        t = np.array([r.time for r in hist])
        m = np.array([r.log_k_mean for r in hist])
        s = np.array([r.log_k_sd for r in hist])
        for j in range(n):
            a = ax[j // ncols][j % ncols]
            base = m[0, j]
            rel = np.exp(m[:, j] - base)
            err = np.vstack([rel - np.exp(m[:, j] - 1.96 * s[:, j] - base), np.exp(m[:, j] + 1.96 * s[:, j] - base) - rel])
            fl = (rid, j + 1) in flagged
            a.errorbar(t, rel, yerr=err, fmt="-o", ms=3, lw=2.0 if fl else 0.9, color=_FLAG if fl else cmap(i % 20), alpha=1.0 if fl else 0.7)
    for j in range(n):
        a = ax[j // ncols][j % ncols]
        a.axhline(1.0, color="k", lw=0.6)
        a.set_title(f"joint {j + 1}: k / k(first campaign)", fontsize=10)
        a.set_xlabel("time [years]", fontsize=8)
        a.tick_params(labelsize=7)
    for j in range(n, nrows * ncols):
        ax[j // ncols][j % ncols].set_axis_off()
    return _png(fig)


def _table(header, rows, left=()) -> str:
    h = "".join(f'<th class="{"l" if i in left else ""}">{_e(c)}</th>' for i, c in enumerate(header))
    body = []
    for cls, cells in rows:
        tds = "".join(f'<td class="{"l" if i in left else ""}">{c}</td>' for i, c in enumerate(cells))
        body.append(f'<tr class="{_e(cls)}">{tds}</tr>')
    return f"<table><thead><tr>{h}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def fleet_report_html(records, population=None, *, drop: float | None = None, prob: float | None = None, title: str | None = None) -> str:
    """The fleet report (module docstring) of ``records`` (:class:`~stiffbayes.fleet.population.RobotRecord` s)."""
    from stiffbayes.errors import DataError
    from stiffbayes.fleet.wear import DEFAULT_DROP, DEFAULT_PROB, wear_table

    recs = list(records)
    if not recs:
        raise DataError("fleet report: no campaign records (no finished campaign in the store)")
    drop = DEFAULT_DROP if drop is None else drop
    prob = DEFAULT_PROB if prob is None else prob
    wear = wear_table(recs, population, drop=drop, prob=prob)
    n = recs[0].n_joints
    models = sorted({r.model for r in recs})
    now = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    ttl = title or f"Fleet report: {', '.join(models)}"
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_e(ttl)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{_e(ttl)}</h1>"]
    n_rob = wear.robot_id.nunique()
    n_flag = int(wear.flagged.sum())
    parts.append(f'<p class="meta">model(s) <b>{_e(", ".join(models))}</b>; {n_rob} robot(s), {len(recs)} campaign(s); '
                 f"flag: P(stiffness dropped by more than {_num(100 * drop, '{:g}')} % since the robot's first campaign) &gt; {_num(prob, '{:g}')}; "
                 f"<b>{n_flag}</b> joint(s) flagged; generated {_e(now)} by stiffbayes</p>")
    # 1. flags
    parts.append("<h2>Wear flags</h2>")
    fl = wear[wear.flagged]
    if len(fl):
        rows = [("flag", [_e(r.robot_id), str(int(r.joint)), _num(r.first_time, "{:.2f}"), _num(r.latest_time, "{:.2f}"), _num(r.k_first),
                          _num(r.k_latest), _num(100 * r.drop_median, "{:.1f}"), _num(r.p_drop, "{:.3f}")]) for r in fl.itertuples()]
        parts.append(_table(["robot", "joint", "first [y]", "latest [y]", "k first", "k latest", "drop [%]", "P(drop > f)"], rows, left=(0,)))
    else:
        parts.append('<p class="meta">No joint flagged.</p>')
    # 2. population
    if population is not None:
        parts.append("<h2>Population</h2>")
        s = population.summary()
        rows = [("", [str(int(r.joint)), _num(np.exp(r.mu)), f"{_num(np.exp(r.mu_low))} – {_num(np.exp(r.mu_high))}",
                      _num(100 * r.tau, "{:.1f}"), f"{_num(100 * r.tau_low, '{:.1f}')} – {_num(100 * r.tau_high, '{:.1f}')}",
                      _num(np.exp(r.pred_mean)), _num(100 * np.sqrt(np.expm1(r.pred_sd**2)), "{:.1f}"), _num(r.r_hat_max, "{:.3f}")])
                for r in s.itertuples()]
        parts.append(_table(["joint", "e^μ [Nm/rad]", "95 %", "τ [% of log k]", "95 %", "new robot: median", "rel. sd [%]", "r̂"], rows))
        info = population.info
        parts.append(f'<p class="meta">log k<sub>r,j</sub> ~ N(μ<sub>j</sub>, τ<sub>j</sub>²) over {len(population.robot_ids)} robots '
                     f"({_e(info.get('which', 'first'))} campaign of each), NUTS {_e(info.get('num_chains', '?'))} chains × "
                     f"{_e(info.get('num_samples', '?'))} draws on the robots' Gaussian posterior summaries; {_e(info.get('divergences', 0))} divergences.</p>")
    # 3. forest
    parts.append("<h2>Every robot and joint (latest campaign)</h2>")
    parts.append(_img(_fig_forest(wear, population, n), "forest plot of every robot and joint"))
    parts.append('<p class="meta">Median and 95 % interval of each robot\'s latest campaign; teal: 95 % interval of the population median '
                 "e<sup>μ</sup>; orange: 95 % predictive band of a new robot; red: flagged.</p>")
    # 4. trend
    parts.append("<h2>Trend per robot</h2>")
    parts.append(_img(_fig_trend(recs, wear, n), "stiffness of every robot over time"))
    parts.append('<p class="meta">Each campaign\'s median and 95 % interval relative to the robot\'s first campaign; red: flagged joints.</p>')
    # 5. table
    parts.append("<h2>All joints</h2>")
    rows = [("flag" if r.flagged else "", [_e(r.robot_id), str(int(r.joint)), str(int(r.n_campaigns)), _num(r.k_latest),
                                            f"{_num(r.k_latest_low)} – {_num(r.k_latest_high)}", _num(100 * r.drop_median, "{:.1f}"),
                                            _num(r.p_drop, "{:.3f}"), _num(r.pop_z, "{:.2f}"), "yes" if r.flagged else ""])
            for r in wear.itertuples()]
    parts.append(_table(["robot", "joint", "campaigns", "k latest", "95 %", "drop [%]", "P(drop > f)", "z vs fleet", "flag"], rows, left=(0,)))
    src = sorted({r.source for r in recs if r.source})
    if src:
        parts.append('<p class="meta">Sources: ' + ", ".join(f"<code>{_e(s)}</code>" for s in src[:50]) + (" …" if len(src) > 50 else "") + "</p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_fleet_report(records, out_html, population=None, **kw) -> Path:
    """Write :func:`fleet_report_html` to ``out_html`` (atomically); returns the path."""
    from stiffbayes._io import atomic_write_text

    text = fleet_report_html(records, population, **kw)
    return atomic_write_text(Path(out_html), text)
