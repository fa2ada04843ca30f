"""The fleet store on PostgreSQL: campaigns run and resumed there through the CLI, SQLite
stores imported idempotently, the per-robot session lock, many campaign processes
writing at once while being SIGKILLed.

Every test runs against a throwaway cluster on 127.0.0.1 started here
(``tests/pg_cluster.py``; missing PostgreSQL binaries fail the tests with the fix in the
message, never skip them).
"""

from __future__ import annotations

import getpass
import importlib.util
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pg_cluster import PgCluster, PgClusterError
from stiffbayes.campaign.store import CampaignStore
from stiffbayes.campaign.store_schema import StoreError
from stiffbayes.cli import main
from stiffbayes.fleet.store_pg import FleetStore, locate
from test_campaign_kill import cache_env

ROOT = Path(__file__).resolve().parents[1]

CONFIG = """
[campaign]
strategy = "random"
target = 0.0001
max_experiments = 2
dwell_s = 0.0
seed = 5
n_candidates = 64
laplace_draws = 500
final_method = "laplace"
[simulation]
truth_seed = 5
seed = 5
[rig]
name = "fleet-test"
robot = "ur5"
[rig.sensors.tracker]
type = "point_tracker"
offset = [0.20, 0.0, 0.10]
sigma = 2e-5
[rig.loads.mass_x]
type = "hanging_mass"
mass = 2.5
offset = [0.45, 0.0, 0.0]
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

SENSORS = {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}}
LOAD = {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0]}


@pytest.fixture(scope="module")
def pg():
    try:
        cluster = PgCluster().start()
    except PgClusterError as exc:
        pytest.fail(str(exc))
    yield cluster
    cluster.stop()


@pytest.fixture
def url(pg, request):
    return pg.create_database(request.node.name.replace("[", "_").replace("]", "").lower()[:60])


def _cli(argv, capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as ex:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return ex.value.code, out, err


HOLD = """
import sys, time
from stiffbayes.fleet.store_pg import locate
with locate(sys.argv[1]).session():
    print("held", flush=True)
    time.sleep(600)
"""


def _hold(url: str, env=None) -> subprocess.Popen:
    """A process holding a robot's session lock (as a campaign session would) until killed."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, url], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    assert line.strip() == "held", proc.stderr.read()
    return proc


