"""Many campaign processes writing to one PostgreSQL fleet store, each SIGKILLed and resumed.

N simulated robots (serials ``KILL-00`` ...) each run a short campaign into one fleet
store at the same time, as separate processes (``--child``: the campaign loop with the
fleet store, :func:`stiffbayes.campaign.loop.run_campaign`). Each process prints one
line ``committed <id> <experiment> <sensor> <component> <value>`` after every
reading the store has committed (``record_reading`` returned). The harness SIGKILLs a
process (no cleanup, no flush) a random time after a random number of committed
readings, starts ``--child --resume`` in its place, kills that one too (``--kills``
times in all) and lets the last resume finish. Then, per campaign:

- **none lost**: every reading a process reported committed is in the store, unchanged;
- **none duplicated**: each measured experiment has exactly one reading per sensor
  component, the measurement table has ``max_experiments x 3`` rows;
- the campaign is finished with its full budget, interrupted experiments are marked
  failed and none of their readings is in the measurement table;
- the campaigns really wrote at once (the largest number of processes alive together,
  and the overlap of their commit times).

Usage::

    python experiments/fleet_store_kill.py [--robots 12] [--kills 2] [--seed 0] [--store URL]

Without ``--store`` a throwaway cluster is started (``tests/pg_cluster.py``: Debian's
PostgreSQL binaries). Prints the figures; writes ``experiments/results/fleet_store_kill.json``.
``tests/test_fleet_store.py`` runs the same harness with 3 robots.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

CONFIG = """
[campaign]
strategy = "random"
target = 0.0001
max_experiments = {n_exp}
dwell_s = {dwell_s}
seed = {seed}
n_candidates = 64
laplace_draws = 500
final_method = "laplace"
[simulation]
truth_seed = {seed}
seed = {seed}
[rig]
name = "fleet-kill"
robot = "ur5"
[rig.sensors.tracker]
type = "point_tracker"
offset = [0.20, 0.0, 0.10]
sigma = 2e-5
[rig.loads.mass_x]
type = "hanging_mass"
mass = 2.5
offset = [0.45, 0.0, 0.0]
[rig.loads.mass_y]
type = "hanging_mass"
mass = 2.5
offset = [0.0, 0.45, 0.0]
[rig.loads.pull_x]
type = "force_pull"
force = 80.0
direction = [1.0, 0.0, 0.0]
offset = [0.0, 0.0, 0.05]
payload = 0.3
[rig.safety]
box_lo = [-1.0, -1.0, 0.0]
box_hi = [1.0, 1.0, 1.1]
sigma_min = 0.05
"""


# ---------------------------------------------------------------------------- child
def _child(args) -> None:
    from stiffbayes.campaign.loop import resume_campaign, run_campaign
    from stiffbayes.fleet.store_pg import PgCampaignStore, locate

    class Reporting(PgCampaignStore):
        """The fleet store, printing each reading once its transaction has committed."""

        def record_reading(self, experiment, sensor, unloaded, loaded, **kw):
            ids = super().record_reading(experiment, sensor, unloaded, loaded, **kw)
            import numpy as np

            vals = np.atleast_1d(np.asarray(loaded, float) - np.asarray(unloaded, float)).reshape(-1)
            sys.stdout.write("".join(f"committed {i} {experiment} {sensor} {c} {float(v)!r}\n" for c, (i, v) in enumerate(zip(ids, vals))))
            sys.stdout.flush()
            return ids

    loc = dataclasses.replace(locate(args.store), store_class=Reporting)
    if args.resume:
        resume_campaign(loc, progress=False, out=lambda s: None)
    else:
        run_campaign(args.config, loc, progress=False, out=lambda s: None)
    print("done", flush=True)


# -------------------------------------------------------------------------- harness
@dataclasses.dataclass
class _Proc:
    serial: str
    proc: subprocess.Popen
    committed: list
    started: float
    ended: float | None = None
    err: Path | None = None


def _reader(p: _Proc) -> None:
    for line in p.proc.stdout:
        if line.startswith("committed ") and line.endswith("\n"):
            _, rid, exp, sensor, comp, val = line.split()
            p.committed.append((int(rid), int(exp), sensor, int(comp), float(val), time.monotonic()))


def _spawn(serial: str, url: str, cfg: Path, resume: bool, env: dict) -> _Proc:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--store", url, "--config", str(cfg)] + (["--resume"] if resume else [])
    err = cfg.with_suffix(f".{time.monotonic_ns()}.err")  # a file, not a pipe: nobody reads it while the child runs
    with open(err, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=fh, text=True, env=env)
    p = _Proc(serial, proc, [], time.monotonic(), err=err)
    threading.Thread(target=_reader, args=(p,), daemon=True).start()
    return p


def run_fleet_kill(base_url: str, *, robots: int = 12, kills: int = 2, n_exp: int = 4, seed: int = 0, workdir: Path,
                   env: dict | None = None, timeout_s: float = 1500.0, dwell_s: float = 0.05) -> dict:
    """Run the study (module docstring) on the fleet database ``base_url``; its figures as a dict.

    Raises AssertionError naming the robot and what was lost or duplicated.
    """
    import numpy as np

    from stiffbayes.fleet.store_pg import FleetStore

    rng = np.random.default_rng(seed)
    env = dict(os.environ if env is None else env)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    state = {}
    for r in range(robots):
        serial = f"KILL-{r:02d}"
        cfg = workdir / f"{serial}.toml"
        cfg.write_text(CONFIG.format(n_exp=n_exp, seed=seed * 1000 + r, dwell_s=float(dwell_s)))
        url = f"{base_url}?campaign=kill-{serial}&serial={serial}&site=kill-lab"
        # the kill points: after this many committed readings (+ a random delay), one per kill
        n_read = 3 * n_exp
        ks = sorted(int(k) for k in rng.integers(1, n_read, size=kills))
        state[serial] = {"url": url, "cfg": cfg, "kill_at": ks, "delays": rng.uniform(0.0, 0.3, size=kills).tolist(),
                         "runs": [], "proc": _spawn(serial, url, cfg, False, env), "kills": 0, "done": False, "pending_kill": None}
    alive_max, overlap = 0, []
    while not all(s["done"] for s in state.values()):
        assert time.monotonic() - t0 < timeout_s, "the study made no progress in time"
        alive = 0
        for serial, s in state.items():
            if s["done"]:
                continue
            p = s["proc"]
            alive += p.proc.poll() is None
            total = sum(len(q.committed) for q in s["runs"]) + len(p.committed)
            if p.proc.poll() is not None:
                p.ended = time.monotonic()
                p.proc.wait()
                err = p.err.read_text()
                s["runs"].append(p)
                if p.proc.returncode == -signal.SIGKILL:
                    s["proc"] = _spawn(serial, s["url"], s["cfg"], True, env)
                elif p.proc.returncode != 0:
                    raise AssertionError(f"{serial}: campaign process failed ({p.proc.returncode}): {err[-1500:]}")
                else:  # finished (possibly before its last kill point)
                    s["done"] = True
                continue
            if s["kills"] < kills and total >= s["kill_at"][s["kills"]]:
                if s["pending_kill"] is None:
                    s["pending_kill"] = time.monotonic() + s["delays"][s["kills"]]
                elif time.monotonic() >= s["pending_kill"]:
                    p.proc.send_signal(signal.SIGKILL)
                    p.proc.wait()  # reaped before the next look, so one process is killed once
                    s["kills"] += 1
                    s["pending_kill"] = None
        alive_max = max(alive_max, alive)
        time.sleep(0.01)
    wall = time.monotonic() - t0
    per_robot, problems = {}, []
    with FleetStore.connect(base_url) as fleet:
        for serial, s in state.items():
            name = f"kill-{serial}"
            with fleet.open_campaign(name) as st:
                camp = st.campaign()
                exps = st.experiments()
                reads = st.readings().set_index("id")
                frame, _ = st.readings_table()
                ok = st.integrity_check()
            reported = [c for q in s["runs"] for c in q.committed]
            lost = [c for c in reported if c[0] not in reads.index]
            changed = [c for c in reported if c[0] in reads.index and (int(reads.loc[c[0], "experiment"]) != c[1] or
                                                                       float(reads.loc[c[0], "value"]) != c[4])]
            measured = set(exps.loc[exps.status == "measured", "experiment"])
            mr = reads[reads.experiment.isin(measured)]
            dup = int(mr.duplicated(["experiment", "sensor", "component"]).sum())
            failed = exps[exps.status == "failed"]
            if not reported:
                problems.append(f"{serial}: no reading was reported committed (the harness saw nothing)")
            if lost or changed:
                problems.append(f"{serial}: {len(lost)} committed readings lost, {len(changed)} changed")
            if dup:
                problems.append(f"{serial}: {dup} duplicated readings of measured experiments")
            if camp["status"] != "finished" or len(measured) != n_exp or len(frame) != 3 * n_exp:
                problems.append(f"{serial}: status {camp['status']}, {len(measured)} measured, {len(frame)} table rows (expected {n_exp}, {3 * n_exp})")
            if set(frame.experiment) & set(failed.experiment) or not all("interrupted" in str(x) for x in failed.reason):
                problems.append(f"{serial}: a reading of an interrupted experiment is used, or a failure is not an interruption")
            if ok != ["ok"]:
                problems.append(f"{serial}: integrity {ok}")
            times = [c[5] for c in reported]
            per_robot[serial] = {"kills": sum(q.proc.returncode == -signal.SIGKILL for q in s["runs"]), "processes": len(s["runs"]), "reported_committed": len(reported),
                                 "stored_readings": int(len(reads)), "measured": len(measured), "failed_interrupted": int(len(failed)),
                                 "lost": len(lost), "changed": len(changed), "duplicated": dup,
                                 "first_commit_s": (min(times) - t0) if times else None, "last_commit_s": (max(times) - t0) if times else None}
            overlap.append(((min(times) - t0) if times else 0.0, (max(times) - t0) if times else 0.0))
    # the time all campaigns were committing together: from the latest first commit to the earliest last one
    together = max(0.0, min(b for _, b in overlap) - max(a for a, _ in overlap)) if overlap else 0.0
    res = {"robots": robots, "kills_per_robot": kills, "max_experiments": n_exp, "seed": seed, "wall_s": wall,
           "max_processes_alive_together": alive_max, "all_committing_together_s": together,
           "total_kills": sum(v["kills"] for v in per_robot.values()),
           "total_reported_committed": sum(v["reported_committed"] for v in per_robot.values()),
           "total_lost": sum(v["lost"] for v in per_robot.values()), "total_changed": sum(v["changed"] for v in per_robot.values()),
           "total_duplicated": sum(v["duplicated"] for v in per_robot.values()), "problems": problems, "per_robot": per_robot}
    return res


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--resume", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--config", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--store", help="fleet store URL (default: a throwaway cluster)")
    ap.add_argument("--robots", type=int, default=12)
    ap.add_argument("--kills", type=int, default=2)
    ap.add_argument("--experiments", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=3000.0, help="seconds the whole study may take")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "fleet_store_kill.json")
    args = ap.parse_args(argv)
    if args.child:
        _child(args)
        return
    import tempfile

    sys.path.insert(0, str(HERE.parent / "tests"))
    from pg_cluster import PgCluster

    with tempfile.TemporaryDirectory() as d:
        if args.store:
            res = run_fleet_kill(args.store, robots=args.robots, kills=args.kills, n_exp=args.experiments, seed=args.seed, workdir=Path(d),
                                 timeout_s=args.timeout)
        else:
            with PgCluster() as pg:
                res = run_fleet_kill(pg.create_database("fleet_kill"), robots=args.robots, kills=args.kills, n_exp=args.experiments,
                                     seed=args.seed, workdir=Path(d), timeout_s=args.timeout)
    print(f"{res['robots']} campaign processes on one PostgreSQL store, {res['total_kills']} SIGKILLs, "
          f"{res['max_processes_alive_together']} processes alive at once, all committing together for {res['all_committing_together_s']:.1f} s, "
          f"{res['wall_s']:.0f} s wall")
    print(f"readings reported committed: {res['total_reported_committed']}; lost: {res['total_lost']}; "
          f"changed: {res['total_changed']}; duplicated: {res['total_duplicated']}")
    for serial, v in res["per_robot"].items():
        print(f"  {serial}: {v['processes']} processes ({v['kills']} killed), {v['reported_committed']} reported, "
              f"{v['measured']} measured, {v['failed_interrupted']} interrupted experiments redone")
    print("problems: " + ("; ".join(res["problems"]) or "none"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")
    if res["problems"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
