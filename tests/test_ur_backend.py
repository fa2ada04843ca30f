"""URRobot over the real ur_rtde client against the fake UR controller.

Oracles: stiffbayes.fk of the UR5 (TCP pose), the plant's wrench, UR's moveJ
profile time (arrival), the fake controller's command log (what reached the
controller, and what did not), and the injected faults.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time

import numpy as np
import pytest

import stiffbayes
from stiffbayes import ConfigurationError, HardwareError, SafetyError
from stiffbayes.hardware.ur import URRobot
from stiffbayes.hardware.ur_pose import matrix_to_ur_pose, movej_duration, ur_pose_to_matrix
from stiffbayes.mechanics.loads import HangingMass
from stiffbayes.testing.fake_ur import HOME_Q, FakeURController

WRENCH = [0.4, -0.3, -18.68, 0.05, 0.2, -0.01]
SPEED, ACC = 0.8, 1.6
Q_A = np.array([0.25, -1.35, 1.4, -1.6, -1.45, 0.3])
Q_B = np.array([-0.2, -1.7, 1.7, -1.5, -1.6, -0.3])


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    log = tmp_path_factory.mktemp("fake_ur_backend") / "commands.jsonl"
    with FakeURController(log_path=log, control_hz=125.0, plant_kwargs={"wrench": WRENCH}) as f:
        yield f
    assert not f.running


@pytest.fixture(scope="module")
def prompts():
    return []


@pytest.fixture(scope="module")
def robot(fake, prompts):
    r = URRobot(fake.host, speed_cap=SPEED, acc_cap=ACC, command_timeout=2.0, connect_timeout=2.0,
                reconnect_attempts=3, backoff=0.2, tool_mass=0.4, tool_cog=(0.0, 0.0, 0.03),
                operator=prompts.append)
    yield r
    r.close()


@pytest.fixture(autouse=True)
def _reset(fake):
    fake.reset(q=HOME_Q)
    yield


@pytest.fixture(scope="module")
def ur5():
    return stiffbayes.load_robot("ur5")


@contextlib.contextmanager
def settings(robot, **kw):
    """Temporarily change a URRobot's retry settings."""
    old = {k: getattr(robot, k) for k in kw}
    for k, v in kw.items():
        setattr(robot, k, v)
    try:
        yield robot
    finally:
        for k, v in old.items():
            setattr(robot, k, v)


def wait_status(robot, key, value, timeout=2.0):
    """Wait until the robot's streamed status shows ``key == value`` (the operator's view)."""
    end = time.monotonic() + timeout
    while robot.status().get(key) != value:
        assert time.monotonic() < end, robot.status()
        time.sleep(0.01)


def n_sent(fake, name="moveJ"):
    """moveJ commands that reached the controller: executed, or merely written to its registers."""
    log = fake.read_log()
    executed = sum(1 for r in log if r["kind"] == "command" and r["name"] == name)
    written = sum(1 for r in log if r["kind"] == "rtde_input" and r.get("recipe") == 1
                  and r["values"].get("input_int_register_0") == 1)
    return executed, written


def test_pose_conversions_round_trip():
    rng = np.random.default_rng(0)
    for k in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = [0.0, 1e-10, 0.3, 2.0, math.pi - 1e-9, math.pi][k % 6]
        pose = np.concatenate([rng.normal(size=3), angle * axis])
        t = ur_pose_to_matrix(pose)
        assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
        back = matrix_to_ur_pose(t)
        assert np.allclose(ur_pose_to_matrix(back), t, atol=1e-12)
        if angle < math.pi - 1e-6:  # the rotation vector is unique below pi
            assert np.allclose(back, pose, atol=1e-9)
    assert movej_duration([0] * 6, [0.1] + [0] * 5, 1.0, 1.0) == pytest.approx(2 * math.sqrt(0.1))
    assert movej_duration([0] * 6, [2.0] + [0] * 5, 1.0, 2.0) == pytest.approx(2.0 + 0.5)


