"""The fake UR controller, driven by the real ur_rtde client (and a raw RTDE client).

Oracles: the RTDE wire format of UR's guide (raw client), stiffbayes.fk of the UR5
plus scipy's rotation vectors (TCP pose), UR's moveJ trapezoid (joint motion
against the controller's own timestamps), and the command log.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
import rtde_control
import rtde_receive
from scipy.spatial.transform import Rotation

import stiffbayes
from stiffbayes.hardware import rtde as rp
from stiffbayes.testing.fake_ur import HOME_Q, FakeURController

WRENCH = [1.5, -2.0, -18.7, 0.11, -0.05, 0.02]  # N, N m at the TCP, base frame
HZ = 125.0
TOOL = 0.1  # m: the module's fake streams the pose of a UR5 with this tool


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    log = tmp_path_factory.mktemp("fake_ur") / "commands.jsonl"
    plant = "stiffbayes.testing.fake_ur:FkPlant"
    with FakeURController(log_path=log, control_hz=HZ, plant=plant,
                          plant_kwargs={"robot": "ur5", "wrench": WRENCH, "tool_length": TOOL}) as f:
        yield f
    assert not f.running


@pytest.fixture(autouse=True)
def _reset(fake):
    fake.reset(q=HOME_Q)
    yield


@pytest.fixture(scope="module")
def ur5():
    """The model the fake streams: a UR5 with a TOOL-long tool."""
    return stiffbayes.load_robot("ur5", tool_length=TOOL)


@pytest.fixture
def receive(fake):
    r = rtde_receive.RTDEReceiveInterface(fake.host, HZ)
    yield r
    r.disconnect()


@pytest.fixture
def control(fake):
    c = rtde_control.RTDEControlInterface(fake.host, HZ)
    yield c
    if c.isConnected() and c.isProgramRunning():
        c.stopScript()
    c.disconnect()


def wait_for(pred, timeout=2.0, step=0.005):
    """Poll ``pred`` until it is true (exceptions count as false) or ``timeout`` s pass."""
    end = time.monotonic() + timeout
    while True:
        try:
            if pred():
                return True
        except (OSError, rp.ProtocolError):
            pass
        if time.monotonic() > end:
            return False
        time.sleep(step)


def moved_profile(tau, d, v, a):
    """UR's moveJ profile of the leading joint: distance s(tau) on a trapezoid/triangle."""
    if d >= v * v / a:
        ta, vp, total = v / a, v, d / v + v / a
    else:
        ta = math.sqrt(d / a)
        vp, total = a * ta, 2 * ta
    tau = min(max(tau, 0.0), total)
    if tau < ta:
        return 0.5 * a * tau**2
    if tau <= total - ta:
        return 0.5 * a * ta**2 + vp * (tau - ta)
    return d - 0.5 * a * (total - tau) ** 2


def pose_matches_fk(pose, t):
    """UR pose [x, y, z, rx, ry, rz] against a 4x4 transform (scipy rotation vectors)."""
    r = Rotation.from_rotvec(np.asarray(pose[3:])).as_matrix()
    return np.allclose(pose[:3], t[:3, 3], atol=1e-12) and np.allclose(r, t[:3, :3], atol=1e-12)


# ------------------------------------------------------------------ raw RTDE
def test_rtde_protocol_with_a_raw_client(fake):
    with rp.RTDEClient(fake.host, timeout=2.0) as c:
        assert not c.negotiate(3)
        assert c.negotiate(2)
        assert c.controller_version() == (5, 15, 0, 120394)
        rid, types = c.setup_outputs(["timestamp", "actual_q", "no_such_field"], HZ)
        assert rid == 0 and types == ["DOUBLE", "VECTOR6D", "NOT_FOUND"]
        rid, types = c.setup_inputs(["input_int_register_30", "no_such_input"])
        assert rid == 0 and types == ["INT32", "NOT_FOUND"]
        rid, types = c.setup_inputs(["input_int_register_30", "input_double_register_30"])
        assert rid == 1 and types == ["INT32", "DOUBLE"]
        names = ["timestamp", "actual_q", "safety_status_bits", "joint_mode", "payload_cog", "input_int_register_30",
                 "input_double_register_30"]
        rid, types = c.setup_outputs(names, HZ)
        assert rid == 1
        assert types == ["DOUBLE", "VECTOR6D", "UINT32", "VECTOR6INT32", "VECTOR3D", "INT32", "DOUBLE"]
        # a second client cannot take the registers this one writes
        with rp.RTDEClient(fake.host, timeout=2.0) as other:
            assert other.negotiate(2)
            rid2, types2 = other.setup_inputs(["input_double_register_30"])
            assert rid2 == 0 and types2 == ["IN_USE"]
        assert c.start()
        c.send_inputs(1, [-123, 4.25])
        t_wall = time.monotonic()
        pkts = [c.receive() for _ in range(40)]
        elapsed = time.monotonic() - t_wall
    ts = np.array([p["timestamp"] for p in pkts])
    steps = np.diff(ts) * HZ  # one package per control cycle; an overloaded controller skips cycles
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)
    assert np.round(steps).min() >= 1 and np.median(np.round(steps)) == 1
    assert elapsed > 0.7 * 39 / HZ  # streamed in real time, not faster
    assert all(p["actual_q"] == pytest.approx(HOME_Q, abs=0) for p in pkts)
    assert all(p["safety_status_bits"] == 1 for p in pkts)  # normal mode
    assert pkts[-1]["input_int_register_30"] == -123 and pkts[-1]["input_double_register_30"] == 4.25
    assert pkts[-1]["joint_mode"] == (253,) * 6


