"""The SQLite campaign store: commits, WAL, integrity, round trip to the measurement table."""

from __future__ import annotations

import os
import sqlite3

import numpy as np
import pandas as pd
import pytest

from stiffbayes.campaign.export import export_table
from stiffbayes.campaign.store import CampaignStore, integrity_check
from stiffbayes.campaign.store_schema import StoreError
from stiffbayes.data import table as sb_data
from stiffbayes.data.schema import WRENCH_COLUMNS, columns_for, joint_columns
from stiffbayes.errors import StiffbayesError
from stiffbayes.kinematics.robots import load_robot
from stiffbayes.mechanics.loads import ForcePull, HangingMass, wrench_base
from stiffbayes.mechanics.sensors import PointTracker, WirePotentiometer, sensor_to_dict

SENSORS = {
    "tracker": PointTracker((0.1, 0.0, 0.05), 2e-5),
    "wire": WirePotentiometer((0.5, 0.3, 0.0), (0.0, 0.0, 0.0), 1e-5),
}


@pytest.fixture(scope="module")
def robot():
    return load_robot("ur5")


def _new_store(path):
    store = CampaignStore(path)
    store.create_campaign("ur5", SENSORS, config={"strategy": "adaptive", "target": 0.1}, rig={"name": "sim"})
    return store


def test_schema_wal_and_sync(tmp_path):
    path = tmp_path / "c.db"
    store = _new_store(path)
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"campaign", "experiment", "reading", "fit", "refusal"} <= tables
    con.close()
    # synchronous=FULL (2) on the store's own connection
    assert store._con.execute("PRAGMA synchronous").fetchone()[0] == 2
    camp = store.campaign()
    assert camp["robot"] == "ur5" and camp["n_joints"] == 6 and camp["status"] == "running"
    assert camp["sensors"]["tracker"] == sensor_to_dict(SENSORS["tracker"])
    with pytest.raises(StoreError, match="already holds a campaign"):
        store.create_campaign("ur5", SENSORS)
    store.close()


def test_every_reading_is_committed_before_returning(tmp_path, robot):
    path = tmp_path / "c.db"
    store = _new_store(path)
    other = sqlite3.connect(path)  # a second connection sees each write as soon as the call returns
    load = HangingMass(2.0, (0.3, 0.0, 0.0))
    q = np.array([0.1, -1.2, 1.4, -1.6, -1.5, 0.2])
    i = store.add_experiment(q, load, load_index=0, criterion="A", score=1.5)
    assert other.execute("SELECT status FROM experiment WHERE idx = ?", (i,)).fetchone()[0] == "planned"
    rng = np.random.default_rng(0)
    for k in range(5):
        u = rng.normal(size=3)
        lo = u + 1e-4 * rng.normal(size=3)
        ids = store.record_reading(i, "tracker", u, lo, sigma=2e-5)
        assert len(ids) == 3
        n = other.execute("SELECT COUNT(*) FROM reading WHERE experiment = ?", (i,)).fetchone()[0]
        assert n == 3 * (k + 1)
        vals = other.execute("SELECT value, loaded - unloaded FROM reading WHERE id = ?", (ids[-1],)).fetchone()
        assert vals[0] == pytest.approx(lo[-1] - u[-1], abs=0) and vals[0] == pytest.approx(vals[1], rel=1e-15)
    store.mark_experiment(i, "measured")
    assert other.execute("SELECT status, measured_at IS NOT NULL FROM experiment WHERE idx = ?", (i,)).fetchone() == ("measured", 1)
    other.close()
    store.close()