def test_reads_come_from_the_stream(robot, fake, ur5):
    assert robot.connected
    np.testing.assert_allclose(robot.actual_q(), HOME_Q, atol=0)
    np.testing.assert_allclose(robot.tcp_pose(), np.asarray(stiffbayes.fk(ur5, np.asarray(HOME_Q))), atol=1e-12)
    np.testing.assert_allclose(robot.tcp_wrench(), WRENCH, atol=1e-12)


def test_move_joints_arrives_in_realistic_time(robot, fake, ur5):
    before = n_sent(fake)
    t = time.monotonic()
    robot.move_joints(Q_A)
    elapsed = time.monotonic() - t
    d = float(np.max(np.abs(Q_A - HOME_Q)))
    expected = d / SPEED + SPEED / ACC if d >= SPEED**2 / ACC else 2 * math.sqrt(d / ACC)
    assert expected - 0.02 <= elapsed <= expected + 1.5
    np.testing.assert_allclose(robot.actual_q(), Q_A, atol=1e-12)
    np.testing.assert_allclose(robot.tcp_pose(), np.asarray(stiffbayes.fk(ur5, Q_A)), atol=1e-12)
    assert n_sent(fake) == (before[0] + 1, before[1] + 1)
    cmd = fake.commands("moveJ")[-1]
    assert cmd["q"] == Q_A.tolist()
    assert (cmd["speed"], cmd["acceleration"], cmd["async"]) == (SPEED, ACC, 1)
    # an explicit, slower speed is sent as asked
    robot.move_joints(Q_B, speed=0.5, acceleration=1.0)
    cmd = fake.commands("moveJ")[-1]
    assert (cmd["q"], cmd["speed"], cmd["acceleration"]) == (Q_B.tolist(), 0.5, 1.0)
    np.testing.assert_allclose(robot.actual_q(), Q_B, atol=1e-12)


def test_refused_requests_send_nothing(robot, fake):
    before = n_sent(fake)
    with pytest.raises(SafetyError, match="speed_cap"):
        robot.move_joints(Q_A, speed=2 * SPEED)
    with pytest.raises(SafetyError, match="acc_cap"):
        robot.move_joints(Q_A, acceleration=ACC * 1.01)
    with pytest.raises(ConfigurationError, match="'q'"):
        robot.move_joints(Q_A[:5])
    with pytest.raises(ConfigurationError, match="non-finite"):
        robot.move_joints(np.where(np.arange(6) == 2, np.nan, Q_A))
    with pytest.raises(ConfigurationError, match="'mass'"):
        robot.set_payload(-1.0)
    assert n_sent(fake) == before
    with pytest.raises(ConfigurationError, match="speed_cap"):
        URRobot(fake.host, speed_cap=5.0, connect=False)
    with pytest.raises(ConfigurationError, match="reconnect_attempts"):
        URRobot(fake.host, reconnect_attempts=0, connect=False)


def test_ft_sensor_payload_and_loads(robot, fake, prompts):
    np.testing.assert_allclose(robot.tcp_wrench(), WRENCH, atol=1e-12)
    robot.zero_ft_sensor()
    end = time.monotonic() + 1.0
    while np.any(robot.tcp_wrench() != 0.0) and time.monotonic() < end:
        time.sleep(0.01)
    np.testing.assert_allclose(robot.tcp_wrench(), 0.0, atol=1e-12)
    assert fake.commands()[-1]["name"] == "zeroFtSensor"
    robot.set_payload(1.0, (0.0, 0.01, 0.02))
    assert fake.commands("setPayload")[-1]["mass"] == 1.0
    # a hung mass: the operator is asked, then the payload is tool + load at the combined CoG
    load = HangingMass(1.904, (0.0, 0.0, 0.5), label="cantilever tip")
    robot.apply_load(load)
    assert "cantilever tip" in prompts[-1] and "1.904" in prompts[-1]
    cmd = fake.commands("setPayload")[-1]
    assert cmd["mass"] == pytest.approx(0.4 + 1.904, abs=1e-12)
    np.testing.assert_allclose(cmd["cog"], [0.0, 0.0, (0.4 * 0.03 + 1.904 * 0.5) / 2.304], atol=1e-12)
    assert fake.state()["payload"] == pytest.approx(2.304)
    robot.remove_load()
    assert "Remove" in prompts[-1]
    cmd = fake.commands("setPayload")[-1]
    assert (cmd["mass"], cmd["cog"]) == (0.4, [0.0, 0.0, 0.03])
    with pytest.raises(ConfigurationError, match="operator"):
        URRobot(fake.host, connect=False).apply_load(load)