def test_receive_interface_default_recipe_and_tcp_pose(fake, receive, ur5):
    assert receive.isConnected()
    assert receive.getActualQ() == pytest.approx(HOME_Q, abs=0)
    t0 = receive.getTimestamp()
    assert wait_for(lambda: receive.getTimestamp() >= t0 + 0.05)
    assert pose_matches_fk(receive.getActualTCPPose(), np.asarray(stiffbayes.fk(ur5, np.asarray(HOME_Q))))
    assert receive.getActualTCPForce() == pytest.approx(WRENCH, abs=1e-12)
    assert receive.getFtRawWrench() == pytest.approx(WRENCH, abs=1e-12)
    assert receive.getSafetyStatusBits() == 1 and not receive.isProtectiveStopped()
    assert receive.getRobotMode() == 7 and receive.getSafetyMode() == 1
    assert receive.getRuntimeState() == 1  # no program yet


def test_unknown_output_variable_is_not_found(fake):
    with pytest.raises(RuntimeError, match="not found"):
        rtde_receive.RTDEReceiveInterface(fake.host, HZ, ["timestamp", "no_such_variable"])
    rec = [r for r in fake.read_log() if r["kind"] == "rtde" and r["request"] == "setup_outputs"][-1]
    assert rec["types"] == ["DOUBLE", "NOT_FOUND"] and not rec["accepted"]


# ------------------------------------------------------------ control script
def test_control_script_sync_movej(fake, control, receive, ur5):
    log = fake.read_log()
    started = [r for r in log if r["kind"] == "script" and r.get("event") == "started"][-1]
    assert started["program"] == "rtde_control" and started["ur_rtde_control_script"]
    assert control.isProgramRunning()
    target = np.array([0.3, -1.3, 1.2, -1.7, -1.5, 0.4])
    v, a = 0.6, 1.2
    d = float(np.max(np.abs(target - HOME_Q)))
    expected = d / v + v / a if d >= v * v / a else 2 * math.sqrt(d / a)
    t = time.monotonic()
    assert control.moveJ(target.tolist(), v, a, False)
    elapsed = time.monotonic() - t
    assert expected - 0.02 <= elapsed <= expected + 1.0
    assert wait_for(lambda: receive.getActualQ() == pytest.approx(target.tolist(), abs=1e-12))
    assert pose_matches_fk(receive.getActualTCPPose(), np.asarray(stiffbayes.fk(ur5, target)))
    cmd = fake.commands("moveJ")[-1]
    assert cmd["q"] == target.tolist() and cmd["speed"] == v and cmd["acceleration"] == a and cmd["async"] == 0


