"""Issue 13 figures: a 6-D pose tracker on the fake UR controller vs the simulated demo, and the reader's latency.

1. The demo's rig (``stiffbayes.campaign.config.DEMO_RIG``: UR5, hanging masses and 80 N
   cable pulls) with its point tracker replaced by a 6-D pose tracker at the same tool
   offset, the demo's campaign settings (adaptive, criterion A, ±10 % on every joint; at
   most 80 experiments here, the demo's 40 being too few for σ_model = 1e-4; the final fit
   Laplace for both, for speed), the demo's hidden truth
   (``draw_true_stiffness(ur5, seed)``):

   - **simulated**: ``stiffbayes.campaign.loop.run_campaign`` on the simulator (the
     model's own noise, σ_model on each of the six components);
   - **hardware**: ``stiffbayes.campaign.hardware_session.run_campaign`` armed, on the
     fake UR controller (real ur_rtde; its plant ``SimPlant`` with the same truth, gravity,
     motions 25 times faster than real time), loads by the fake's force rig, the pose read
     by the ``natnet`` driver (the real ``natnet`` client) from the fake Motive server
     streaming the plant's TCP pose at 120 Hz with frame noise such that one
     *differential* reading (loaded − unloaded, 10 frames each) has σ = 20 µm per axis
     and 0.1 mrad per rotation component, 4 ms latency, its clock 1234.5 s off.

   The sensor model's σ is one number for all six components (``PoseTracker.sigma``);
   both runs use σ_model = 1e-4 (the rotation's 0.1 mrad; conservative for the 20 µm
   positions): a per-component σ would need the sensor model to carry one.

2. Latency: 50 ``read()`` calls of the 120 Hz NatNet tracker on the arm at rest (the
   campaign calls ``read()`` right after ``is_steady`` + dwell, so the settle-to-reading
   time is the call's duration): median, 95th percentile, maximum.

Run: ``.venv/bin/python experiments/tracker_campaign.py [--seed 0] [--max-experiments 80]``;
prints the figures and writes ``experiments/results/tracker_campaign.json``. About 5-10
minutes on 2 cores (the fake controller's start, two campaigns).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import pathlib
import tempfile
import time

import numpy as np

POS_DIFF_SD, ROT_DIFF_SD, N_AVG = 20e-6, 1e-4, 10


def _rig_dict(sigma: float, hardware: dict | None):
    from stiffbayes.campaign.config import DEMO_RIG

    d = copy.deepcopy(DEMO_RIG)
    off = d["sensors"]["tracker"]["offset"]
    d["name"] = "demo-ur5-pose-tracker"
    d["sensors"] = {"tracker": {"type": "pose_tracker", "offset": off, "sigma": sigma}}
    if hardware is not None:
        d["hardware"] = hardware
    return d


def _config(seed: int, sigma: float, max_experiments: int, hardware: dict | None = None):
    from stiffbayes.campaign.config import CampaignConfig, demo_config
    from stiffbayes.campaign.rig import rig_from_dict

    demo = demo_config(seed, max_experiments=max_experiments)
    rig = rig_from_dict(_rig_dict(sigma, hardware), where="tracker-campaign rig")
    settings = dataclasses.replace(demo.settings, final_method="laplace")
    return CampaignConfig(rig=rig, settings=settings, simulation=demo.simulation, source="tracker_campaign"), demo


def _outcome(res, k_true):
    summ = res.summary()
    inside = (summ.ci_low.to_numpy() <= k_true) & (k_true <= summ.ci_high.to_numpy())
    return {"n_experiments": int(res.n_experiments), "reached_target": bool(res.reached_target),
            "stopped_reason": res.stopped_reason, "experiments_to_target": res.experiments_to_target(),
            "rel_halfwidth": [float(x) for x in summ.rel_halfwidth], "truth_inside_95": [bool(x) for x in inside]}


def simulated(seed, sigma, max_experiments, d):
    from stiffbayes.campaign.loop import run_campaign

    cfg, demo = _config(seed, sigma, max_experiments)
    t0 = time.perf_counter()
    res = run_campaign(cfg, d / "sim.db", progress=False, out=lambda s: None)
    out = _outcome(res, np.asarray(demo.simulation["k_true"]))
    out["wall_s"] = time.perf_counter() - t0
    return out


def hardware(seed, sigma, max_experiments, d):
    from stiffbayes.campaign import hardware_session
    from stiffbayes.hardware.natnet_tracker import NatNetTracker
    from stiffbayes.testing.fake_natnet import FakeNatNetServer
    from stiffbayes.testing.fake_ur import FakeURController

    _, demo = _config(seed, sigma, max_experiments)
    k_true = np.asarray(demo.simulation["k_true"])
    fake = FakeURController(log_path=d / "fake.jsonl", plant="stiffbayes.testing.fake_ur:SimPlant",
                            plant_kwargs={"k_true": k_true.tolist(), "seed": 0}, control_hz=125.0, plant_hz=5.0,
                            time_scale=25.0, finish_delay_s=0.05, start_timeout=300.0)
    fake.start()
    f = np.sqrt(N_AVG / 2)  # frame sd from the differential's: sd_diff = sd_frame sqrt(2 / N_AVG)
    body = np.eye(4)
    body[:3, 3] = _rig_dict(sigma, None)["sensors"]["tracker"]["offset"]  # the body's pivot: the rig sensor's tracked point
    srv = FakeNatNetServer(fake.tcp_pose, body_in_tool=body, noise_m=POS_DIFF_SD * f, noise_rad=ROT_DIFF_SD * f,
                           latency_s=0.004, seed=seed)
    try:
        hw = {"robot": "ur", "host": fake.host, "tool_mass": 0.3, "tool_cog": [0.0, 0.0, 0.05], "load_handler": "automatic",
              "force_rig": {"driver": "fake-ur-force-rig", "host": fake.host, "timeout": 30.0},
              "sensors": {"tracker": {"driver": "natnet", "server": "127.0.0.1", "command_port": srv.command_port,
                                      "rigid_body": "tool_body", "n_average": N_AVG, "timeout_s": 1.0, "latency_s": 0.004}}}
        cfg, _ = _config(seed, sigma, max_experiments, hw)
        t0 = time.perf_counter()
        res = hardware_session.run_campaign(cfg, d / "hw.db", armed=True, confirm=lambda m: True, out=lambda s: None,
                                            progress=False)
        out = _outcome(res, k_true)
        out["wall_s"] = time.perf_counter() - t0
        # latency: read() calls on the arm at rest (the campaign reads right after is_steady + dwell)
        durations = []
        with NatNetTracker.from_config({"server": "127.0.0.1", "command_port": srv.command_port, "rigid_body": 1,
                                        "n_average": N_AVG, "latency_s": 0.004}, where="latency") as tr:
            for _ in range(50):
                t = time.perf_counter()
                tr.read()
                durations.append(time.perf_counter() - t)
                time.sleep(0.02)
        dur = np.asarray(durations)
        out["latency_s"] = {"n": int(dur.size), "median": float(np.median(dur)), "p95": float(np.quantile(dur, 0.95)),
                            "max": float(dur.max()), "rate_hz": srv.rate_hz, "n_average": N_AVG}
        return out
    finally:
        srv.unplug()
        fake.stop()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-experiments", type=int, default=80)
    ap.add_argument("--sigma-model", type=float, default=1e-4, help="the pose tracker's model sigma (all components)")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "tracker_campaign.json"))
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        d = pathlib.Path(tmp)
        sim = simulated(a.seed, a.sigma_model, a.max_experiments, d)
        print(f"simulated: {sim['n_experiments']} experiments ({sim['wall_s']:.0f} s)", flush=True)
        hw = hardware(a.seed, a.sigma_model, a.max_experiments, d)
    result = {"seed": a.seed, "sigma_model": a.sigma_model, "instrument": {"pos_diff_sd_m": POS_DIFF_SD,
              "rot_diff_sd_rad": ROT_DIFF_SD, "n_average": N_AVG, "rate_hz": 120.0}, "target": 0.10,
              "simulated": sim, "hardware": hw}
    print(f"6-D pose tracker (differential sd {POS_DIFF_SD * 1e6:g} um, {ROT_DIFF_SD * 1e3:g} mrad; model sigma "
          f"{a.sigma_model:g}), demo rig, truth seed {a.seed}, target +-10 % on all six joints:")
    for name, r in (("simulated demo", sim), ("fake UR + NatNet", hw)):
        print(f"  {name:17s}: {r['n_experiments']} experiments, reached {r['reached_target']} "
              f"(first at {r['experiments_to_target']}), worst rel. half-width {max(r['rel_halfwidth']):.3f}, "
              f"truth inside 95 % on {sum(r['truth_inside_95'])}/6, {r['wall_s']:.0f} s")
    lat = hw["latency_s"]
    print(f"  reader latency (read() call to return, 120 Hz, {N_AVG} frames): median {lat['median'] * 1e3:.0f} ms, "
          f"p95 {lat['p95'] * 1e3:.0f} ms, max {lat['max'] * 1e3:.0f} ms")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
