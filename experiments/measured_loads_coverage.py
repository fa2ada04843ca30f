"""Coverage with measured pulls (issue 13): errors-in-variables beside today's nominal-load model.

Each replicate is a **simulated protocol data set of campaign size** (not the adaptive
loop): the campaign's protocol for every experiment — move, read the tracker unloaded,
tare the force meter, apply the pull, read the tracker and the meter loaded — with the
simulator's physics (the exact equilibrium, gravity on: the ``deflection_exact`` call
of :class:`stiffbayes.hardware.sim.SimulatedRobot`) run for the whole campaign in one
jitted batch (:func:`_physics`; :func:`sim_check` compares it with the SimulatedRobot /
SimulatedForceMeter protocol, bit for bit), at poses drawn afresh per replicate:

- UR5, true stiffness ``K_TRUE`` (that of experiments/coverage.py);
- a point tracker at (0.1, 0, 0.05) m in the tool frame, σ = 10 µm;
- ``N_EXP`` pulls of nominal 100 N in four directions at (0.2, 0.1, 0) m in the tool
  frame; the **true pull differs from nominal**: true force = nominal × (1 − λ),
  λ ~ U(0, 5 %) per application (the simulator's ``[simulation] pull_loss = 0.05``);
- the applied wrench measured by a wrist F/T: the true wrench at the TCP plus
  N(0, sd²), sd = 3.5 N per force component, 0.2 N m per moment component (as
  :class:`~stiffbayes.hardware.sim.SimulatedForceMeter` reads it).

Two fits of the same readings, both Laplace (the campaign's fast path; with every σ
known it draws from the plain Gaussian, and in experiments/coverage.py it covers like
NUTS), 95 % equal-tailed intervals of every k_j:

(i) ``eiv``: the measured wrench and its sd in the table (``sd_fx_N .. sd_mz_Nm``), the
    true load latent (:mod:`stiffbayes.inference.measured_loads`);
(ii) ``nominal``: today's model, the load taken at its nominal wrench.

``--nuts K`` refits the first K replicates' EIV data with NUTS as a check of Laplace.
``--realistic`` adds effects the nominal model has not (each load case's attachment
point off by 2 mm sd, a 1 % calibration error per load case: the meter sees both) and
one neither model has (the tracker mounted 2 mm sd off its nominal offset), and
reports what happens. Coverage per joint must lie inside the 99 % band of Bin(N, 0.95).

Usage::

    .venv/bin/python experiments/measured_loads_coverage.py [--n 100] [--n-exp 30] [--nuts 10] [--realistic]

writes ``experiments/results/measured_loads_coverage.json`` (``..._realistic.json``).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
K_TRUE = np.array([1.3e5, 9.0e4, 6.0e4, 1.6e4, 1.2e4, 1.0e4])
SIGMA = 1e-5
N_EXP = 30
PULL_N = 100.0
PULL_LOSS = 0.05
SIGMA_FORCE, SIGMA_MOMENT = 3.5, 0.2
DIRECTIONS = ((1.0, 0.4, 0.2), (-0.3, 1.0, 0.1), (0.2, -0.5, -1.0), (-1.0, -0.2, 0.6))
PULL_OFFSET = (0.2, 0.1, 0.0)
TRACKER_OFFSET = (0.1, 0.0, 0.05)
REALISTIC = {"load_offset_sd": 0.002, "load_case_error_sd": 0.01, "tracker_offset_sd": 0.002}


@functools.lru_cache(maxsize=None)
def _physics(n_exp: int):
    """The simulator's physics for a whole campaign in one jitted call.

    For each experiment: the exact equilibrium unloaded (gravity only) and under the
    true pull (:func:`stiffbayes.mechanics.elastostatics.deflection_exact`, the call
    :class:`~stiffbayes.hardware.sim.SimulatedRobot` makes), the tracker's differential
    reading between them, and the true wrench at the TCP of the deflected pose (what
    :class:`~stiffbayes.hardware.sim.SimulatedForceMeter` reads before its noise).
    Checked bit for bit against the SimulatedRobot protocol (``sim_check`` in the JSON).
    """
    import jax

    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.elastostatics import deflection_exact
    from stiffbayes.mechanics.loads import ForcePull, wrench_base
    from stiffbayes.mechanics.sensors import PointTracker, reading

    robot = load_robot("ur5")

    def one(q, force, direction, offset, tracker_offset):
        load = ForcePull(force, direction, offset)
        tracker = PointTracker(tracker_offset, 0.0)
        dq_u = deflection_exact(robot, q, None, K_TRUE)
        dq_l = deflection_exact(robot, q, load, K_TRUE)
        return reading(robot, tracker, q + dq_l) - reading(robot, tracker, q + dq_u), wrench_base(robot, load, q + dq_l)

    return jax.jit(jax.vmap(one))


def simulate(seed: int, n_exp: int = N_EXP, *, effects=None, sigma_force=SIGMA_FORCE, sigma_moment=SIGMA_MOMENT):
    """One replicate: ``(measured, nominal)`` Datasets of the same readings, and what was drawn.

    The true pull of each application is nominal × (1 − λ), λ ~ U(0, ``PULL_LOSS``)
    (``[simulation] pull_loss``); ``effects`` (``REALISTIC``) adds per load case a true
    attachment point off by ``load_offset_sd`` and a calibration error
    ``load_case_error_sd``, and a tracker mounted ``tracker_offset_sd`` off its nominal
    offset. The tracker's differential reading gets N(0, σ²) (the simulated sensor's
    σ/√2 on each absolute reading), the meter's wrench N(0, sd²) per component.
    ``measured`` carries the meter's wrench and its sd, ``nominal`` the loads' nominal wrench.
    """
    from stiffbayes.data.table import make_dataset
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import ForcePull, wrench_base
    from stiffbayes.mechanics.sensors import PointTracker

    fx = dict(effects or {})
    robot = load_robot("ur5")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x905E]))
    q = rng.uniform(-2.2, 2.2, (n_exp, 6))
    q[:, 1] = rng.uniform(-2.6, -0.6, n_exp)  # shoulder: the arm above the table, roughly
    case = np.arange(n_exp) % len(DIRECTIONS)
    dirs = np.array([np.asarray(d) / np.linalg.norm(d) for d in DIRECTIONS])
    offsets = np.tile(PULL_OFFSET, (len(DIRECTIONS), 1))
    offsets = offsets + rng.normal(0.0, fx.get("load_offset_sd", 0.0), offsets.shape)
    case_factor = 1.0 + rng.normal(0.0, fx.get("load_case_error_sd", 0.0), len(DIRECTIONS))
    factor = case_factor[case] * (1.0 - rng.uniform(0.0, PULL_LOSS, n_exp))
    tracker_true = np.asarray(TRACKER_OFFSET) + rng.normal(0.0, fx.get("tracker_offset_sd", 0.0), 3)
    y0, w_true = (np.asarray(a) for a in _physics(n_exp)(q, PULL_N * factor, dirs[case], offsets[case], np.tile(tracker_true, (n_exp, 1))))
    y = y0 + SIGMA * rng.standard_normal(y0.shape)
    sd = np.array([sigma_force] * 3 + [sigma_moment] * 3)
    w_meas = w_true + sd * rng.standard_normal(w_true.shape)
    pulls = {f"pull{i}": ForcePull(PULL_N, d, PULL_OFFSET, label=f"pull{i}") for i, d in enumerate(dirs)}
    w_nom = np.array([np.asarray(wrench_base(robot, pulls[f"pull{c}"], qi)) for c, qi in zip(case, q)])
    tracker = PointTracker(TRACKER_OFFSET, sigma=SIGMA)
    readings = {"tracker": y}
    measured = make_dataset(robot, {"tracker": tracker}, q, w_meas, readings, wrench_sd=np.tile(sd, (n_exp, 1)))
    nominal = make_dataset(robot, {"tracker": tracker}, q, w_nom, readings, loads=pulls)
    return measured, nominal, {"load_factors": factor.tolist(), "q": q, "force": PULL_N * factor, "direction": dirs[case],
                               "offset": offsets[case], "y0": y0, "w_true": w_true}


def simulate_protocol(seed: int, n_exp: int = N_EXP, *, effects=None, sigma_force=SIGMA_FORCE, sigma_moment=SIGMA_MOMENT):
    """One replicate through the simulator's own backends, one experiment at a time
    (:class:`~stiffbayes.hardware.sim.SimulatedRobot` with ``pull_loss``, its
    SimulatedSensor and :class:`~stiffbayes.hardware.sim.SimulatedForceMeter`): the same
    physics as :func:`simulate` with other noise draws, ~100x slower (``--protocol sim``)."""
    from stiffbayes.data.table import make_dataset
    from stiffbayes.hardware.sim import SimulatedForceMeter, SimulatedRobot
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import ForcePull, wrench_base
    from stiffbayes.mechanics.sensors import PointTracker

    robot = load_robot("ur5")
    sim = SimulatedRobot(robot, K_TRUE, seed=seed, effects={"pull_loss": PULL_LOSS, **(effects or {})})
    tracker = PointTracker(TRACKER_OFFSET, sigma=SIGMA)
    sensor = sim.sensor(tracker, name="tracker")
    meter = SimulatedForceMeter(sim, sigma_force, sigma_moment, seed=np.random.SeedSequence([seed, 0xF07]))
    pulls = {f"pull{i}": ForcePull(PULL_N, d, PULL_OFFSET, label=f"pull{i}") for i, d in enumerate(DIRECTIONS)}
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x905E]))
    q = rng.uniform(-2.2, 2.2, (n_exp, 6))
    q[:, 1] = rng.uniform(-2.6, -0.6, n_exp)
    vals, w_meas, w_nom, sds = [], [], [], []
    for i in range(n_exp):
        load = pulls[f"pull{i % len(pulls)}"]
        sim.move_joints(q[i])
        unloaded = sensor.read()
        meter.zero()
        sim.apply_load(load)
        loaded = sensor.read()
        w, sd = meter.read()
        sim.remove_load()
        vals.append(sensor.differential(unloaded, loaded))
        w_meas.append(w)
        sds.append(sd)
        w_nom.append(np.asarray(wrench_base(robot, load, q[i])))
    readings = {"tracker": np.array(vals)}
    measured = make_dataset(robot, {"tracker": tracker}, q, np.array(w_meas), readings, wrench_sd=np.array(sds))
    nominal = make_dataset(robot, {"tracker": tracker}, q, np.array(w_nom), readings, loads=pulls)
    return measured, nominal, {"load_factors": [f for _, f in sim.truth["load_factors"]]}


def sim_check(seed: int = 0, n_exp: int = N_EXP, n_check: int = 4) -> dict:
    """The batched physics against the SimulatedRobot protocol (move, read, tare, pull, read,
    remove) with the simulator's ``pull_loss`` replaced by the same drawn force: max |Δ|."""
    from stiffbayes.hardware.sim import SimulatedForceMeter, SimulatedRobot
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import ForcePull
    from stiffbayes.mechanics.sensors import PointTracker

    _, _, t = simulate(seed, n_exp)
    sim = SimulatedRobot(load_robot("ur5"), K_TRUE, seed=seed)
    sensor = sim.sensor(PointTracker(TRACKER_OFFSET, sigma=0.0))
    meter = SimulatedForceMeter(sim, 0.0, 0.0)
    dy = dw = 0.0
    for i in range(n_check):
        sim.move_joints(t["q"][i])
        u = sensor.read()
        meter.zero()
        sim.apply_load(ForcePull(float(t["force"][i]), t["direction"][i], t["offset"][i]))
        loaded, (w, _) = sensor.read(), meter.read()
        sim.remove_load()
        dy = max(dy, float(np.max(np.abs(sensor.differential(u, loaded) - t["y0"][i]))))
        dw = max(dw, float(np.max(np.abs(w - t["w_true"][i]))))
    return {"experiments": n_check, "max_abs_reading_diff_m": dy, "max_abs_wrench_diff": dw}