def test_async_movej_follows_the_trapezoid(fake, control):
    target = np.array([1.0, -1.5707963267948966, 1.2, -1.5707963267948966, -1.0, 0.0])
    v, a = 0.8, 2.0
    q0 = np.asarray(HOME_Q)
    dq = target - q0
    d = float(np.max(np.abs(dq)))
    total = d / v + v / a
    with rp.RTDEClient(fake.host, timeout=2.0) as c:
        assert c.negotiate(2)
        c.setup_outputs(["timestamp", "actual_q", "actual_qd", "output_int_register_2"], HZ)
        assert c.start()
        assert control.moveJ(target.tolist(), v, a, True)
        assert not control.isSteady()
        pkts = []
        end = time.monotonic() + total + 3.0
        while time.monotonic() < end:
            p = c.receive()
            pkts.append(p)
            if p["actual_q"] == tuple(target) and len(pkts) > 5 and not p["output_int_register_2"] & 0x8000:
                break
    start = [r for r in fake.read_log() if r["kind"] == "motion" and r["event"] == "start"][-1]
    assert start["duration"] == pytest.approx(total, abs=1e-12)
    t0 = start["controller_time"]
    moving = [p for p in pkts if t0 < p["timestamp"] < t0 + total]
    assert len(moving) >= 0.8 * total * HZ  # streamed all along the motion
    for p in moving:
        s = moved_profile(p["timestamp"] - t0, d, v, a)
        np.testing.assert_allclose(p["actual_q"], q0 + dq / d * s, rtol=0, atol=1e-12)
        assert max(abs(x) for x in p["actual_qd"]) <= v + 1e-12
        assert p["output_int_register_2"] & 0x8000  # async operation running
    assert max(max(abs(x) for x in p["actual_qd"]) for p in moving) == pytest.approx(v, abs=1e-12)
    assert pkts[-1]["actual_q"] == tuple(target)
    assert not pkts[-1]["output_int_register_2"] & 0x8000
    # "finished" once the plant (its own process) has answered for the target: a few cycles late at most
    arrived = next(p["timestamp"] for p in pkts if p["actual_q"] == tuple(target))
    assert t0 + total - 1.5 / HZ <= arrived <= pkts[-1]["timestamp"] <= arrived + 0.25
    assert wait_for(control.isSteady, timeout=2.0)


def test_stopj_decelerates_short_of_the_target(fake, control, receive):
    target = [1.2, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5707963267948966, 0.0]
    assert control.moveJ(target, 0.5, 1.0, True)
    time.sleep(0.8)  # cruising at 0.5 rad/s after 0.5 s
    control.stopJ(2.0, False)  # void in ur_rtde
    q_stop = np.asarray(receive.getActualQ())
    time.sleep(0.3)
    q_end = np.asarray(receive.getActualQ())
    assert np.array_equal(q_end, np.asarray(receive.getActualQ()))
    # decelerating from 0.5 rad/s at 2 rad/s^2 takes at most 0.5^2 / (2 * 2) rad
    assert 0.0 <= q_end[0] - q_stop[0] <= 0.5**2 / 4 + 0.5 / HZ + 1e-9
    assert 0.3 < q_end[0] < 1.2
    np.testing.assert_allclose(q_end[1:], target[1:], atol=0)
    stop = fake.commands("stopJ")[-1]
    assert stop["deceleration"] == 2.0 and stop["async"] == 0


def test_ft_sensor_payload_and_dashboard(fake, control, receive):
    import dashboard_client

    assert receive.getActualTCPForce() == pytest.approx(WRENCH, abs=1e-12)
    assert control.zeroFtSensor()
    assert wait_for(lambda: receive.getActualTCPForce() == pytest.approx([0.0] * 6, abs=1e-12))
    assert receive.getFtRawWrench() == pytest.approx(WRENCH, abs=1e-12)
    assert control.setPayload(1.904, [0.0, 0.0, 0.5])
    assert wait_for(lambda: receive.getPayload() == 1.904)
    assert receive.getPayloadCog() == [0.0, 0.0, 0.5]
    names = [c["name"] for c in fake.commands()[-2:]]
    assert names == ["zeroFtSensor", "setPayload"]
    assert fake.commands("setPayload")[-1]["mass"] == 1.904

    db = dashboard_client.DashboardClient(fake.host)
    db.connect()
    assert db.polyscopeVersion() == "5.15.0.120394"
    assert db.isInRemoteControl()
    assert db.running()
    assert db.robotmode() == "Robotmode: RUNNING"
    assert db.safetystatus() == "Safetystatus: NORMAL"
    db.loadURP("stiffness.urp")
    db.closePopup()
    db.disconnect()
    requests = [r["request"] for r in fake.read_log() if r["kind"] == "dashboard"]
    assert requests[-5:] == ["running", "robotmode", "safetystatus", "load stiffness.urp", "close popup"]


