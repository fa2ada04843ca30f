"""Does a design that knows the hd model do better on harmonic-drive joints? (issue 12, part 4)

The simulated UR5 has harmonic-drive joints at the realistic magnitude of
``stiffbayes.hardware.sim_effects.realistic_effects`` (K1 = 0.65 K2, K3 = 1.3 K2, T1/T2 =
29/108 Nm for joints 1-3 and 7/25 Nm for the wrist: Harmonic Drive CSF/HFUS catalogue
sizes 32 and 20), nothing else. The rig: the demo's tracker (20 µm), hanging masses of
1, 2.5 and 5 kg on a 0.45 m cantilever and pulls of 20 and 60 N. Each replicate runs
two adaptive campaigns of ``--experiments`` experiments with the same truth and noise,
both fitted by the ``hd`` model (Laplace updates and final fit):

- ``hd-design``: the design scores candidates with the hd model's readings (the gravity
  preload of each pose included) on the slopes block with the breakpoints marginalised
  (A, D) (``next_experiment(hd=...)``, what a campaign with ``model = "hd"`` does);
- ``vjm-design``: the same campaign whose design ignores the curve (the linear-spring
  criteria on the K2 draws: what the design did before).

It reports per arm: the chosen loads, where the joint torques of the experiments end on
the curve (below T1, between, above T2: the windows the data probe), and the final fit's
error and 95 % coverage of K2 (the reported stiffness), K1 and K3 of every joint, and
the mean relative half-width of K2. Writes ``experiments/results/hd_design.json``.

    .venv/bin/python experiments/hd_design.py [--replicates 8] [--experiments 12] [--criterion A] [--workers 2]
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import tempfile
import time
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # _replicates.py lies beside this script
    sys.path.insert(0, str(Path(__file__).resolve().parent))
import _replicates  # noqa: E402 - the replicate runner (serial, LocalCluster or a Dask scheduler)

_replicates.pin_threads()

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
MASSES = (1.0, 2.5, 5.0)
PULLS = (20.0, 60.0)


def _rig():
    from stiffbayes.campaign.rig import rig_from_dict

    loads = {f"mass_{m:g}kg": {"type": "hanging_mass", "mass": m, "offset": [0.45, 0.0, 0.0]} for m in MASSES}
    loads.update({f"pull_{f:g}N": {"type": "force_pull", "force": f, "direction": [0.0, 1.0, 0.0], "offset": [0.0, 0.0, 0.1]} for f in PULLS})
    return rig_from_dict({
        "robot": "ur5",
        "sensors": {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}},
        "loads": loads,
        "safety": {"table_z": 0.0, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="hd_design rig")


def _replicate(arm: str, n_exp: int, criterion: str, i: int) -> dict:
    from stiffbayes.campaign import loop as L
    from stiffbayes.campaign.store import CampaignStore
    from stiffbayes.mechanics.elastostatics import gravity_torques, joint_torques
    from stiffbayes.mechanics.loads import wrench_base

    if arm == "vjm-design":  # the design ignores the curve (the campaign's fit still is hd)
        L._Fitter.hd = lambda self, step: None
    rig = _rig()
    seed = 1000 + i
    sim = L.simulation_from_dict({"truth_seed": seed, "seed": seed, "harmonic_drive": True}, rig.robot, "hd_design")
    s = L.CampaignSettings(strategy="adaptive", criterion=criterion, target=1e-3, max_experiments=n_exp, seed=seed, n_candidates=256,
                           laplace_draws=400, final_method="laplace", refine=False, model="hd")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = L.run_campaign(L.CampaignConfig(rig=rig, settings=s, simulation=sim, source="hd_design"), Path(d) / "c.db", progress=False)
        wall = time.perf_counter() - t0
        with CampaignStore(Path(d) / "c.db", create=False) as st:
            exps = st.experiments()
    exps = exps[exps.status == "measured"]
    hd = sim["effects"]["harmonic_drive"]
    truth = {key: np.asarray(hd[key], dtype=np.float64) for key in ("k1", "k2", "k3")}
    q = np.stack([np.asarray(v, dtype=np.float64) for v in exps.q])
    w = np.stack([np.asarray(wrench_base(rig.robot, rig.loads[int(li)], qi)) for li, qi in zip(exps.load_index, q)])
    tau_g, tau_w = np.asarray(gravity_torques(rig.robot, q)), np.asarray(joint_torques(rig.robot, q, w))
    end = np.abs(tau_g + tau_w)
    region = np.where(end < np.asarray(hd["t1"]), 0, np.where(end > np.asarray(hd["t2"]), 2, 1))  # (E, n)
    post = res.posterior
    log_k2 = post.log_k_draws()
    h = post.hd_draws()
    draws = {"k2": log_k2, "k1": log_k2 + h[:, 0], "k3": log_k2 + h[:, 1]}
    out = {"loads": [int(v) for v in exps.load_index], "region_counts": [[int(np.sum(region[:, j] == r)) for r in range(3)] for j in range(6)],
           "wall_s": wall}
    for key, d in draws.items():
        lo, hi = np.quantile(d, [0.025, 0.975], axis=0)
        t = np.log(truth[key])
        out[f"{key}_log_error"] = list(np.median(d, axis=0) - t)
        out[f"{key}_covered"] = [bool(v) for v in (lo <= t) & (t <= hi)]
        out[f"{key}_rel_halfwidth"] = list(0.5 * (np.exp(hi) - np.exp(lo)) / np.exp(np.median(d, axis=0)))
    return out


def _summary(reps: list) -> dict:
    n_loads = len(MASSES) + len(PULLS)
    loads = np.bincount(np.concatenate([r["loads"] for r in reps]), minlength=n_loads)
    regions = np.sum([r["region_counts"] for r in reps], axis=0)  # (n, 3)
    out = {"load_counts": {name: int(c) for name, c in zip([f"mass_{m:g}kg" for m in MASSES] + [f"pull_{f:g}N" for f in PULLS], loads)},
           "torque_end_region_counts_per_joint": {f"joint{j + 1}": {"below_t1": int(c[0]), "t1_t2": int(c[1]), "above_t2": int(c[2])}
                                                   for j, c in enumerate(regions)},
           "wall_s_mean": float(np.mean([r["wall_s"] for r in reps]))}
    for key in ("k2", "k1", "k3"):
        err = np.asarray([r[f"{key}_log_error"] for r in reps])
        cov = np.asarray([r[f"{key}_covered"] for r in reps])
        hw = np.asarray([r[f"{key}_rel_halfwidth"] for r in reps])
        out[key] = {"rms_log_error_per_joint": list(np.sqrt(np.mean(err ** 2, axis=0))), "rms_log_error": float(np.sqrt(np.mean(err ** 2))),
                    "coverage_per_joint": list(np.mean(cov, axis=0)), "coverage": float(np.mean(cov)),
                    "mean_rel_halfwidth": float(np.mean(hw))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replicates", type=int, default=8)
    ap.add_argument("--experiments", type=int, default=12)
    ap.add_argument("--criterion", default="A", choices=("A", "D"))
    ap.add_argument("--out", default=str(RESULTS / "hd_design.json"))
    _replicates.add_arguments(ap)
    a = ap.parse_args(argv)
    opts = _replicates.options(a)
    result = {"replicates": a.replicates, "experiments": a.experiments, "criterion": a.criterion, "masses_kg": MASSES, "pulls_N": PULLS,
              "replicates_ran": _replicates.describe(opts), "arms": {}}
    t0 = time.perf_counter()
    with _replicates.session(opts) as rep:
        for arm in ("hd-design", "vjm-design"):
            reps = _replicates.map_replicates(functools.partial(_replicate, arm, a.experiments, a.criterion), range(a.replicates), **rep)
            result["arms"][arm] = _summary(reps)
            result["arms"][arm]["replicates"] = reps
            s = result["arms"][arm]
            print(f"{arm}: loads {s['load_counts']}")
            for key in ("k2", "k1", "k3"):
                print(f"  {key}: rms log error {s[key]['rms_log_error']:.3f}, coverage {s[key]['coverage']:.2f}, "
                      f"mean rel half-width {s[key]['mean_rel_halfwidth']:.3f}")
            print("  torque ends (below T1 / T1-T2 / above T2) per joint:",
                  " ".join(f"{v['below_t1']}/{v['t1_t2']}/{v['above_t2']}" for v in s["torque_end_region_counts_per_joint"].values()))
    result["wall_s"] = time.perf_counter() - t0
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {a.out} ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
