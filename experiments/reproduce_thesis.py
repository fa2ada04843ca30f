"""Reproduce the thesis's stiffness experiment (seed 000 §5) end to end in simulation.

The thesis (seed 000) identified the UR5's joint stiffness from the deflection under a
1.904 kg mass on a 0.5 m cantilever, measured with an LX-PA wire potentiometer, with
two methods: the adopted method of Dumas et al. (least squares, eq. 94-103) at
configurations chosen inside the dexterity zones of §5.2.1, and the developed method
(eq. 104-105, in its one-component variant eq. 121 because the potentiometer reads
one displacement). It found (§5.4) a larger spread of the results outside the
dexterity zones (Figures 27-28), and an incoherent value for the last joint with the
one-component sensor; it proposed a laser tracker instead of the potentiometer.

Here the same protocol runs on the simulated rig (:class:`SimulatedRobot`: the exact
elastostatic model with the links' weight, true stiffness hidden):

1. the dexterity map of k_F(J_N)^-1 over (θ2, θ3) with θ1 = 0, θ4..θ6 = 45°
   (eq. 118-119, Figure 26) and the thesis's zones Z1c, Z2c drawn on it;
2. ``N`` configurations inside the zones and ``N`` outside them
   (:func:`stiffbayes.design.protocols.thesis_design`), the thesis's load;
3. three sensors read at the same states: the wire potentiometer (1 component, wire
   to the flange centre), a laser tracker (3 components, reflector 0.1 m out on the
   cantilever) and a 6-D pose tracker at the TCP (§5.4: one test suffices for the
   developed method);
4. both methods on ``R`` replicate noise draws of the differential readings (noise
   added to the simulator's noise-free differential readings: Gaussian with the
   sensor's σ, which is what :class:`SimulatedSensor` draws for a differential
   reading), plus one noise-free run (the model error alone: gravity, K_C, the
   finite deflection).

Writes ``experiments/results/thesis_reproduction.{md,json}`` and
``thesis_dexterity.png``, ``thesis_spread.png``. Run::

    .venv/bin/python experiments/reproduce_thesis.py [--replicates 200] [--n 12]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

import stiffbayes as sb
from stiffbayes.data import table as data
from stiffbayes.design.protocols import THESIS_L, THESIS_ZONES_DEG, thesis_design
from stiffbayes.hardware.sim import SimulatedRobot
from stiffbayes.inference import classical
from stiffbayes.mechanics import sensors
from stiffbayes.mechanics.loads import wrench_base

RESULTS = Path(__file__).resolve().parent / "results"

#: σ of one differential reading [m]: the LX-PA wire potentiometer (an assumption: ~20 µm
#: repeatability of an analogue wire sensor over a ~0.5 m wire) and a laser tracker
#: (~5 µm for a short, static differential measurement)
SIGMA_WIRE = 2e-5
SIGMA_TRACKER = 5e-6
#: a 6-D pose tracker at the TCP (the thesis's "three translations and three rotations",
#: §5.4, with which the developed method needs one test): σ in m and rad
SIGMA_POSE = 5e-6
SENSORS = ("wire", "tracker", "pose")
#: the laser-tracker reflector on the cantilever, tool frame [m]
REFLECTOR = (0.1, 0.0, 0.0)
METHODS = ("dumas", "developed")


def _atomic_write(path: Path, text_or_bytes) -> None:
    mode = "wb" if isinstance(text_or_bytes, bytes) else "w"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, mode) as fh:
        fh.write(text_or_bytes)
    os.replace(tmp, path)


def dexterity(robot):
    """The map of Figure 26 and how dexterous the thesis's zones are in this model."""
    try:
        from stiffbayes.kinematics.dexterity import dexterity_map

        dmap = dexterity_map(
            robot, (1, 2), n=(145, 73), ranges=((np.deg2rad(-270), np.deg2rad(90)), (-np.pi, np.pi)), length=THESIS_L
        )
        a, b, v = dmap.values_a, dmap.values_b, np.asarray(dmap.inverse_condition)
    except ImportError:  # computed here with eq. 118 when the dexterity module is absent
        from stiffbayes.design.protocols import inverse_condition_normalised

        a, b = np.deg2rad(np.linspace(-270, 90, 145)), np.linspace(-np.pi, np.pi, 73)
        q = np.zeros((a.size, b.size, 6))
        q[..., 1], q[..., 2], q[..., 3:] = a[:, None], b[None, :], np.deg2rad(45)
        v = inverse_condition_normalised(robot, q.reshape(-1, 6), THESIS_L).reshape(a.size, b.size)
    da, db = np.rad2deg(a)[:, None], np.rad2deg(b)[None, :]
    zones = {}
    inside = np.zeros(v.shape, dtype=bool)
    for name, ((a0, a1), (b0, b1)) in THESIS_ZONES_DEG.items():
        m = (da >= a0) & (da <= a1) & (db >= b0) & (db <= b1)
        inside |= m
        zones[name] = {"theta2_deg": [a0, a1], "theta3_deg": [b0, b1], "mean_ikf": float(v[m].mean()),
                       "min_ikf": float(v[m].min()), "max_ikf": float(v[m].max())}
    summary = {"map_mean_ikf": float(v.mean()), "map_max_ikf": float(v.max()),
               "outside_zones_mean_ikf": float(v[~inside].mean()), "zones": zones}
    return (a, b, v), summary


