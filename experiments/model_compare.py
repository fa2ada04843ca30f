"""How often ``fit --compare`` picks the generating model, and the coverage of the matching model (issue 12).

For each replicate r and each generating effect set (ideal = vjm, harmonic_drive = hd,
links = links) a UR5 data set is simulated (random poses, a 5 kg mass on a 0.3 m arm and
an 80 N pull, a pose tracker with sigma 1e-5), the three models are fitted by Laplace and
compared by PSIS-LOO (stiffbayes.inference.compare). Prints, per generator, the fraction
of replicates whose preferred model is the generating one (ideal: vjm or a tie) and the
fraction of joints whose 95 % interval under the matching model holds the truth.

    python experiments/model_compare.py --reps 10 --n 16 --out experiments/results/model_compare.json
        [--workers N | --scheduler tcp://host:8786 | --serial]

The replicates run on a local Dask cluster unless ``--serial`` (experiments/_replicates.py);
each is seeded by its index, so the picks and intervals are the same however they ran.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

if str(Path(__file__).resolve().parent) not in sys.path:  # _replicates.py lies beside this script
    sys.path.insert(0, str(Path(__file__).resolve().parent))
import _replicates  # noqa: E402 - the replicate runner (serial, LocalCluster or a Dask scheduler)

_replicates.pin_threads()  # the workers' thread settings here too, before NumPy/JAX load: same bits serial or not

import numpy as np  # noqa: E402


def simulate(effects, n, seed, sigma=1e-5):
    from stiffbayes.data.table import make_dataset
    from stiffbayes.design.protocols import random_design
    from stiffbayes.hardware.envelope import default_envelope
    from stiffbayes.hardware.sim import SimulatedRobot
    from stiffbayes.hardware.sim_effects import realistic_effects
    from stiffbayes.kinematics.robots import load_robot
    from stiffbayes.mechanics.loads import ForcePull, HangingMass, wrench_base
    from stiffbayes.mechanics.sensors import PoseTracker, differential

    rob = load_robot("ur5")
    k = np.asarray(rob.nominal_stiffness, dtype=np.float64)
    real = realistic_effects(rob, k)
    sim = SimulatedRobot(rob, k, seed=seed, effects={key: real[key] for key in effects} or None)
    sensor = PoseTracker(np.array([0.1, 0.0, 0.0]), sigma)
    backend = sim.sensor(sensor, sigma=sigma, name="pose")
    loads = {"mass": HangingMass(5.0, np.array([0.3, 0.0, 0.0])), "pull": ForcePull(80.0, np.array([1.0, 0.0, 0.0]))}
    qs, ws, vs = [], [], []
    for q in random_design(rob, n, seed=seed, envelope=default_envelope(rob)):
        for ld in loads.values():
            u, l = sim.measure(q, ld, backend)
            qa = sim.actual_q()
            qs.append(qa)
            ws.append(np.asarray(wrench_base(rob, ld, qa)))
            vs.append(np.asarray(differential(sensor, u, l)))
    return make_dataset("ur5", {"pose": sensor}, np.array(qs), np.array(ws), {"pose": np.array(vs)}, loads=loads), k


GENERATORS = {"vjm": [], "hd": ["harmonic_drive"], "links": ["links"]}


def _compare_replicate(gen, n, r):
    """Replicate r of generator ``gen``: (preferred, tie, covered per joint, wall time); data seeded 1000 + r."""
    from stiffbayes.inference.compare import compare_models

    warnings.simplefilter("ignore")
    ds, k = simulate(GENERATORS[gen], n, seed=1000 + r)
    t = time.perf_counter()
    res = compare_models(ds, ("vjm", "hd", "links"), num_chains=1, num_samples=1000, seed=r)
    wall = time.perf_counter() - t
    d = res["posteriors"][gen].to_dict(0.95)
    covered = [bool(j["ci_low"] <= kj <= j["ci_high"]) for j, kj in zip(d["joints"], k)]
    return res["preferred"], bool(res["tie"]), covered, wall


def main():
    import functools

    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--out", default=None)
    _replicates.add_arguments(ap)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    opts = _replicates.options(a)
    out, digests = {}, []
    with _replicates.session(opts) as rep:
        for gen in GENERATORS:
            reps = _replicates.map_replicates(functools.partial(_compare_replicate, gen, a.n), range(a.reps), **rep)
            digests.append(_replicates.digest([x[:3] for x in reps]))
            picks, covered, times = [], [], []
            for r, (preferred, tie, cov, wall) in enumerate(reps):
                picks.append(preferred == gen or (gen == "vjm" and tie))
                covered += cov
                times.append(wall)
                print(gen, r, preferred, "tie" if tie else "", f"{wall:.1f}s", flush=True)
            out[gen] = {"pick_rate": float(np.mean(picks)), "coverage_95": float(np.mean(covered)), "n_joints": len(covered),
                        "compare_s_median": float(np.median(times))}
            print(gen, out[gen], flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"reps": a.reps, "n_poses": a.n, "results": out, "replicates_ran": _replicates.describe(opts),
                       "replicates_sha256": _replicates.digest(digests)}, f, indent=2)


if __name__ == "__main__":
    main()
