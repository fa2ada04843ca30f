"""Hardware campaigns with network trackers: the fake UR controller, the real ur_rtde client,
the NatNet pose tracker (the real ``natnet`` client against the fake Motive) and the
TCP point stream (against the fake adapter), both streaming what the controller's plant
says the tool does (``FakeURController.tcp_pose``: the same simulated truth the arm is in).

Oracles: the stopping rule; the truth (the plant's hidden k) inside the intervals; every
stored differential against the linear model at the true stiffness (design_matrix @ 1/k,
3 % + 4 noise sd); the store's integrity; for each instrument fault (silence, garbage,
unplug, stale stream) a one-line HardwareError naming the instrument, nothing of the
interrupted experiment stored, and a resume that finishes. One campaign runs through the
command line (``stiffbayes campaign run --armed``, confirmed on a pseudo-terminal).
"""

from __future__ import annotations

import importlib.util
import os
import pty
import subprocess
import sys

import numpy as np
import pytest

import stiffbayes
from stiffbayes.campaign import hardware_session as hardware
from stiffbayes.campaign.loop import draw_true_stiffness
from stiffbayes.campaign.store import CampaignStore, integrity_check
from stiffbayes.errors import HardwareError
from stiffbayes.mechanics.loads import HangingMass, wrench_base
from stiffbayes.mechanics.sensors import PointTracker, PoseTracker, design_matrix
from stiffbayes.testing.fake_natnet import FakeNatNetServer
from stiffbayes.testing.fake_tracker_stream import FakeTrackerStream
from stiffbayes.testing.fake_ur import HOME_Q
from fake_rig import campaign_toml, sim_controller

NEEDS_NATNET = pytest.mark.skipif(importlib.util.find_spec("natnet") is None, reason="the natnet package is not installed")