def test_campaign_run_and_resume_in_the_fleet_store_through_the_cli(url, tmp_path, capsys):
    # the same campaign (run 2 experiments, resume to 3) into a SQLite file and into the
    # fleet store, the fleet one named by the campaign TOML's `store = "postgresql://..."`
    (tmp_path / "sqlite.toml").write_text('store = "local.db"\n' + CONFIG)
    fleet = f"{url}?campaign=ur5-a-1&serial=UR5-A&site=hall-2&controller=5.11.1"
    (tmp_path / "fleet.toml").write_text(f'store = "{fleet}"\n' + CONFIG)
    code, out, err = _cli(["campaign", "run", "--config", tmp_path / "sqlite.toml", "--no-progress"], capsys)
    assert code == 0, err
    code, out, err = _cli(["campaign", "resume", tmp_path / "local.db", "--max-experiments", 3, "--no-progress"], capsys)
    assert code == 0, err
    code, out, err = _cli(["campaign", "run", "--config", tmp_path / "fleet.toml", "--no-progress"], capsys)
    assert code == 0, err
    assert "store: postgresql://postgres@127.0.0.1" in out and "campaign=ur5-a-1" in out
    # a second session on the same robot is refused, naming its holder; the first one's
    # death releases the lock
    holder = _hold(f"{url}?serial=UR5-A")
    try:
        code, out, err = _cli(["campaign", "resume", f"{url}?campaign=ur5-a-1", "--max-experiments", 3, "--no-progress"], capsys)
        assert code == 2
        assert err.count("\n") == 1 and "robot UR5-A is in use by another campaign session" in err
        assert f"{getpass.getuser()}@{socket.gethostname()} pid {holder.pid}" in err
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    code, out, err = _cli(["campaign", "resume", f"{url}?campaign=ur5-a-1", "--max-experiments", 3, "--no-progress"], capsys)
    assert code == 0, err
    with CampaignStore(tmp_path / "local.db", create=False) as st:
        lite = (st.campaign(), st.experiments(), st.readings(), st.readings_table(), st.fits())
    with FleetStore.connect(url) as f:
        camps = f.campaigns()
        with f.open_campaign("ur5-a-1") as st:
            pgs = (st.campaign(), st.experiments(), st.readings(), st.readings_table(), st.fits())
    assert len(camps) == 1
    c = camps.iloc[0]
    assert (c.serial, c.model, c.site, c.controller_version, c.status, c.n_measured, c.n_readings) == \
        ("UR5-A", "ur5", "hall-2", "5.11.1", "finished", 3, 9)
    # the same records in both stores (the same code built their rows): times and ids aside
    drop = lambda cfg: {k: v for k, v in cfg.items() if k != "source"}  # noqa: E731 - the campaign files differ by name only
    assert pgs[0]["config"]["source"].endswith("fleet.toml")
    assert drop(pgs[0]["config"]) == drop(lite[0]["config"]) and pgs[0]["rig"] == lite[0]["rig"] and pgs[0]["status"] == "finished"
    cols = ["experiment", "status", "load_index", "criterion"]
    pd.testing.assert_frame_equal(pgs[1][cols], lite[1][cols])
    np.testing.assert_array_equal(np.stack(pgs[1].q), np.stack(lite[1].q))
    np.testing.assert_array_equal(pgs[2][["experiment", "component", "value", "sigma"]].to_numpy(),
                                  lite[2][["experiment", "component", "value", "sigma"]].to_numpy())
    pd.testing.assert_frame_equal(pgs[3][0], lite[3][0])
    assert pgs[3][1] == lite[3][1]
    assert [(f["step"], f["method"], f["summary"]) for f in pgs[4]] == [(f["step"], f["method"], f["summary"]) for f in lite[4]]
    assert pgs[4][-1]["posterior"] is not None and lite[4][-1]["posterior"] is not None  # netCDF bytes, stored whole
    # export and report read the fleet store's campaign as they read the file: the same table,
    # the same sidecar; the password given on the command line is never shown
    secret = url.replace("postgresql://postgres@", "postgresql://postgres:pw-s3cret@") + "?campaign=ur5-a-1"
    assert secret != url
    for name, src in (("lite", tmp_path / "local.db"), ("pg", secret)):
        code, out, err = _cli(["campaign", "export", src, "--out", tmp_path / f"{name}.csv"], capsys)
        assert code == 0 and "pw-s3cret" not in out + err, err
        code, out, err = _cli(["report", src, "--out", tmp_path / f"{name}.html"], capsys)
        assert code == 0 and "pw-s3cret" not in out + err, err
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "pg.csv"), pd.read_csv(tmp_path / "lite.csv"))
    assert len(pd.read_csv(tmp_path / "pg.csv")) == 9
    assert tomllib.loads((tmp_path / "pg.toml").read_text()) == tomllib.loads((tmp_path / "lite.toml").read_text())
    html = (tmp_path / "pg.html").read_text()
    assert "pw-s3cret" not in html and "campaign=ur5-a-1" in html and "status <b>finished</b>" in html and "3 measured experiments" in html
    lite_html = (tmp_path / "lite.html").read_text()
    assert html.count("<tr") == lite_html.count("<tr") > 9  # the same tables (summary, experiments, readings)
    # a fleet store URL without its campaign: one line, nothing written
    code, out, err = _cli(["campaign", "export", url, "--out", tmp_path / "none.csv"], capsys)
    assert code == 2 and err.count("\n") == 1 and "name the campaign" in err and not (tmp_path / "none.csv").exists()
    code, out, err = _cli(["report", f"{url}?campaign=nope", "--out", tmp_path / "none.html"], capsys)
    assert code == 2 and err.count("\n") == 1 and "no campaign 'nope'" in err and not (tmp_path / "none.html").exists()