# ------------------------------------------------------------------- faults
def test_protective_stop_halts_motion(fake, control, receive):
    import dashboard_client

    fake.arm("protective_stop", after_s=0.3)
    target = [0.8, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5707963267948966, 0.0]
    assert not control.moveJ(target, 0.5, 1.0, False)  # ur_rtde gives up on the protective stop
    assert wait_for(receive.isProtectiveStopped)
    assert receive.getSafetyMode() == 3
    q1 = receive.getActualQ()
    time.sleep(0.2)
    assert receive.getActualQ() == q1 and 0.0 < q1[0] < 0.2
    assert not control.isProgramRunning()  # the program is paused
    db = dashboard_client.DashboardClient(fake.host)
    db.connect()
    db.unlockProtectiveStop()
    db.disconnect()
    assert wait_for(lambda: receive.getSafetyStatusBits() == 1)
    assert control.reuploadScript()
    assert wait_for(control.isProgramRunning)
    assert control.moveJ(target, 1.0, 2.0, False)
    assert wait_for(lambda: receive.getActualQ() == pytest.approx(target, abs=1e-12))
    events = [r["event"] for r in fake.read_log() if r["kind"] == "safety"]
    assert events[-2:] == ["protective_stop", "cleared"]


def test_second_control_interface_gets_in_use(fake, control):
    with pytest.raises(RuntimeError, match="already in use"):
        rtde_control.RTDEControlInterface(fake.host, HZ)


def test_drop_closes_every_socket_and_refuses_for_a_while(fake, receive):
    assert receive.isConnected()
    fake.drop(refuse_s=0.6)
    assert wait_for(lambda: not receive.isConnected(), timeout=3.0)
    for port in (30004, 29999, 30003):
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection((fake.host, port), timeout=1.0).close()
    assert wait_for(lambda: rp.probe_stream(fake.host, timeout=0.5) > 0, timeout=3.0)
    drops = [r for r in fake.read_log() if r["kind"] == "fault"]
    assert drops[-1]["fault"] == "drop" and drops[-1]["refuse_s"] == 0.6


def test_stale_stream_freeze_and_silence(fake):
    with rp.RTDEClient(fake.host, timeout=0.5) as c:
        assert c.negotiate(2)
        c.setup_outputs(["timestamp", "actual_q"], HZ)
        assert c.start()
        fake.stale("freeze")
        ts = [c.receive()["timestamp"] for _ in range(25)]  # the first few may have been in flight
        assert len(set(ts[5:])) == 1  # packages keep coming with the same timestamp
        fake.resume_stream()
        ts = [c.receive()["timestamp"] for _ in range(20)]
        assert ts[-1] > ts[0]
        fake.stale("silence")
        with pytest.raises(socket.timeout):
            for _ in range(200):
                c.receive()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection((fake.host, 30004), timeout=1.0).close()
    fake.resume_stream()
    assert rp.probe_stream(fake.host, timeout=1.0) > 0


def test_plant_is_plugged_through_its_spec(fake, ur5):
    """The module's fake runs the plant named by a spec string (a UR5 with a 0.1 m tool)."""
    bare = stiffbayes.load_robot("ur5")
    q = np.array([0.2, -1.0, 1.1, -1.2, -1.4, 0.3])
    fake.set_q(q)
    with rp.RTDEClient(fake.host, timeout=2.0) as c:
        assert c.negotiate(2)
        c.setup_outputs(["actual_q", "actual_TCP_pose", "actual_TCP_force"], HZ)
        assert c.start()
        pkt = c.receive()
    assert pkt["actual_q"] == tuple(q)
    assert pose_matches_fk(pkt["actual_TCP_pose"], np.asarray(stiffbayes.fk(ur5, q)))
    assert not pose_matches_fk(pkt["actual_TCP_pose"], np.asarray(stiffbayes.fk(bare, q)))
    fake.plant_call("set_wrench", [0.0, 0.0, -10.0, 0.0, 0.0, 0.0])
    with rp.RTDEClient(fake.host, timeout=2.0) as c:
        assert c.negotiate(2)
        c.setup_outputs(["actual_TCP_force"], HZ)
        assert c.start()
        assert c.receive()["actual_TCP_force"] == (0.0, 0.0, -10.0, 0.0, 0.0, 0.0)
    fake.plant_call("set_wrench", WRENCH)


# ------------------------------------------------------------------- timing
LATENCY = 0.4  # s each pose of the slow plant takes, busy on the CPU


@pytest.fixture(scope="module")
def slow_fake(tmp_path_factory):
    """A fake whose plant takes LATENCY s a pose (far above ur_rtde's 0.25 s stale limit)."""
    log = tmp_path_factory.mktemp("fake_ur_slow") / "commands.jsonl"
    with FakeURController(log_path=log, control_hz=HZ, plant_kwargs={"latency_s": LATENCY}) as f:
        yield f