def test_round_trip_to_measurement_table(tmp_path, robot):
    path = tmp_path / "c.db"
    store = _new_store(path)
    rng = np.random.default_rng(1)
    loads = [HangingMass(2.0, (0.3, 0.0, 0.0)), ForcePull(30.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.1))]
    expected = []
    for e in range(4):
        q = rng.uniform(-2, 2, size=6)
        load = loads[e % 2]
        w = np.asarray(wrench_base(robot, load, q))
        # experiment 1 stores no wrench: the table computes it from the load and q
        i = store.add_experiment(q, load, wrench=None if e == 1 else w, load_index=e % 2)
        u3, d3 = rng.normal(size=3), 1e-4 * rng.normal(size=3)
        store.record_reading(i, "tracker", u3, u3 + d3, sigma=2e-5)
        u1, d1 = rng.normal(), 1e-4 * rng.normal()
        store.record_reading(i, "wire", u1, u1 + d1)  # no sigma: NaN in the table
        if e == 2:
            store.record_reading(i, "wire", 0.0, 1.0, good=False)  # a bad reading: never in the table
        if e == 3:
            continue  # still planned (interrupted): not in the table
        store.mark_experiment(i, "measured")
        for c in range(3):
            expected.append((i, q, w, "tracker", c, (u3 + d3)[c] - u3[c], 2e-5))
        expected.append((i, q, w, "wire", 0, (u1 + d1) - u1, np.nan))
    frame, side = store.readings_table()
    assert list(frame.columns) == list(columns_for(6, sigma=True))
    assert len(frame) == len(expected)
    for row, (i, q, w, s, c, v, sig) in zip(frame.itertuples(index=False), expected):
        assert row.experiment == i and row.sensor == s and row.component == c
        np.testing.assert_array_equal([getattr(row, f"q{j + 1}_rad") for j in range(6)], q)
        np.testing.assert_allclose([getattr(row, col) for col in WRENCH_COLUMNS], w, rtol=1e-13, atol=1e-12)
        assert row.value == v
        assert (np.isnan(row.sigma) and np.isnan(sig)) or row.sigma == sig
    assert side["robot"] == "ur5" and set(side["sensors"]) == {"tracker", "wire"}
    assert len(side["loads"]) == 2
    state = store.resume_state()
    assert state.measured == (0, 1, 2) and state.pending == (3,) and state.next_index == 4
    assert state.n_readings == len(expected)
    assert store.completed_experiments() == [0, 1, 2]
    store.close()

    # export -> data.csv + data.toml -> read back with the data module: identical table
    out = tmp_path / "export" / "data.csv"
    out.parent.mkdir()
    table_path, side_path = export_table(path, out)
    assert side_path.name == "data.toml" and side_path.exists()
    ds = sb_data.read_table(table_path)
    back = ds.frame.reset_index(drop=True)
    pd.testing.assert_frame_equal(back[["experiment", "sensor", "component"]], frame[["experiment", "sensor", "component"]], check_dtype=False)
    np.testing.assert_array_equal(back["value"].to_numpy(), frame["value"].to_numpy())
    np.testing.assert_array_equal(back[list(joint_columns(6))].to_numpy(), frame[list(joint_columns(6))].to_numpy())
    assert sensor_to_dict(ds.meta.sensors["tracker"]) == sensor_to_dict(SENSORS["tracker"])


def test_refusals_fits_and_status(tmp_path):
    store = _new_store(tmp_path / "c.db")
    q = np.zeros(6)
    i = store.add_experiment(q, HangingMass(1.0, (0.2, 0, 0)))
    rid = store.log_refusal(q, "safety (table): TCP below the table", experiment=i)
    assert rid == 1
    assert store.experiments().loc[0, "status"] == "refused"
    assert store.refusals().loc[0, "reason"].startswith("safety (table)")
    summary = pd.DataFrame({"mean": [1.0, 2.0]}, index=["k1", "k2"])
    store.record_fit(0, "laplace", summary, posterior=b"CDF\x01fake-netcdf-bytes", n_experiments=1)
    store.record_fit(1, "nuts", {"k1": {"mean": 1.0}}, posterior=str(tmp_path / "post.nc"))
    fits = store.fits()
    assert [f["method"] for f in fits] == ["laplace", "nuts"]
    assert fits[0]["posterior"] == b"CDF\x01fake-netcdf-bytes" and fits[1]["posterior_path"].endswith("post.nc")
    assert store.resume_state().last_fit_step == 1
    store.set_status("finished")
    assert store.campaign()["status"] == "finished"
    with pytest.raises(StoreError, match="status"):
        store.mark_experiment(i, "exploded")
    with pytest.raises(StoreError, match="no experiment 99"):
        store.record_reading(99, "tracker", [0, 0, 0], [0, 0, 0])
    with pytest.raises(StoreError, match="unknown sensor 'laser'"):
        store.record_reading(i, "laser", [0, 0, 0], [0, 0, 0])
    with pytest.raises(StoreError, match="non-finite"):
        store.record_reading(i, "tracker", [0, np.nan, 0], [0, 0, 0])
    with pytest.raises(StoreError, match="expected 6 values"):
        store.add_experiment(np.zeros(5))
    store.close()