def test_is_steady_at_rest(robot, fake):
    robot.move_joints(Q_A)
    end = time.monotonic() + 2.0
    while not robot.is_steady():
        assert time.monotonic() < end
        time.sleep(0.02)
    results = [c["result"] for c in fake.commands("isSteady")]
    assert results[-1] is True


def test_stop_interrupts_a_move(robot, fake):
    far = np.asarray(HOME_Q) + np.array([1.5, 0, 0, 0, 0, 0])
    box = {}

    def move():
        try:
            robot.move_joints(far, speed=0.5, acceleration=1.0)
        except HardwareError as exc:
            box["error"] = exc

    th = threading.Thread(target=move)
    th.start()
    end = time.monotonic() + 3.0
    while not fake.state()["moving"]:
        assert time.monotonic() < end
        time.sleep(0.01)
    time.sleep(0.3)
    robot.stop()
    th.join(5.0)
    assert not th.is_alive()
    assert "stopped by stop()" in str(box["error"])
    q = robot.actual_q()
    assert 0.0 < q[0] < 0.5
    time.sleep(0.1)
    np.testing.assert_array_equal(robot.actual_q(), q)  # at rest when move_joints raised
    stop = fake.commands("stopJ")[-1]
    assert stop["deceleration"] == robot.stop_deceleration


# ------------------------------------------------------------------- faults
def test_protective_stop_mid_move(robot, fake):
    fake.arm("protective_stop", after_s=0.3)
    with pytest.raises(HardwareError, match="protective stop during moveJ"):
        robot.move_joints(Q_A)
    q = robot.actual_q()  # reads still work during the stop
    assert 0.0 < float(np.max(np.abs(q - HOME_Q))) < float(np.max(np.abs(Q_A - HOME_Q)))
    before = n_sent(fake)
    with pytest.raises(HardwareError, match="protective stop"):
        robot.move_joints(Q_A)
    assert n_sent(fake) == before  # nothing sent while stopped
    fake.clear_safety()  # the operator clears it on the pendant
    wait_status(robot, "safety_status_bits", 1)
    scripts = sum(1 for r in fake.read_log() if r["kind"] == "script" and r.get("event") == "started")
    robot.move_joints(Q_A)  # the paused control script is re-uploaded, then the move goes through
    np.testing.assert_allclose(robot.actual_q(), Q_A, atol=1e-12)
    assert sum(1 for r in fake.read_log() if r["kind"] == "script" and r.get("event") == "started") == scripts + 1


def test_emergency_stop(robot, fake):
    fake.emergency_stop()
    wait_status(robot, "safety", "robot emergency stop, emergency stop, stopped due to safety")
    with pytest.raises(HardwareError, match="emergency stop"):
        robot.move_joints(Q_A)
    fake.clear_safety()
    wait_status(robot, "safety_status_bits", 1)
    robot.move_joints(Q_A)
    np.testing.assert_allclose(robot.actual_q(), Q_A, atol=1e-12)


