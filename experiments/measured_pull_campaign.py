"""Campaign (4) of issue 13 beside the nominal-load campaign, on the fake UR controller.

The same rig as tests/test_measured_load_campaign.py (a UR5 with a hidden true
stiffness, one wire potentiometer on a pty, a 40 N vertical pull that loses 4 % over
its pulley, applied by the fake's force rig) is run three ways, same seeds:

- ``nominal``:  no force meter, every load taken at its nominal 40 N (today's model);
- ``wrist-ft``: the UR wrist F/T (fake noise 3.5 N / 0.2 N m per package, 100 packages),
  the rig stating the lab's drift floor force_sd = 1.0 N, moment_sd = 0.05 N m;
- ``wrist-ft-spec``: the same, with the UR5e's stated precision as the sd (3.5 N, 0.2 N m:
  the driver's default).

For each: the experiments to the stopping rule (±30 %, budget 16), the posterior median
/ truth per identified joint, and whether the truth is inside the 95 % intervals.

    .venv/bin/python experiments/measured_pull_campaign.py [STORE_DIR]   # ~5-10 min on 2 busy cores

writes experiments/results/measured_pull_campaign.json.
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import stiffbayes  # noqa: E402
from stiffbayes.campaign import hardware_session as hardware  # noqa: E402
from stiffbayes.campaign.loop import draw_true_stiffness  # noqa: E402
from stiffbayes.testing.fake_ur import HOME_Q, FakeURController  # noqa: E402
import test_measured_load_campaign as T  # noqa: E402


def run(fake, k_true, variant: str, seed: int, keep: Path) -> dict:
    d = keep / f"{variant}-{seed}"
    d.mkdir(parents=True, exist_ok=True)
    for f in d.glob("pull.db*"):
        f.unlink()
    with T.device(fake) as dev:
        fake.reset(q=HOME_Q)
        fake.plant_call("remove_load")
        cfg, store = T.make_config(d, fake, dev.port, seed=seed)
        rig = (d / "rig.toml").read_text()
        if variant == "nominal":
            i, j = rig.index("[hardware.force_meter]"), rig.index("[hardware.sensor]")
            rig = rig[:i] + rig[j:]
        elif variant == "wrist-ft-spec":
            rig = rig.replace(f"force_sd = {T.FORCE_SD}", "force_sd = 3.5").replace(f"moment_sd = {T.MOMENT_SD}", "moment_sd = 0.2")
        (d / "rig.toml").write_text(rig)
        (d / "campaign.toml").write_text((d / "campaign.toml").read_text().replace("max_experiments = 10", "max_experiments = 16"))
        t0 = time.perf_counter()
        try:
            res = hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, out=lambda s: None, progress=False)
        except Exception as exc:  # noqa: BLE001 - reported, the store kept for a reproduction
            return {"variant": variant, "seed": seed, "error": f"{type(exc).__name__}: {exc}", "store": str(store)}
        s = res.summary().iloc[list(res.identifiable)]
        kt = k_true[s.index]
        return {"variant": variant, "seed": seed, "n_experiments": int(res.n_experiments), "stopped": res.stopped_reason,
                "median_over_truth": (s["median"].to_numpy() / kt).round(4).tolist(),
                "inside": ((s.ci_low <= kt) & (kt <= s.ci_high)).tolist(),
                "rel_halfwidth": s.rel_halfwidth.round(4).tolist(), "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    ur5 = stiffbayes.load_robot("ur5")
    k_true = draw_true_stiffness(ur5, 5)
    with tempfile.TemporaryDirectory() as logdir:
        fake = FakeURController(log_path=Path(logdir) / "fake.jsonl", plant="stiffbayes.testing.fake_ur:SimPlant",
                                plant_kwargs={"k_true": [float(k) for k in k_true], "seed": 0, "effects": {"pull_bias": T.BIAS}},
                                control_hz=125.0, plant_hz=5.0, time_scale=25.0, finish_delay_s=0.05, start_timeout=240.0,
                                ft_noise=(T.SF, T.SM), ft_seed=11)
        box: dict = {}
        th = threading.Thread(target=lambda: box.setdefault("f", fake.start()), daemon=True)
        th.start()
        th.join(300)
        rows = []
        try:
            for seed in (3, 4):
                for variant in ("nominal", "wrist-ft", "wrist-ft-spec"):
                    r = run(fake, k_true, variant, seed, Path(sys.argv[1]) if len(sys.argv) > 1 else Path(logdir))
                    print(json.dumps(r), flush=True)
                    rows.append(r)
        finally:
            fake.stop()
    out = ROOT / "experiments" / "results" / "measured_pull_campaign.json"
    out.write_text(json.dumps({"pull_bias": T.BIAS, "pull_N": T.PULL_N, "rows": rows}, indent=1))
    for v in ("nominal", "wrist-ft", "wrist-ft-spec"):
        sel = [r for r in rows if r["variant"] == v and "error" not in r]
        if not sel:
            continue
        m = np.concatenate([r["median_over_truth"] for r in sel])
        print(f"{v:14s} experiments {[r['n_experiments'] for r in sel]}, median/truth mean {m.mean():.3f} "
              f"(geo {np.exp(np.log(m).mean()):.3f}), inside {sum(sum(r['inside']) for r in sel)}/{sum(len(r['inside']) for r in sel)}")


if __name__ == "__main__":
    main()