def interval_hits(dataset, method="laplace", seed=0, prob=0.95, **sizes):
    """(covered (6,), relative half-width (6,), z (6,)) of one fit: z = (mean log k − log k_true) / sd."""
    from stiffbayes.inference.fits import sample_design
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import prior_from_meta

    opts = dict(num_chains=1, num_samples=4000) if method == "laplace" else dict(num_chains=2, num_samples=500, num_warmup=500)
    opts.update(sizes)
    prior = prior_from_meta(dataset.meta)  # the default prior: nominal stiffness, width log 10
    samples, _, _ = sample_design(design_from_dataset(dataset, prior), prior, method=method, seed=seed, **opts)
    lk = np.asarray(samples["log_k"]).reshape(-1, 6)
    k = np.exp(lk)
    lo, med, hi = np.quantile(k, [(1 - prob) / 2, 0.5, (1 + prob) / 2], axis=0)
    z = (lk.mean(0) - np.log(K_TRUE)) / lk.std(0)
    return (lo <= K_TRUE) & (K_TRUE <= hi), (hi - lo) / (2 * med), z


def _summary(hits, widths, zs, n, prob=0.95):
    from scipy import stats

    band = stats.binom.interval(0.99, n, prob)
    count = hits.sum(0)
    return {"covered": count.tolist(), "rate": (count / n).tolist(), "band_99": [int(band[0]), int(band[1])],
            "inside_band": bool(np.all((count >= band[0]) & (count <= band[1]))),
            "pooled_rate": float(hits.mean()), "mean_rel_halfwidth": widths.mean(0).tolist(),
            "mean_z": zs.mean(0).tolist(), "rms_z": np.sqrt((zs**2).mean(0)).tolist()}