def simulate_exact(robot, k_true, design, models):
    """Noise-free differential readings of every sensor on the simulated rig, and the wrenches."""
    sim = SimulatedRobot(robot, k_true, seed=0, gravity=True)
    backends = {name: sim.sensor(model, sigma=0.0) for name, model in models.items()}
    values = {name: [] for name in models}
    wrench = []
    for q in design.q:
        unloaded, loaded = sim.measure(q, design.load, backends)
        for name in models:
            values[name].append(np.asarray(sensors.differential(models[name], unloaded[name], loaded[name])))
        wrench.append(np.asarray(wrench_base(robot, design.load, sim.actual_q())))
    return {name: np.array(v) for name, v in values.items()}, np.array(wrench)


def run(replicates: int, n_tests: int, seed: int) -> dict:
    t0 = time.time()
    robot = sb.load_robot("ur5")
    k_true = np.asarray(robot.nominal_stiffness, dtype=np.float64)
    grid, dex = dexterity(robot)
    tracker = sensors.PointTracker(REFLECTOR, SIGMA_TRACKER)
    pose = sensors.PoseTracker((0.0, 0.0, 0.0), SIGMA_POSE)
    sigmas = {"wire": SIGMA_WIRE, "tracker": SIGMA_TRACKER, "pose": SIGMA_POSE}
    designs, exact, wrenches, models = {}, {}, {}, {}
    for zone in ("inside", "outside"):
        # blocks of six similar configurations, as the thesis's eq. 121 needs (§5.3)
        d = thesis_design(robot, n_tests, zone=zone, seed=seed, sigma=SIGMA_WIRE, similar=6)
        designs[zone] = d
        models[zone] = {"wire": d.sensor, "tracker": tracker, "pose": pose}
        exact[zone], wrenches[zone] = simulate_exact(robot, k_true, d, models[zone])
    t_sim = time.time() - t0

    est = {}  # (zone, sensor, method) -> (R, n) stiffness, identified (n,) of the first replicate
    ident = {}
    noise_free = {}
    notes = {}
    for zone in designs:
        for sname in SENSORS:
            sensor = models[zone][sname]
            y0 = exact[zone][sname]
            ds0 = data.make_dataset(robot, {sname: sensor}, designs[zone].q, wrenches[zone], {sname: y0})
            for method in METHODS:
                r0 = classical.fit_classical(ds0, method)
                noise_free[(zone, sname, method)] = r0.stiffness.copy()
                notes[(zone, sname, method)] = r0.notes
            ks = {m: np.full((replicates, 6), np.nan) for m in METHODS}
            ids = {m: np.zeros((replicates, 6), dtype=bool) for m in METHODS}
            for r in range(replicates):
                rng = np.random.default_rng([seed, r, 0 if zone == "inside" else 1, SENSORS.index(sname)])
                y = y0 + rng.normal(0.0, sigmas[sname], y0.shape)
                ds = data.make_dataset(robot, {sname: sensor}, designs[zone].q, wrenches[zone], {sname: y})
                for method in METHODS:
                    res = classical.fit_classical(ds, method)
                    ks[method][r] = res.stiffness
                    ids[method][r] = res.identified
            for method in METHODS:
                est[(zone, sname, method)] = ks[method]
                ident[(zone, sname, method)] = ids[method]
    t_fit = time.time() - t0 - t_sim

    stats = {}
    for key, ks in est.items():
        rel = ks / k_true
        with warnings.catch_warnings():  # all-NaN columns: joints not identified
            warnings.simplefilter("ignore", RuntimeWarning)
            q25, q50, q75 = np.nanpercentile(rel, [25, 50, 75], axis=0)
        stats[key] = {
            "identified_fraction": ident[key].mean(axis=0),
            "median_rel": q50,
            "robust_sd_rel": (q75 - q25) / 1.349,
            "nonphysical_fraction": np.mean(~(ks > 0) & ident[key], axis=0),
            "noise_free_rel": noise_free[key] / k_true,
            "snr": float(np.sqrt(np.mean(exact[key[0]][key[1]] ** 2)) / sigmas[key[1]]),
        }
    # the thesis's finding: spread outside / inside, per sensor and method, joints identified in both
    ratios = {}
    for sname in SENSORS:
        for method in METHODS:
            a, b = stats[("inside", sname, method)], stats[("outside", sname, method)]
            both = (a["identified_fraction"] == 1) & (b["identified_fraction"] == 1)
            ratios[(sname, method)] = {
                "joints": (np.flatnonzero(both) + 1).tolist(),
                "per_joint": (b["robust_sd_rel"][both] / a["robust_sd_rel"][both]).tolist(),
                "median": float(np.median(b["robust_sd_rel"][both] / a["robust_sd_rel"][both])) if both.any() else None,
            }
    return {
        "robot": robot,
        "k_true": k_true,
        "grid": grid,
        "dexterity": dex,
        "designs": designs,
        "est": est,
        "stats": stats,
        "ratios": ratios,
        "notes": notes,
        "timing_s": {"simulation": t_sim, "fits": t_fit, "n_fits": len(est) * replicates},
        "replicates": replicates,
        "n_tests": n_tests,
        "seed": seed,
    }