OFFSET = [0.5, 0.0, 0.0]  # the tracked point and the mass, tool frame
MASS = 1.904
LOAD = {"type": "hanging_mass", "mass": MASS, "offset": OFFSET}
POS_SD, ROT_SD, N_AVG = 20e-6, 1e-4, 10  # one frame's noise; differential sd = frame sd * sqrt(2 / N_AVG)
WORLD_FROM_BASE = np.array([[1.0, 0, 0, 1.2], [0, 0, -1.0, 0.3], [0, 1.0, 0, -0.4], [0, 0, 0, 1.0]])  # Motive's Y up
BODY_IN_TOOL = np.eye(4)
BODY_IN_TOOL[:3, 3] = OFFSET
BODY_IN_TOOL[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # the body's axes turned on the tool
BASE_FROM_WORLD = np.linalg.inv(WORLD_FROM_BASE).tolist()

SENSOR = {
    "natnet": f"""[sensors.tracker]
type = "pose_tracker"
offset = {OFFSET}
sigma = 5e-5
""",
    "stream": f"""[sensors.tracker]
type = "point_tracker"
offset = {OFFSET}
sigma = 5e-6
"""}

HEAD = """
name = "tracker-rig"
robot = "ur5"
{sensor}
[loads.mass_1904g]
type = "hanging_mass"
mass = {mass}
offset = {offset}
[safety]
box_lo = [-1.0, -1.0, 0.0]
box_hi = [1.0, 1.0, 1.1]
sigma_min = 0.05
[hardware]
robot = "ur"
host = "{host}"
frequency = 125.0
command_timeout_s = 3.0
connect_timeout_s = 3.0
tool_mass = 0.3
tool_cog = [0.25, 0.0, 0.0]
prompt_timeout_s = 20.0
recover_timeout_s = 20.0
"""
LOADS = {"operator": 'load_handler = "operator"\n',
         "automatic": 'load_handler = "automatic"\n[hardware.force_rig]\ndriver = "fake-ur-force-rig"\nhost = "{host}"\n'
                      "timeout = 30.0\n"}
INSTRUMENT = {
    "natnet": """[hardware.sensors.tracker]
driver = "natnet"
server = "127.0.0.1"
command_port = {port}
rigid_body = "tool_body"
base_from_world = {bfw}
n_average = {n}
timeout_s = 1.0
connect_timeout_s = 1.0
latency_s = 0.004
""",
    "stream": """[hardware.sensors.tracker]
driver = "tcp-stream"
host = "127.0.0.1"
port = {port}
output = "point"
base_from_world = {bfw}
n_average = {n}
timeout_s = 1.0
connect_timeout_s = 1.0
"""}



@pytest.fixture(scope="module")
def ur5():
    return stiffbayes.load_robot("ur5")


@pytest.fixture(scope="module")
def k_true(ur5):
    return draw_true_stiffness(ur5, 11)


@pytest.fixture(scope="module")
def fake(tmp_path_factory, k_true):
    def warm(d):
        write_config(d, "natnet", host="127.0.0.1", port=1510, handler="operator", seed=1, store="w.db")
        hardware.dry_run(d / "campaign.toml", n=2, out=lambda s: None)

    yield from sim_controller(tmp_path_factory, "fake_ur_trackers", k_true, warm)


@pytest.fixture
def rigdir(tmp_path, fake):
    fake.reset(q=HOME_Q)
    fake.plant_call("remove_load")
    return tmp_path


def write_config(d, kind, *, host, port, handler, seed, store="hw.db"):
    rig = HEAD.format(sensor=SENSOR[kind], mass=MASS, offset=OFFSET, host=host)
    rig += LOADS[handler].format(host=host) + INSTRUMENT[kind].format(port=port, bfw=BASE_FROM_WORLD, n=N_AVG)
    (d / "rig.toml").write_text(rig)
    (d / "campaign.toml").write_text(campaign_toml(store, seed))
    return d / "campaign.toml", d / store


def natnet_server(fake, port=0, seed=1):
    return FakeNatNetServer(fake.tcp_pose, command_port=port, body_in_tool=BODY_IN_TOOL, world_from_base=WORLD_FROM_BASE,
                            noise_m=POS_SD, noise_rad=ROT_SD, latency_s=0.004, seed=seed)


def stream_server(fake, port=0, seed=1):
    target = np.eye(4)
    target[:3, 3] = OFFSET
    return FakeTrackerStream(fake.tcp_pose, port=port, target_in_tool=target, world_from_base=WORLD_FROM_BASE,
                             noise_m=POS_SD / 2, rate_hz=120.0, seed=seed)


def port_of(srv):
    return srv.command_port if isinstance(srv, FakeNatNetServer) else srv.port


class Operator:
    """Hangs / removes the mass on the simulated arm when prompted; ``hooks[(kind, k)]`` run first."""

    def __init__(self, fake, hooks=None):
        self.fake, self.hooks = fake, dict(hooks or {})
        self.count = {"hang": 0, "remove": 0}

    def __call__(self, message: str) -> str:
        kind = "hang" if message.startswith("Hang") else "remove"
        self.count[kind] += 1
        hook = self.hooks.get((kind, self.count[kind]))
        if hook is not None:
            hook()
        self.fake.plant_call("remove_load")
        if kind == "hang":
            self.fake.plant_call("apply_load", LOAD)
        return ""


def check_store(path, ur5, k_true, kind):
    """Integrity; the readings of each measured experiment match the truth; none elsewhere."""
    ok, msgs = integrity_check(path)
    assert ok, msgs
    with CampaignStore(path, create=False) as st:
        exps, reads, status = st.experiments(), st.readings(), st.campaign()["status"]
    sensor = PoseTracker(OFFSET) if kind == "natnet" else PointTracker(OFFSET)
    m = sensor.n_components
    measured = exps[exps.status == "measured"]
    for e in exps.itertuples():
        rows = reads[reads.experiment == e.experiment]
        assert len(rows) == (m if e.status == "measured" else 0), (e.experiment, e.status, rows)
    if len(measured):
        q = np.stack(measured.q.to_numpy())
        w = np.asarray(wrench_base(ur5, HangingMass(MASS, OFFSET), q))
        predicted = np.asarray(design_matrix(ur5, sensor, q, w)) @ (1.0 / k_true)  # (E, m): seed 000 eq. 97
        got = np.stack([reads[reads.experiment == e].sort_values("component").value.to_numpy() for e in measured.experiment])
        sd = np.array([POS_SD] * 3 + [ROT_SD] * 3)[:m] * np.sqrt(2 / N_AVG) * (1 if kind == "natnet" else 0.5)
        np.testing.assert_allclose(got, predicted, rtol=0, atol=0.03 * np.abs(predicted).max() + 4 * sd.max())
        assert np.abs(predicted[:, :3]).max() > 40 * sd[:3].max()  # far above the noise
    return exps, reads, status


def inside_intervals(summary, k_true):
    lo, hi, ident = (np.asarray(summary[c]) for c in ("ci_low", "ci_high", "identified"))
    ident = ident.astype(bool)
    return ident, (lo <= k_true) & (k_true <= hi)


# ======================================================================= tests
def _cli() -> list[str]:
    script = os.path.join(os.path.dirname(sys.executable), "stiffbayes")
    return [script] if os.path.exists(script) else [sys.executable, "-m", "stiffbayes"]


@NEEDS_NATNET
@pytest.mark.slow  # a fresh process compiles the campaign (~45 s)
def test_cli_campaign_with_the_natnet_pose_tracker(rigdir, fake, ur5, k_true):
    with natnet_server(fake) as srv:
        cfg, store = write_config(rigdir, "natnet", host=fake.host, port=srv.command_port, handler="automatic", seed=3)
        master, slave = pty.openpty()  # the armed confirmation wants a terminal
        try:
            os.write(master, b"yes\n")
            run = subprocess.run(_cli() + ["campaign", "run", "--config", str(cfg), "--armed", "--no-progress"],
                                 cwd=rigdir, stdin=slave, capture_output=True, text=True, timeout=500)
        finally:
            os.close(master)
            os.close(slave)
        assert srv.n_frames > 0 and srv.clients
    assert run.returncode == 0, run.stderr[-3000:]
    assert "ARMED" in run.stderr and "campaign paused" not in run.stderr
    exps, reads, status = check_store(store, ur5, k_true, "natnet")
    assert status == "finished" and set(exps.status) == {"measured"} and 2 <= len(exps) <= 10
    with CampaignStore(store, create=False) as st:
        summary = st.latest_fit()["summary"]
    ident, inside = inside_intervals(summary, k_true)
    assert ident.sum() == 5 and not ident[0]  # a hanging mass cannot load joint 1
    assert inside[ident].sum() >= 4, (summary, k_true)


@pytest.mark.parametrize("kind", ["stream", pytest.param("natnet", marks=NEEDS_NATNET)])
def test_instrument_faults_give_clear_errors_corrupt_nothing_and_resume_finishes(rigdir, fake, ur5, k_true, kind):
    make = natnet_server if kind == "natnet" else stream_server
    srv = make(fake)
    port = port_of(srv)
    cfg, store = write_config(rigdir, kind, host=fake.host, port=port, handler="operator", seed=5)
    who = f"127.0.0.1:{port}"
    box = {"srv": srv}
    silence = (lambda: srv.silence(True), lambda: srv.silence(False)) if kind == "natnet" else \
        (lambda: srv.stall(True), lambda: srv.stall(False))
    faults = [("no sample arrived", *silence),
              ("malformed packets", lambda: srv.set(garbage_rate=1.0), lambda: srv.set(garbage_rate=0.0)),
              ("old frame number or timestamp", lambda: srv.stale("freeze"), lambda: srv.stale(None)),
              ("no sample arrived|connection closed|cannot connect", srv.unplug, None)]
    try:
        for k, (message, inject, undo) in enumerate(faults):
            op = Operator(fake, {("hang", 2 if k == 0 else 1): inject})  # a loaded reading is hit
            kw = dict(armed=True, confirm=lambda m: True, prompt=op, out=lambda s: None, progress=False)
            with pytest.raises(HardwareError, match=message) as info:
                hardware.run_campaign(cfg, **kw) if k == 0 else hardware.resume_campaign(store, **kw)
            assert "\n" not in str(info.value) and who in str(info.value)
            assert op.count["remove"] == op.count["hang"]  # the operator was told to take the mass off
            exps, reads, status = check_store(store, ur5, k_true, kind)
            assert status == "stopped" and exps.status.iloc[-1] == "planned"
            assert (exps.status == "measured").sum() == 1 and (exps.status == "failed").sum() == k
            if undo is not None:
                undo()
        # unplugged: a resume cannot even connect to the instrument, and says so before touching the robot
        n_log = len(fake.read_log())
        with pytest.raises(HardwareError, match="no answer to the connection request|cannot connect") as info:
            hardware.resume_campaign(store, armed=True, confirm=lambda m: True, prompt=Operator(fake), out=lambda s: None,
                                     progress=False)
        assert who in str(info.value)
        assert not [r for r in fake.read_log()[n_log:] if r["kind"] == "connect"]
        box["srv"] = make(fake, port=port, seed=2)  # the instrument is back
        res = hardware.resume_campaign(store, armed=True, confirm=lambda m: True, prompt=Operator(fake), out=lambda s: None,
                                       progress=False)
    finally:
        box["srv"].unplug()
    assert res.stopped_reason == "target" and res.reached_target
    exps, reads, status = check_store(store, ur5, k_true, kind)
    assert status == "finished" and (exps.status == "failed").sum() == len(faults)  # each interrupted one redone
    summ = res.summary()
    ident = summ[summ.identified]
    inside = (ident.ci_low <= k_true[ident.index]) & (k_true[ident.index] <= ident.ci_high)
    assert len(ident) == 5 and inside.sum() >= 4, (ident, k_true)
