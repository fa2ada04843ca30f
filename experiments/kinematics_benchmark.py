"""Throughput of the batched, jitted geometric Jacobian against pinocchio in a Python loop.

    .venv/bin/python experiments/kinematics_benchmark.py [--n 100000] [--n-pin 10000] [--repeats 5]

stiffbayes: ``jacobian_base(ur5, q)`` on ``n`` random UR5 configurations in one call
(jit + vmap), timed after a warm-up call, best of ``repeats``. pinocchio: for each of
``n_pin`` of the same configurations, ``computeJointJacobians`` +
``updateFramePlacements`` + ``getFrameJacobian(LOCAL_WORLD_ALIGNED)`` at the TCP frame,
in a Python loop (the way it is called from Python), best of ``repeats``. The
pinocchio model is the independent test oracle built from the raw TOML numbers
(``tests/pin_oracle.py``). Prints the figures and writes
``experiments/results/kinematics_benchmark.json``. Target: >= 10x pinocchio's
per-configuration throughput, identical to 1e-12.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import jax  # noqa: E402
import pinocchio as pin  # noqa: E402

import stiffbayes as sb  # noqa: E402
from pin_oracle import pinocchio_model  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--n-pin", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "kinematics_benchmark.json"))
    args = ap.parse_args(argv)

    robot = sb.load_robot("ur5")
    rng = np.random.default_rng(0)
    q = rng.uniform(np.asarray(robot.lower), np.asarray(robot.upper), (args.n, robot.n_joints))

    # stiffbayes: warm-up (compilation), then best of repeats
    t0 = time.perf_counter()
    j_sb = np.asarray(jax.block_until_ready(sb.jacobian_base(robot, q)))
    first_call = time.perf_counter() - t0
    times_sb, cpu_sb = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(sb.jacobian_base(robot, q))
        times_sb.append(time.perf_counter() - t0)
        cpu_sb.append(time.process_time() - c0)
    best_sb, best_cpu_sb = min(times_sb), min(cpu_sb)

    # pinocchio: Python loop over a subset
    model = pinocchio_model("ur5")
    data = model.createData()
    fid = model.getFrameId("tcp")
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    sub = q[: args.n_pin]
    j_pin = np.empty((sub.shape[0], 6, robot.n_joints))
    times_pin, cpu_pin = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(sub.shape[0]):
            pin.computeJointJacobians(model, data, sub[k])
            pin.updateFramePlacements(model, data)
            j_pin[k] = pin.getFrameJacobian(model, data, fid, lwa)
        times_pin.append(time.perf_counter() - t0)
        cpu_pin.append(time.process_time() - c0)
    best_pin, best_cpu_pin = min(times_pin), min(cpu_pin)

    per_sb = best_sb / args.n
    per_pin = best_pin / sub.shape[0]
    max_diff = float(np.abs(j_sb[: sub.shape[0]] - j_pin).max())
    result = {
        "robot": "ur5",
        "n_configurations_stiffbayes": args.n,
        "n_configurations_pinocchio": int(sub.shape[0]),
        "repeats": args.repeats,
        "stiffbayes_first_call_s": first_call,
        "stiffbayes_best_s": best_sb,
        "stiffbayes_per_config_us": per_sb * 1e6,
        "stiffbayes_configs_per_s": 1.0 / per_sb,
        "pinocchio_best_s": best_pin,
        "pinocchio_per_config_us": per_pin * 1e6,
        "pinocchio_configs_per_s": 1.0 / per_pin,
        "speedup_per_config": per_pin / per_sb,
        "stiffbayes_cpu_per_config_us": best_cpu_sb / args.n * 1e6,
        "pinocchio_cpu_per_config_us": best_cpu_pin / sub.shape[0] * 1e6,
        "speedup_per_config_cpu_time": (best_cpu_pin / sub.shape[0]) / (best_cpu_sb / args.n),
        "max_abs_difference": max_diff,
        "target_speedup": 10.0,
        "target_max_difference": 1e-12,
        "meets_targets": bool(per_pin / per_sb >= 10.0 and max_diff <= 1e-12),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "jax": jax.__version__,
        "jax_devices": [str(d) for d in jax.devices()],
        "pinocchio": pin.__version__,
    }
    print(
        f"stiffbayes jacobian_base: {args.n} configs in {best_sb * 1e3:.1f} ms (best of {args.repeats}) = "
        f"{per_sb * 1e6:.3f} us/config; first call (compile) {first_call:.2f} s\n"
        f"pinocchio loop:           {sub.shape[0]} configs in {best_pin * 1e3:.1f} ms = {per_pin * 1e6:.3f} us/config\n"
        f"speed-up per configuration: {per_pin / per_sb:.1f}x wall-clock, "
        f"{result['speedup_per_config_cpu_time']:.1f}x in CPU time (target >= 10x); "
        f"max |dJ| = {max_diff:.2e} (target <= 1e-12); load average {result['load_average_1min']}"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