def _fmt(x, spec=".3g"):
    return "—" if x is None or not np.isfinite(x) else format(float(x), spec)


def markdown(out: dict) -> str:
    dex, stats, ratios = out["dexterity"], out["stats"], out["ratios"]
    lines = [
        "# Thesis reproduction (seed 000 §5) on the simulated UR5",
        "",
        f"Generated by `experiments/reproduce_thesis.py` ({out['replicates']} noise replicates, "
        f"{out['n_tests']} tests per zone, seed {out['seed']}). True stiffness (the UR5's nominal) "
        f"k = {', '.join(f'{k:.3g}' for k in out['k_true'])} Nm/rad; load 1.904 kg on a 0.5 m cantilever "
        f"(tool x kept horizontal); σ_wire = {SIGMA_WIRE:g} m (wire to the flange centre), σ_tracker = "
        f"{SIGMA_TRACKER:g} m (laser tracker, reflector at {REFLECTOR} m, tool frame), σ_pose = {SIGMA_POSE:g} m, rad "
        "(6-D pose of the TCP). Tests in two blocks of six similar configurations per zone (eq. 121). "
        "Exact simulator with gravity; the methods use the linear model.",
        "",
        "## Dexterity (eq. 118-119, L = 0.8488 m, θ1 = 0, θ4..θ6 = 45°)",
        "",
        "| zone | θ2 [deg] | θ3 [deg] | mean k_F⁻¹ | min | max |",
        "|---|---|---|---|---|---|",
    ]
    for name, z in dex["zones"].items():
        lines.append(f"| {name} | {z['theta2_deg']} | {z['theta3_deg']} | {z['mean_ikf']:.3f} | {z['min_ikf']:.3f} | {z['max_ikf']:.3f} |")
    lines += [
        f"| rest of the map | | | {dex['outside_zones_mean_ikf']:.3f} | | |",
        "",
        f"Map mean {dex['map_mean_ikf']:.3f}, max {dex['map_max_ikf']:.3f}. With the corrected A5 (eq. 114.e) the "
        "thesis's boxes reach up to θ3 = 172°, close to the elbow singularity at 180°, so the design keeps "
        "the poses of the boxes with k_F⁻¹ ≥ 0.3 ('inside') and draws 'outside' poses with 0.03 ≤ k_F⁻¹ ≤ 0.12.",
        "",
        "Designs: inside k_F⁻¹ = " + ", ".join(f"{v:.2f}" for v in out["designs"]["inside"].inverse_condition)
        + "; outside k_F⁻¹ = " + ", ".join(f"{v:.2f}" for v in out["designs"]["outside"].inverse_condition) + ".",
        "",
        "## Estimates: median k̂/k and robust relative spread (IQR/1.349 of k̂/k) per joint",
        "",
        "`n.i.` = not identified (the method reports NaN and says why). Last column: the noise-free estimate's "
        "largest relative error over the identified joints (model error: gravity, K_C, finite deflection, "
        "and for eq. 121 the shared-δθ assumption).",
        "",
        "| zone | sensor (RMS reading / σ) | method | " + " | ".join(f"joint {j}" for j in range(1, 7)) + " | noise-free max error |",
        "|---|---|---|" + "---|" * 7,
    ]
    for (zone, sname, method), s in stats.items():
        cells = []
        for j in range(6):
            if s["identified_fraction"][j] == 0:
                cells.append("n.i.")
            else:
                cell = f"{_fmt(s['median_rel'][j])} ± {_fmt(s['robust_sd_rel'][j])}"
                if s["nonphysical_fraction"][j] > 0:
                    cell += f" ({100 * s['nonphysical_fraction'][j]:.0f}% k≤0)"
                cells.append(cell)
        nf = s["noise_free_rel"]
        nf_err = np.nanmax(np.abs(nf - 1)) if np.isfinite(nf).any() else np.nan
        lines.append(f"| {zone} | {sname} ({s['snr']:.2g}) | {method} | " + " | ".join(cells) + f" | {_fmt(nf_err)} |")
    lines += [
        "",
        "## The thesis's finding: spread outside / inside the dexterity zones",
        "",
        "| sensor | method | joints compared | ratio per joint | median ratio |",
        "|---|---|---|---|---|",
    ]
    for (sname, method), r in ratios.items():
        lines.append(f"| {sname} | {method} | {r['joints']} | {', '.join(f'{x:.2g}' for x in r['per_joint'])} | {_fmt(r['median'])} |")
    lines += ["", "## Findings (computed from the tables above)", ""]
    for (sname, method), r in ratios.items():
        if r["median"] is None:
            continue
        verdict = "larger outside the zones (as the thesis found)" if r["median"] > 1.2 else (
            "smaller outside the zones" if r["median"] < 0.8 else "about the same inside and outside")
        lines.append(f"- {method} with the {sname}: spread {verdict}, median ratio {r['median']:.2g}.")
    for zone in ("inside", "outside"):
        for method in METHODS:
            s_w = stats[(zone, "wire", method)]
            s_t = stats[(zone, "tracker", method)]
            lines.append(
                f"- {zone}, {method}: joint 6 identified in {100 * s_w['identified_fraction'][5]:.0f}% of the runs "
                f"with the one-component wire, {100 * s_t['identified_fraction'][5]:.0f}% with the laser tracker; "
                f"joint 1 in {100 * s_t['identified_fraction'][0]:.0f}% (a hanging mass has no moment about the "
                "vertical axis 1)."
            )
    lines += ["", "## What the methods said (noise-free run)", ""]
    for (zone, sname, method), ns in out["notes"].items():
        lines.append(f"- **{zone}, {sname}, {method}**: " + "; ".join(ns))
    t = out["timing_s"]
    lines += ["", f"Timing: simulation {t['simulation']:.1f} s, {t['n_fits']} fits {t['fits']:.1f} s.", ""]
    return "\n".join(lines)


