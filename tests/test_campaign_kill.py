"""A campaign killed with SIGKILL at random points resumes with every completed reading.

``stiffbayes campaign run`` runs in a subprocess and is killed (SIGKILL: no cleanup, no
atexit, no flush) a random time (0-0.4 s; each experiment dwells 2 x 0.3 s, so kills fall
in every phase: moving, reading, storing, fitting) after its k-th experiment was planned; then
``stiffbayes campaign resume`` is killed the same way, and a last resume finishes. After
every kill the store passes ``PRAGMA integrity_check`` and every reading of a measured
experiment is still there, unchanged; at the end the campaign is finished with its full
budget and no reading of an interrupted experiment is used.

The subprocesses share a persistent JAX compilation cache (``JAX_COMPILATION_CACHE_DIR``
under pytest's session temp dir) so that only the first pays for compilation.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from stiffbayes.campaign.export import export_table
from stiffbayes.campaign.store import CampaignStore, integrity_check

CONFIG = """
store = "kill.db"
[campaign]
strategy = "random"
target = 0.0001
max_experiments = 5
dwell_s = 0.3
seed = 11
n_candidates = 1024
laplace_draws = 4000
final_method = "laplace"
[simulation]
truth_seed = 11
seed = 11
[rig]
name = "kill-test"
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
[rig.loads.flange]
type = "hanging_mass"
mass = 4.5
offset = [0.0, 0.0, 0.05]
[rig.loads.pull_x]
type = "force_pull"
force = 80.0
direction = [1.0, 0.0, 0.0]
offset = [0.0, 0.0, 0.05]
payload = 0.3
[rig.loads.pull_y]
type = "force_pull"
force = 80.0
direction = [0.0, 1.0, 0.0]
offset = [0.0, 0.0, 0.05]
payload = 0.3
[rig.safety]
box_lo = [-1.0, -1.0, 0.0]
box_hi = [1.0, 1.0, 1.1]
sigma_min = 0.05
"""


def cli_command() -> list[str]:
    """The ``stiffbayes`` console script of this interpreter (or ``python -m stiffbayes``)."""
    script = Path(sys.executable).with_name("stiffbayes")
    return [str(script)] if script.exists() else [sys.executable, "-m", "stiffbayes"]


def cache_env(tmp_path_factory) -> dict:
    cache = tmp_path_factory.getbasetemp() / "jax-compilation-cache"
    cache.mkdir(exist_ok=True)
    return {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}


def _n_experiments(path: Path) -> int:
    if not path.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5)
        try:
            return int(con.execute("SELECT COUNT(*) FROM experiment").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:  # not created yet
        return 0


def _kill_after(proc, path: Path, k: int, delay: float, timeout: float = 300.0) -> bool:
    """SIGKILL ``proc`` ``delay`` s after the store holds ``k`` experiments; False if it ended first."""
    t0 = time.monotonic()
    while _n_experiments(path) < k:
        if proc.poll() is not None:
            return False
        assert time.monotonic() - t0 < timeout, "campaign subprocess made no progress"
        time.sleep(0.02)
    time.sleep(delay)
    if proc.poll() is not None:
        return False
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return True


def _measured_readings(path: Path) -> pd.DataFrame:
    with CampaignStore(path, create=False) as st:
        reads = st.readings()
        exps = st.experiments()
    measured = set(exps.loc[exps.status == "measured", "experiment"])
    return reads[reads.experiment.isin(measured)].set_index("id")


def test_sigkill_at_random_points_then_resume(tmp_path, tmp_path_factory):
    cfg = tmp_path / "campaign.toml"
    cfg.write_text(CONFIG)
    store = tmp_path / "kill.db"
    env = cache_env(tmp_path_factory)
    rng = np.random.default_rng(20240611)
    cmds = [cli_command() + ["campaign", "run", "--config", str(cfg), "--no-progress"]]
    cmds += [cli_command() + ["campaign", "resume", str(store), "--no-progress"]] * 2
    snapshots, kills, k = [], 0, 0
    for attempt, cmd in enumerate(cmds):
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if attempt < 2:
            # the k-th experiment row appears only after the one before it was measured (or
            # failed): k >= 2 new rows guarantee completed readings to lose at every kill
            k = _n_experiments(store) + (int(rng.integers(2, 4)) if attempt == 0 else 2)
            killed = _kill_after(proc, store, k, float(rng.uniform(0.0, 0.4)))
            if killed:
                kills += 1
                ok, msgs = integrity_check(store)
                assert ok, msgs
                snapshots.append(_measured_readings(store))
                continue
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-2000:]
        break
    assert kills == 2, "the campaign ended before it could be killed twice"
    final = _measured_readings(store)
    for snap in snapshots:  # every completed reading survived every kill, unchanged
        assert set(snap.index) <= set(final.index)
        assert len(snap) > 0
        pd.testing.assert_frame_equal(snap, final.loc[snap.index])
    ok, msgs = integrity_check(store)
    assert ok, msgs
    with CampaignStore(store, create=False) as st:
        camp = st.campaign()
        exps = st.experiments()
        frame, _ = st.readings_table()
        reads = st.readings()
    assert camp["status"] == "finished"
    assert (exps.status == "measured").sum() == 5
    assert set(exps.status) <= {"measured", "failed"}
    failed = exps[exps.status == "failed"]
    assert all("interrupted" in r for r in failed.reason)
    # no reading of an interrupted experiment is used; each measured experiment has all 3 components
    assert not set(frame.experiment) & set(failed.experiment)
    assert len(frame) == 5 * 3 and frame.groupby("experiment").size().eq(3).all()
    assert set(reads.experiment) - set(frame.experiment) <= set(failed.experiment)
    table, _ = export_table(store, tmp_path / "data.csv")
    exported = pd.read_csv(table)
    np.testing.assert_array_equal(exported["value"].to_numpy(), frame["value"].to_numpy())