def _sqlite_store(path: Path, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    with CampaignStore(path) as st:
        st.create_campaign("ur5", SENSORS, config={"campaign": {"seed": seed}}, rig={"name": "lab"})
        for i in range(n):
            e = st.add_experiment(rng.uniform(-1, 1, 6), LOAD, load_index=0, criterion="A", score=float(i))
            st.record_reading(e, "tracker", rng.normal(size=3) * 1e-3, rng.normal(size=3) * 1e-3, sigma=2e-5)
            st.mark_experiment(e, "measured", wrench=rng.normal(size=6))
            st.record_fit(i + 1, "laplace", {"k": rng.normal(size=6).tolist()}, posterior=rng.bytes(100), n_experiments=i + 1)
        st.log_refusal(rng.uniform(-1, 1, 6), "outside the box", load=LOAD)
        e = st.add_experiment(rng.uniform(-1, 1, 6), LOAD)  # interrupted: its reading is kept, never used
        st.record_reading(e, "tracker", 0.0, 1e-4)


def test_fleet_import_is_idempotent(url, tmp_path, capsys):
    a, b = tmp_path / "a.db", tmp_path / "b.db"
    _sqlite_store(a, 3, 1)
    _sqlite_store(b, 2, 2)
    args = ["fleet", "import", a, b, "--store", url, "--serial", "UR5-B", "--site", "lab-1"]
    code, out, err = _cli(args, capsys)
    assert code == 0, err
    assert out.count(": imported as campaign") == 2 and "3 measured experiments, 9 readings" in out
    with FleetStore.connect(url) as f:
        first = f.campaigns()
        n_rows = f._frame("SELECT (SELECT COUNT(*) FROM stiffbayes.reading) r, (SELECT COUNT(*) FROM stiffbayes.experiment) e, "
                          "(SELECT COUNT(*) FROM stiffbayes.fit) f, (SELECT COUNT(*) FROM stiffbayes.refusal) x")
        name_a = first.loc[first.source == str(a.resolve()), "name"].item()
        with f.open_campaign(name_a) as st:
            got = (st.experiments(), st.readings(), st.readings_table(), st.fits(), st.refusals(), st.campaign())
    assert len(first) == 2 and set(first.serial) == {"UR5-B"} and set(first.origin) == {"import"}
    assert n_rows.iloc[0].tolist() == [3 * 3 + 1 + 2 * 3 + 1, 4 + 3, 3 + 2, 2]
    with CampaignStore(a, create=False) as st:
        want = (st.experiments(), st.readings(), st.readings_table(), st.fits(), st.refusals(), st.campaign())
    pd.testing.assert_frame_equal(got[0].drop(columns=["q", "wrench", "load"]), want[0].drop(columns=["q", "wrench", "load"]))
    pd.testing.assert_frame_equal(got[1].drop(columns="id"), want[1].drop(columns="id"))
    pd.testing.assert_frame_equal(got[2][0], want[2][0])
    assert got[3] == want[3] and got[5] == want[5]
    assert first.loc[first.source == str(a.resolve()), "started"].item().isoformat() == want[5]["created"]
    # twice: nothing added
    code, out, err = _cli(args, capsys)
    assert code == 0, err
    assert out.count(": unchanged as campaign") == 2
    with FleetStore.connect(url) as f:
        assert f.campaigns()[["name", "uuid", "n_readings"]].equals(first[["name", "uuid", "n_readings"]])
        assert f._frame("SELECT (SELECT COUNT(*) FROM stiffbayes.reading) r, (SELECT COUNT(*) FROM stiffbayes.experiment) e, "
                        "(SELECT COUNT(*) FROM stiffbayes.fit) f, (SELECT COUNT(*) FROM stiffbayes.refusal) x").equals(n_rows)
    # the file's campaign went on: its fleet copy follows, still one campaign
    with CampaignStore(a, create=False) as st:
        e = st.add_experiment(np.zeros(6), LOAD)
        st.record_reading(e, "tracker", np.zeros(3), np.full(3, 2e-4), sigma=2e-5)
        st.mark_experiment(e, "measured", wrench=np.ones(6))
    code, out, err = _cli(args[:3] + args[4:], capsys)
    assert code == 0, err and "a.db: updated" in out
    with FleetStore.connect(url) as f:
        now = f.campaigns()
    assert len(now) == 2 and now.loc[now.name == name_a, "n_readings"].item() == 12
    # another robot claiming the same campaign, a file that is no store: one line, exit 2
    code, out, err = _cli(["fleet", "import", a, "--store", url, "--serial", "UR5-C"], capsys)
    assert code == 2 and "imported as robot UR5-B's" in err and err.count("\n") == 1
    (tmp_path / "junk.db").write_bytes(b"not a database at all" * 10)
    code, out, err = _cli(["fleet", "import", tmp_path / "junk.db", "--store", url, "--serial", "UR5-B"], capsys)
    assert code == 2 and "junk.db" in err and err.count("\n") == 1


def test_robot_lock_is_per_robot_and_dies_with_its_holder(url):
    loc = locate(f"{url}?serial=UR5-L1")
    holder = _hold(str(loc))
    try:
        with pytest.raises(StoreError, match=rf"robot UR5-L1 is in use by another campaign session \(\S+@\S+ pid {holder.pid}, since "):
            with loc.session():
                pass
        with locate(f"{url}?serial=UR5-L2").session():  # another robot: free
            pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    t0 = time.monotonic()
    while True:  # the server drops a dead session's advisory lock (at once: its socket closed)
        try:
            with loc.session():
                break
        except StoreError:
            assert time.monotonic() - t0 < 10, "a dead holder's robot lock was not released"
            time.sleep(0.1)
    # bad URLs: one line, no password shown
    with pytest.raises(StoreError, match=r"postgresql://u:\*\*\*@127.0.0.1:1/x.*unreachable"):
        locate("postgresql://u:secret@127.0.0.1:1/x?serial=S").open()
    with pytest.raises(StoreError, match="starts with postgresql://"):
        locate("mysql://h/db")


@pytest.mark.slow
def test_campaign_processes_on_three_robots_killed_and_resumed(pg, tmp_path, tmp_path_factory):
    # the study of experiments/fleet_store_kill.py, small: 3 robots at once, each killed once
    # (6+ campaign processes, each paying its own JAX start: ~1 min on 2 idle cores)
    spec = importlib.util.spec_from_file_location("fleet_store_kill", ROOT / "experiments" / "fleet_store_kill.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, mod)  # its dataclasses look their module up
    spec.loader.exec_module(sys.modules[spec.name])
    mod = sys.modules[spec.name]
    # dwell 0.8 s a reading: the campaigns commit for seconds and overlap by ~2-3 s. At the study's 0.05 s a
    # campaign committed all its readings within ~0.8 s of its first, about the spread of the
    # three processes' start-ups, so "all committing together" hung on a 0.1 s coincidence
    res = mod.run_fleet_kill(pg.create_database("kill3"), robots=3, kills=1, n_exp=3, seed=7, workdir=tmp_path,
                             env=cache_env(tmp_path_factory), timeout_s=800, dwell_s=0.8)
    assert not res["problems"], res["problems"]
    assert res["total_lost"] == res["total_changed"] == res["total_duplicated"] == 0
    assert res["total_kills"] >= 2 and res["total_reported_committed"] >= 3 * 9
    # several campaign processes on several robots wrote at once
    assert res["max_processes_alive_together"] == 3 and res["all_committing_together_s"] > 0


SIMULATE = ["fleet", "simulate", "--robots", "2", "--seed", "4", "--target", "0.01", "--max-experiments", "4"]


def test_fleet_simulate_into_the_fleet_store_killed_resumed_and_rerun(url, tmp_path, tmp_path_factory, capsys):
    # `fleet simulate --store URL`: SIGKILLed during its second robot's campaign, run again
    # (that campaign is resumed, the first kept), run a third time (both kept): every
    # robot, campaign and reading is there once
    argv = SIMULATE + ["--store", url, "--out", str(tmp_path / "sim")]
    proc = subprocess.Popen([sys.executable, "-m", "stiffbayes", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=cache_env(tmp_path_factory))
    t0, killed_at = time.monotonic(), None
    try:
        while proc.poll() is None and time.monotonic() - t0 < 240:
            with FleetStore.connect(url) as f:
                c = f.campaigns()
            second = c[c.name == "ur5-s4-01_v0"]
            if len(second) and second.n_measured.iloc[0] >= 1:
                proc.send_signal(signal.SIGKILL)
                killed_at = int(second.n_measured.iloc[0])
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert killed_at is not None, proc.stderr.read()[-2000:]
    with FleetStore.connect(url) as f:
        c = f.campaigns()
    assert list(c.status) == ["finished", "running"] and int(c.n_measured.iloc[1]) < 4  # killed mid-campaign
    t1 = time.monotonic()
    while True:  # the server drops the killed session's robot lock
        try:
            with locate(f"{url}?serial=ur5-s4-01").session():
                break
        except StoreError:
            assert time.monotonic() - t1 < 10
            time.sleep(0.1)
    code, out, err = _cli(argv, capsys)
    assert code == 0, err
    assert "ur5-s4-00 visit 0 (t = 0.00 y): 4 experiments (kept)" in out and "ur5-s4-01 visit 0 (t = 0.00 y): 4 experiments (resumed)" in out
    code, out, err = _cli(argv, capsys)
    assert code == 0 and out.count("(kept)") == 2 and "(resumed)" not in out, err
    with FleetStore.connect(url) as f:
        robots, camps = f.robots(), f.campaigns()
        tables = {name: f.readings_table(name)[0] for name in camps.name}
        with f.open_campaign("ur5-s4-01_v0") as st:
            exps, fits = st.experiments(), st.fits()
    assert list(robots.serial) == ["ur5-s4-00", "ur5-s4-01"] and list(robots.n_campaigns) == [1, 1]
    assert list(camps.name) == ["ur5-s4-00_v0", "ur5-s4-01_v0"] and list(camps.status) == ["finished", "finished"]
    assert list(camps.n_measured) == [4, 4] and camps.n_readings.iloc[0] == camps.n_readings.iloc[1] > 0
    for name, t in tables.items():
        assert not t.duplicated(["experiment", "sensor", "component"]).any(), name
        assert t.experiment.nunique() == 4
    assert exps.experiment.is_unique and (exps.status == "measured").sum() == 4
    assert sum(f["posterior"] is not None for f in fits) == 1  # one final fit: the reruns added none
    man = __import__("json").loads((tmp_path / "sim" / "fleet.json").read_text())
    assert [(c["robot_id"], c["visit"], c["experiments"]) for c in man["campaigns"]] == [("ur5-s4-00", 0, 4), ("ur5-s4-01", 0, 4)]
    assert [r["robot_id"] for r in man["robots"]] == ["ur5-s4-00", "ur5-s4-01"]


def test_a_password_in_a_campaign_file_is_refused(tmp_path, capsys):
    # credentials come from the URL given on the command line, PG* variables or .pgpass, never a config file
    (tmp_path / "c.toml").write_text('store = "postgresql://lab:hunter2@127.0.0.1:1/fleet?serial=S"\n' + CONFIG)
    code, out, err = _cli(["campaign", "run", "--config", tmp_path / "c.toml", "--no-progress"], capsys)
    assert code == 2 and "no password in a campaign file" in err and "hunter2" not in err and err.count("\n") == 1
