"""Throughput of the batched, jitted kinematics against pinocchio in a Python loop.

    .venv/bin/python experiments/kinematics_benchmark.py [--n 100000] [--n-pin 10000] [--repeats 15] [--runs 3]

stiffbayes: the public ``jacobian_base(ur5, q)`` (the target), ``fk`` and
``joint_frames`` on ``n`` random UR5 configurations in one call each, exactly as a
user calls them (NumPy input, jitted internally), timed after a warm-up call, best of
``repeats``. ``jacobian_base`` runs the compiled kernel (``_kinematics_cpu``) when it
is built; ``jacobian_base_jax_core`` times the pure-JAX core it replaces (what runs
without the kernel, and what gives the derivatives) in the same run. pinocchio, for
each of ``n_pin`` of the same configurations in a Python loop (the way it is called
from Python), best of ``repeats``:

* Jacobian: ``computeJointJacobians`` + ``getFrameJacobian(LOCAL_WORLD_ALIGNED)`` at
  the TCP frame (issue 2; ``getFrameJacobian`` places the frame itself, so
  ``updateFramePlacements`` is not needed and is not timed),
* fk: ``framesForwardKinematics`` + ``oMf[tcp]``,
* joint frames: ``forwardKinematics`` + ``oMi[1..n]``.

The pinocchio model is the independent test oracle built from the raw TOML numbers
(``tests/pin_oracle.py``). The machine is shared, so one invocation makes ``runs``
rounds, each timing stiffbayes and pinocchio back to back, and reports the per-round
ratios (wall clock and ``time.process_time``, which other processes do not inflate
as much) and their spread; the headline is the median round. Prints the figures and
writes ``experiments/results/kinematics_benchmark.json``. Target: >= 10x pinocchio's
per-configuration throughput for ``jacobian_base``, identical to 1e-12.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import jax  # noqa: E402
import pinocchio as pin  # noqa: E402
from pin_oracle import pinocchio_model  # noqa: E402

import stiffbayes as sb  # noqa: E402
from stiffbayes.kinematics import _native  # noqa: E402
from stiffbayes.kinematics import chain as kin  # noqa: E402


def _best(fn, repeats):
    """Best wall-clock and best CPU time (time.process_time) of ``repeats`` calls."""
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(walls), min(cpus)


def _cpu_flag(flag):
    try:
        return flag in Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return None


def _spread(values):
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "runs": values}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--n-pin", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "kinematics_benchmark.json"))
    args = ap.parse_args(argv)

    robot = sb.load_robot("ur5")
    n_joints = robot.n_joints
    rng = np.random.default_rng(0)
    q = rng.uniform(np.asarray(robot.lower), np.asarray(robot.upper), (args.n, n_joints))
    sub = q[: args.n_pin]
    n_pin = sub.shape[0]

    model = pinocchio_model("ur5")
    data = model.createData()
    fid = model.getFrameId("tcp")
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    out_j = np.empty((n_pin, 6, n_joints))
    out_t = np.empty((n_pin, 4, 4))
    out_f = np.empty((n_pin, n_joints, 4, 4))

    def pin_jacobian():
        for k in range(n_pin):
            pin.computeJointJacobians(model, data, sub[k])
            out_j[k] = pin.getFrameJacobian(model, data, fid, lwa)

    def pin_fk():
        for k in range(n_pin):
            pin.framesForwardKinematics(model, data, sub[k])
            out_t[k] = data.oMf[fid].homogeneous

    def pin_frames():
        for k in range(n_pin):
            pin.forwardKinematics(model, data, sub[k])
            for i in range(n_joints):
                out_f[k, i] = data.oMi[i + 1].homogeneous

    @jax.jit
    def core(robot, q):
        cst = kin._chain_constants(robot)
        return kin._jacobian_any_jax(q, robot.offsets, cst.a, cst.a_rz, cst.t)

    def jax_core(robot, q):  # the public function's path without the kernel (same checks)
        return core(kin._shared(robot), kin._check_q(robot, q))

    cases = {
        "jacobian_base": (sb.jacobian_base, pin_jacobian, out_j),
        "jacobian_base_jax_core": (jax_core, pin_jacobian, out_j),
        "fk": (sb.fk, pin_fk, out_t),
        "joint_frames": (sb.joint_frames, pin_frames, out_f),
    }

    result = {"robot": "ur5", "n_configurations_stiffbayes": args.n, "n_configurations_pinocchio": n_pin,
              "repeats": args.repeats, "runs": args.runs, "functions": {}}
    first_call, values = {}, {}
    for name, (sb_fn, pin_fn, pin_out) in cases.items():
        t0 = time.perf_counter()
        values[name] = np.asarray(jax.block_until_ready(sb_fn(robot, q)))  # warm-up: compilation
        first_call[name] = time.perf_counter() - t0
        pin_fn()

    rounds = {name: {"sb_wall": [], "sb_cpu": [], "pin_wall": [], "pin_cpu": []} for name in cases}
    for _ in range(args.runs):
        for name, (sb_fn, pin_fn, _) in cases.items():
            w, c = _best(lambda: jax.block_until_ready(sb_fn(robot, q)), args.repeats)
            rounds[name]["sb_wall"].append(w / args.n)
            rounds[name]["sb_cpu"].append(c / args.n)
            w, c = _best(pin_fn, args.repeats)
            rounds[name]["pin_wall"].append(w / n_pin)
            rounds[name]["pin_cpu"].append(c / n_pin)

    lines = []
    for name, (_, _, pin_out) in cases.items():
        r = rounds[name]
        diff = float(np.abs(values[name][:n_pin] - pin_out).max())
        ratio_wall = [p / s for p, s in zip(r["pin_wall"], r["sb_wall"])]
        ratio_cpu = [p / s for p, s in zip(r["pin_cpu"], r["sb_cpu"])]
        entry = {
            "stiffbayes_first_call_s": first_call[name],
            "stiffbayes_per_config_us": _spread([x * 1e6 for x in r["sb_wall"]]),
            "stiffbayes_cpu_per_config_us": _spread([x * 1e6 for x in r["sb_cpu"]]),
            "pinocchio_per_config_us": _spread([x * 1e6 for x in r["pin_wall"]]),
            "pinocchio_cpu_per_config_us": _spread([x * 1e6 for x in r["pin_cpu"]]),
            "speedup_wall": _spread(ratio_wall),
            "speedup_cpu_time": _spread(ratio_cpu),
            "max_abs_difference": diff,
        }
        result["functions"][name] = entry
        lines.append(
            f"{name:14s} stiffbayes {entry['stiffbayes_per_config_us']['median']:.3f} us/config "
            f"(cpu {entry['stiffbayes_cpu_per_config_us']['median']:.3f}), pinocchio "
            f"{entry['pinocchio_per_config_us']['median']:.3f} us/config: speed-up "
            f"{entry['speedup_wall']['median']:.1f}x wall [{entry['speedup_wall']['min']:.1f}-"
            f"{entry['speedup_wall']['max']:.1f}], {entry['speedup_cpu_time']['median']:.1f}x cpu "
            f"[{entry['speedup_cpu_time']['min']:.1f}-{entry['speedup_cpu_time']['max']:.1f}]; "
            f"max |diff| {diff:.1e}; first call {first_call[name]:.2f} s"
        )

    jac = result["functions"]["jacobian_base"]
    # flat keys of the target figure (jacobian_base, median round), as in earlier versions
    result.update({
        "stiffbayes_per_config_us": jac["stiffbayes_per_config_us"]["median"],
        "stiffbayes_configs_per_s": 1e6 / jac["stiffbayes_per_config_us"]["median"],
        "pinocchio_per_config_us": jac["pinocchio_per_config_us"]["median"],
        "pinocchio_configs_per_s": 1e6 / jac["pinocchio_per_config_us"]["median"],
        "speedup_per_config": jac["speedup_wall"]["median"],
        "speedup_per_config_cpu_time": jac["speedup_cpu_time"]["median"],
        "max_abs_difference": jac["max_abs_difference"],
        "target_speedup": 10.0,
        "target_max_difference": 1e-12,
        "meets_targets": bool(jac["speedup_wall"]["median"] >= 10.0 and jac["max_abs_difference"] <= 1e-12),
        "native_kernel": _native.available(),
        "cpu_avx512f": _cpu_flag("avx512f"),
        "cpu_avx2": _cpu_flag("avx2"),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "jax": jax.__version__,
        "jax_devices": [str(d) for d in jax.devices()],
        "pinocchio": pin.__version__,
    })
    print(f"UR5, {args.n} configurations (stiffbayes, one call) vs {n_pin} (pinocchio, Python loop); "
          f"best of {args.repeats}, median [min-max] of {args.runs} rounds")
    print("\n".join(lines))
    print(f"target: jacobian_base >= 10x wall-clock, max |dJ| <= 1e-12 -> "
          f"{'met' if result['meets_targets'] else 'NOT met'}; load average {result['load_average_1min']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