def figures(out: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    a, b, v = out["grid"]
    fig, ax = plt.subplots(figsize=(7, 5.2))
    cs = ax.contourf(np.rad2deg(a), np.rad2deg(b), v.T, levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax, label=r"$k_F(J_N)^{-1}$")
    for name, ((a0, a1), (b0, b1)) in THESIS_ZONES_DEG.items():
        ax.add_patch(Rectangle((a0, b0), a1 - a0, b1 - b0, fill=False, ec="red", lw=1.5))
        ax.text(a0 + 2, b1 + 4, name, color="red")
    for zone, style in (("inside", dict(c="white", marker="o")), ("outside", dict(c="orange", marker="x"))):
        q = out["designs"][zone].q
        ax.scatter(np.rad2deg(q[:, 1]), np.rad2deg(q[:, 2]), s=25, label=zone, **style)
    ax.set_xlabel("θ2 [deg]")
    ax.set_ylabel("θ3 [deg]")
    ax.set_title("UR5 dexterity (seed 000 Fig. 26), θ1 = 0, θ4..θ6 = 45°")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(RESULTS / "thesis_dexterity.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 2, figsize=(12, 11), sharey=True)
    for ax, (sname, method) in zip(axes.ravel(), [(s, m) for s in SENSORS for m in METHODS]):
        for off, zone, color in ((-0.18, "inside", "tab:blue"), (0.18, "outside", "tab:orange")):
            rel = out["est"][(zone, sname, method)] / out["k_true"]
            cols = [rel[:, j][np.isfinite(rel[:, j])] for j in range(6)]
            pos = [j + 1 + off for j in range(6) if cols[j].size]
            ax.boxplot([c for c in cols if c.size], positions=pos, widths=0.3, showfliers=False,
                       patch_artist=True, boxprops=dict(facecolor=color, alpha=0.6), manage_ticks=False)
            for j in range(6):
                if not cols[j].size:
                    ax.text(j + 1 + off, 1.0, "n.i.", ha="center", fontsize=7, color=color)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylim(-1.0, 3.0)
        ax.set_xlim(0.5, 6.5)
        ax.set_xticks(range(1, 7), [str(j) for j in range(1, 7)])
        ax.set_title(f"{method}, {sname}")
        ax.set_xlabel("joint")
    axes[0, 0].set_ylabel("k̂ / k (blue inside, orange outside; whiskers 1.5 IQR)")
    for ax in axes[1:, 0]:
        ax.set_ylabel("k̂ / k")
    fig.tight_layout()
    fig.savefig(RESULTS / "thesis_spread.png", dpi=110)
    plt.close(fig)


def to_json(out: dict) -> dict:
    def clean(x):
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, np.ndarray):
            return clean(x.tolist())
        if isinstance(x, (float, np.floating)):
            return float(x) if np.isfinite(x) else None
        if isinstance(x, (np.integer,)):
            return int(x)
        if isinstance(x, (np.bool_,)):
            return bool(x)
        return x

    return clean({
        "k_true": out["k_true"],
        "sigma": {"wire": SIGMA_WIRE, "tracker": SIGMA_TRACKER, "pose": SIGMA_POSE},
        "reflector_tool": REFLECTOR,
        "replicates": out["replicates"],
        "n_tests": out["n_tests"],
        "seed": out["seed"],
        "dexterity": out["dexterity"],
        "designs": {z: {"q": d.q, "inverse_condition": d.inverse_condition, "zone": d.zone_name,
                        "wire_anchor": np.asarray(d.sensor.anchor_base)} for z, d in out["designs"].items()},
        "stats": {"/".join(k): v for k, v in out["stats"].items()},
        "spread_ratio_outside_over_inside": {"/".join(k): v for k, v in out["ratios"].items()},
        "notes": {"/".join(k): list(v) for k, v in out["notes"].items()},
        "timing_s": out["timing_s"],
    })


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--replicates", type=int, default=200)
    p.add_argument("--n", type=int, default=12, help="tests per zone (eq. 121 groups six)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = run(args.replicates, args.n, args.seed)
    md = markdown(out)
    _atomic_write(RESULTS / "thesis_reproduction.md", md)
    _atomic_write(RESULTS / "thesis_reproduction.json", json.dumps(to_json(out), indent=1))
    figures(out)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