def test_a_slow_plant_never_holds_the_stream_nor_the_dashboard(slow_fake):
    import dashboard_client

    bare = stiffbayes.load_robot("ur5")
    target = [0.6, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5707963267948966, 0.0]
    control = rtde_control.RTDEControlInterface(slow_fake.host, HZ)
    db = dashboard_client.DashboardClient(slow_fake.host)
    db.connect()
    try:
        with rp.RTDEClient(slow_fake.host, timeout=2.0) as c:
            assert c.negotiate(2)
            c.setup_outputs(["timestamp", "actual_q", "actual_TCP_pose", "output_int_register_2"], HZ)
            assert c.start()
            assert control.moveJ(target, 1.0, 2.0, True)
            pkts, arrival = [], []
            t_wall = time.monotonic()
            while time.monotonic() - t_wall < 2.5:
                pkts.append((time.monotonic(), c.receive()))
                if len(pkts) % 40 == 0:  # the dashboard answers while the plant computes
                    t = time.monotonic()
                    assert db.robotmode() == "Robotmode: RUNNING"
                    arrival.append(time.monotonic() - t)
        wall = np.array([w for w, _ in pkts])
        ts = np.array([p["timestamp"] for _, p in pkts])
        # one package per control cycle all along (an overloaded machine may skip a few), never a stall
        assert np.diff(wall).max() < 0.1 and np.all(np.diff(ts) > 0)
        assert len(pkts) >= 0.8 * (wall[-1] - wall[0]) * HZ
        assert max(arrival) < 0.1
        # the stream carries the latest pose the plant has answered: it lags the joints ...
        moving = [p for _, p in pkts if p["output_int_register_2"] & 0x8000]
        assert moving and not all(pose_matches_fk(p["actual_TCP_pose"], np.asarray(stiffbayes.fk(bare, np.asarray(p["actual_q"]))))
                                  for p in moving)
        # ... and the move reports "finished" only once the plant has answered for the target
        done = [p for _, p in pkts if p["actual_q"] == tuple(target) and not p["output_int_register_2"] & 0x8000]
        assert done and pose_matches_fk(done[0]["actual_TCP_pose"], np.asarray(stiffbayes.fk(bare, np.asarray(target))))
        # a synchronous move returns once the pose is there
        assert control.moveJ(list(HOME_Q), 1.0, 2.0, False)
        receive = rtde_receive.RTDEReceiveInterface(slow_fake.host, HZ)
        try:
            assert pose_matches_fk(receive.getActualTCPPose(), np.asarray(stiffbayes.fk(bare, np.asarray(HOME_Q))))
        finally:
            receive.disconnect()
        assert wait_for(control.isSteady, timeout=2.0)
    finally:
        db.disconnect()
        control.stopScript()
        control.disconnect()
    log = slow_fake.read_log()
    streams = [r for r in log if r["kind"] == "disconnect" and "max_send_gap_s" in r]
    assert streams and max(r["max_send_gap_s"] for r in streams) < 0.1


def test_the_command_line_offers_every_option_with_the_api_defaults():
    import dataclasses

    from stiffbayes.testing.fake_ur import FakeURConfig
    from stiffbayes.testing.fake_ur.__main__ import config_from_args, parser

    assert config_from_args([]) == FakeURConfig()
    dests = {a.dest for a in parser()._actions}
    assert {f.name for f in dataclasses.fields(FakeURConfig)} <= dests
    cfg = config_from_args(["--plant", "stiffbayes.testing.fake_ur:SimPlant", "--plant-kwargs", '{"seed": 3}',
                            "--plant-hz", "5", "--finish-delay", "0.05", "--steady-delay", "0.2", "--time-scale", "25",
                            "--min-scaled-motion", "0.03", "--version", "3.15.7.106331", "--initial-q", "0,-1,1,-1,-1,0"])
    assert (cfg.plant_hz, cfg.finish_delay_s, cfg.steady_delay, cfg.time_scale, cfg.min_scaled_motion_s) == (5, 0.05, 0.2, 25, 0.03)
    assert cfg.plant_kwargs == {"seed": 3} and cfg.version == (3, 15, 7, 106331) and cfg.rate == 125.0
    assert cfg.initial_q == (0.0, -1.0, 1.0, -1.0, -1.0, 0.0)
    text = parser().format_help()
    for opt in ("--plant-hz", "--finish-delay", "--steady-delay", "--time-scale", "--plant-kwargs", "--control-port"):
        assert opt in text
    for bad in (["--plant-kwargs", "[1, 2]"], ["--plant-hz", "0"], ["--finish-delay", "-1"], ["--version", "5.15"]):
        with pytest.raises(SystemExit):
            config_from_args(bad)