def study(n: int, n_exp: int, n_nuts: int = 0, effects=None, seed0: int = 1000, protocol: str = "batch") -> dict:
    res = {"eiv": ([], [], []), "nominal": ([], [], [])}
    nuts = ([], [], [])
    factors = []
    t0 = time.perf_counter()
    for r in range(n):
        measured, nominal, truth = (simulate if protocol == "batch" else simulate_protocol)(seed0 + r, n_exp, effects=effects)
        factors += truth["load_factors"]
        for name, ds in (("eiv", measured), ("nominal", nominal)):
            for acc, v in zip(res[name], interval_hits(ds, seed=r)):
                acc.append(v)
        if r < n_nuts:
            for acc, v in zip(nuts, interval_hits(measured, method="nuts", seed=r)):
                acc.append(v)
        if (r + 1) % 10 == 0:
            print(f"  {r + 1}/{n} replicates, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    out = {name: _summary(*(np.array(a) for a in accs), n) for name, accs in res.items()}
    if n_nuts:
        out["eiv_nuts"] = _summary(*(np.array(a) for a in nuts), n_nuts)
        out["eiv_nuts"]["laplace_same_replicates"] = _summary(*(np.array(a)[:n_nuts] for a in res["eiv"]), n_nuts)
    f = np.array(factors)
    out["true_over_nominal"] = {"mean": float(f.mean()), "min": float(f.min()), "max": float(f.max())}
    out["wall_s"] = time.perf_counter() - t0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="replicates (campaigns)")
    ap.add_argument("--n-exp", type=int, default=N_EXP, help="experiments per campaign")
    ap.add_argument("--nuts", type=int, default=0, help="refit the first K replicates' EIV data with NUTS")
    ap.add_argument("--realistic", action="store_true", help="add effects neither model has (module docstring)")
    ap.add_argument("--effects", type=json.loads, default=None, metavar="JSON",
                    help='other effects (keys of REALISTIC), e.g. \'{"load_offset_sd": 0.002}\'; output *_effects.json')
    ap.add_argument("--protocol", choices=("batch", "sim"), default="batch",
                    help="batch: the simulator's physics in one jitted call per campaign; sim: its backends one experiment at a time")
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args(argv)
    effects = REALISTIC if a.realistic else a.effects
    if effects and set(effects) - set(REALISTIC):
        ap.error(f"--effects: unknown key {sorted(set(effects) - set(REALISTIC))[0]!r} (known: {', '.join(REALISTIC)})")
    out = {"k_true": K_TRUE.tolist(), "sigma_tracker_m": SIGMA, "n_exp": a.n_exp, "pull_nominal_N": PULL_N,
           "pull_loss_max": PULL_LOSS, "sigma_force_N": SIGMA_FORCE, "sigma_moment_Nm": SIGMA_MOMENT,
           "effects": {"pull_loss": PULL_LOSS, **(effects or {})}, "fit": "laplace (every sigma known: plain Gaussian draws)",
           "replicates": "simulated protocol data sets of campaign size (fixed n_exp, random poses), not the adaptive loop",
           "protocol": a.protocol, "sim_check": sim_check(), **study(a.n, a.n_exp, a.nuts, effects, protocol=a.protocol)}
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / ("measured_loads_coverage" + ("_realistic" if a.realistic else "_effects" if a.effects else "") + ("_sim" if a.protocol == "sim" else "") + ".json")
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{a.n} campaigns x {a.n_exp} pulls of {PULL_N:g} N (true = nominal x {out['true_over_nominal']['mean']:.4f} on average, "
          f"{out['true_over_nominal']['min']:.4f}..{out['true_over_nominal']['max']:.4f}); 95 % intervals, 99 % band "
          f"{out['eiv']['band_99']}")
    rows = [("eiv", "measured loads (EIV)"), ("nominal", "nominal loads (today)")] + ([("eiv_nuts", f"EIV, NUTS ({a.nuts})")] if a.nuts else [])
    for key, label in rows:
        s = out[key]
        print(f"  {label:<24} covered {s['covered']}  inside band: {s['inside_band']}  pooled {s['pooled_rate']:.3f}  "
              f"mean z {np.round(s['mean_z'], 2).tolist()}  half-width {np.round(s['mean_rel_halfwidth'], 3).tolist()}")
    print(f"wrote {path} ({out['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