_WRITER = """
import sys
import numpy as np
from stiffbayes.campaign.store import CampaignStore
store = CampaignStore(sys.argv[1])
store.create_campaign("ur5", {"tracker": {"type": "point_tracker", "offset": [0.1, 0.0, 0.05], "sigma": 2e-5}})
rng = np.random.default_rng(0)
for e in range(10_000):
    i = store.add_experiment(rng.uniform(-1, 1, 6))
    for k in range(3):
        ids = store.record_reading(i, "tracker", rng.normal(size=3), rng.normal(size=3))
        print(i, ids[-1], flush=True)  # printed only after the commit returned
    store.mark_experiment(i, "measured")
"""


def test_sigkill_loses_no_committed_reading(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    path = tmp_path / "killed.db"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    acked = []
    for line in proc.stdout:
        acked.append(tuple(int(v) for v in line.split()))
        if len(acked) == 40:
            os.kill(proc.pid, signal.SIGKILL)
            break
    proc.wait(timeout=30)
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    ok, msgs = integrity_check(path)
    assert ok, msgs
    with CampaignStore(path) as store:
        ids = set(store.readings()["id"])
        assert {rid for _, rid in acked} <= ids
        state = store.resume_state()
        assert set(state.measured) | set(state.pending) >= {e for e, _ in acked}
        assert all(len(store.readings().query("experiment == @m")) == 9 for m in state.measured)


def test_integrity_check_and_reopen(tmp_path):
    path = tmp_path / "c.db"
    store = _new_store(path)
    i = store.add_experiment(np.zeros(6))
    store.record_reading(i, "tracker", [0, 0, 0], [1e-4, 0, 0])
    assert store.integrity_check() == ["ok"]
    # no close(): like a killed process, the WAL still holds the data
    ok, msgs = integrity_check(path)
    assert ok and msgs == ["ok"]
    again = CampaignStore(path)
    assert again.readings()["value"].tolist() == [1e-4, 0.0, 0.0]
    again.close()
    store.close()


def test_errors_name_the_path(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not an sqlite database at all, just text" * 40)
    with pytest.raises(StiffbayesError, match=str(junk)):
        CampaignStore(junk)
    other = tmp_path / "other.db"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match=rf"{other}: not a stiffbayes campaign store"):
        CampaignStore(other)
    newer = tmp_path / "newer.db"
    CampaignStore(newer).close()
    con = sqlite3.connect(newer)
    con.execute("PRAGMA user_version = 99")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match=rf"{newer}: store schema version 99 is newer"):
        CampaignStore(newer)
    with pytest.raises(StoreError, match="store file not found"):
        CampaignStore(tmp_path / "missing.db", create=False)
    # a lock held by another connection: a write fails with the path, not a hang
    path = tmp_path / "locked.db"
    store = CampaignStore(path, timeout=0.2)
    store.create_campaign("ur5", SENSORS)
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    with pytest.raises(StoreError, match=rf"{path}: store is locked"):
        store.add_experiment(np.zeros(6))
    holder.execute("ROLLBACK")
    holder.close()
    assert store.add_experiment(np.zeros(6)) == 0
    store.close()


# ---------------------------------------------------------------- session lock
_HOLD = """
import sys, time
from stiffbayes.campaign.store_lock import session_lock
with session_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


def _holder(store_path):
    """Another process holding the store's session lock (killed by the caller)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(store_path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def _other_process_refused(store_path) -> bool:
    import subprocess
    import sys

    code = ("import sys\nfrom stiffbayes.campaign.store_lock import session_lock\nfrom stiffbayes.campaign.store_schema import StoreError\n"
            "try:\n    with session_lock(sys.argv[1]): pass\nexcept StoreError as e:\n    print(e); sys.exit(3)\n")
    out = subprocess.run([sys.executable, "-c", code, str(store_path)], capture_output=True, text=True, timeout=120)
    return out.returncode == 3 and "another campaign session" in out.stdout


def test_session_lock_one_process_at_a_time_released_by_death(tmp_path):
    import signal

    from stiffbayes.campaign.store_lock import lock_path, session_lock

    path = tmp_path / "c.db"
    proc = _holder(path)
    try:
        assert lock_path(path).read_text().strip() == str(proc.pid)
        with pytest.raises(StoreError, match=rf"c\.db: another campaign session \(pid {proc.pid}\) is running"):
            with session_lock(path):
                pass
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # the kernel dropped the dead holder's lock: no stale-lock cleanup needed
    with session_lock(path):
        with session_lock(path):  # re-entrant in the holding process
            assert lock_path(path).read_text().strip() == str(os.getpid())
        assert _other_process_refused(path)  # still held after the inner exit
    assert lock_path(path).read_text() == ""  # released: no pid left behind
    proc = _holder(path)  # and another process can take it now
    proc.kill()
    proc.wait()