def test_connection_drop_mid_move_then_reconnect(robot, fake):
    count = robot.connect_count
    fake.arm("drop", after_s=0.3, refuse_s=0.3)
    with pytest.raises(HardwareError, match="connection lost during moveJ"):
        robot.move_joints(Q_A)
    robot.move_joints(Q_B)  # reconnects (with backoff) and moves
    np.testing.assert_allclose(robot.actual_q(), Q_B, atol=1e-12)
    assert robot.connect_count == count + 1
    assert fake.commands("moveJ")[-1]["q"] == Q_B.tolist()


def test_unrecoverable_drop_raises_then_recovers(robot, fake):
    with settings(robot, reconnect_attempts=2, backoff=0.1):
        fake.drop(refuse_s=3.0)
        t = time.monotonic()
        time.sleep(robot.stale_after + 0.05)  # until then the last data is still fresh
        with pytest.raises(HardwareError, match="cannot \\(re\\)connect after 2 attempt.*refused"):
            robot.actual_q()
        assert time.monotonic() - t < 2.8  # gave up while the controller was still away
        time.sleep(max(0.0, 3.2 - (time.monotonic() - t)))
        np.testing.assert_allclose(robot.actual_q(), HOME_Q, atol=0)


def test_stale_stream_is_detected(robot, fake):
    robot.actual_q()
    with settings(robot, reconnect_attempts=1):
        fake.stale("freeze")
        time.sleep(robot.stale_after + 0.05)  # data younger than stale_after is still fresh
        before = n_sent(fake)
        with pytest.raises(HardwareError, match="timestamp stuck"):
            robot.actual_q()
        with pytest.raises(HardwareError, match="timestamp stuck"):
            robot.move_joints(Q_A)
        assert n_sent(fake) == before
    fake.resume_stream()
    robot.move_joints(Q_A)
    np.testing.assert_allclose(robot.actual_q(), Q_A, atol=1e-12)


def test_stale_stream_during_a_move(robot, fake):
    fake.arm("stale", after_s=0.3, mode="silence")
    t = time.monotonic()
    with pytest.raises(HardwareError, match="stale RTDE stream during moveJ"):
        robot.move_joints(Q_A)
    # detection after stale_after, then at most 1 s for a best-effort stopJ
    assert time.monotonic() - t < 0.3 + robot.stale_after + 1.0 + 1.0
    assert fake.commands()[-1]["name"] == "stopJ"  # the commands still reach the controller
    fake.resume_stream()
    robot.move_joints(Q_B)
    np.testing.assert_allclose(robot.actual_q(), Q_B, atol=1e-12)


def test_hung_command_is_bounded(robot, fake):
    fake.hang_script()
    t = time.monotonic()
    with pytest.raises(HardwareError, match="did not complete within 2 s"):
        robot.zero_ft_sensor()
    assert time.monotonic() - t < robot.command_timeout + 0.5
    fake.resume_script()  # the controller answers late; the link is kept
    count = robot.connect_count
    robot.zero_ft_sensor()
    assert robot.connect_count == count
    assert [c["name"] for c in fake.commands()[-2:]] == ["zeroFtSensor", "zeroFtSensor"]


def test_unreachable_controller():
    t = time.monotonic()
    with pytest.raises(HardwareError, match="cannot \\(re\\)connect after 1 attempt.*not streaming"):
        URRobot("127.250.250.250", reconnect_attempts=1, connect_timeout=0.5)
    assert time.monotonic() - t < 2.0


def test_close_stops_the_script_and_disconnects(robot, fake):
    robot.close()
    assert fake.commands()[-1]["name"] == "stopScript"
    assert fake.state()["runtime_state"] == 1
    end = time.monotonic() + 2.0
    while set(fake.state()["connections"]) - {"control"}:
        assert time.monotonic() < end
        time.sleep(0.02)
    with pytest.raises(HardwareError, match="closed"):
        robot.actual_q()
    robot.close()  # idempotent
