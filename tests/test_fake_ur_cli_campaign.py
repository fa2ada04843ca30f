"""Issue 18: the fake controller as a new user starts it, a hardware campaign from the command line.

``python -m stiffbayes.testing.fake_ur --plant stiffbayes.testing.fake_ur:SimPlant``
(the simulated elastostatic UR5, its plant at the default 125 Hz) and ``stiffbayes
campaign run --config campaign.toml --armed`` (the armed confirmation typed on a
pseudo-terminal) against it, with a wire potentiometer on a pty (the real pyserial;
``PoseWire`` on the fake's streamed TCP pose) and the fake's force rig hanging the
mass; meanwhile another process keeps one core busy.

Oracles: the controller's log (no stale-stream stop: no ``stopJ``, the client's RTDE
streams opened once and never closed before the end, no wall-clock gap between two
streamed packages near ur_rtde's 0.25 s stale limit), the campaign's output (no
pause, no reconnection), its exit status and its store (every experiment measured).
"""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys

import pytest

import stiffbayes
from stiffbayes.campaign.loop import draw_true_stiffness
from stiffbayes.campaign.store import CampaignStore
from stiffbayes.hardware.ur_pose import ur_pose_to_matrix
from stiffbayes.testing.fake_serial import FakeSerialDevice, PoseWire
from stiffbayes.testing.fake_ur import CONTROL_PORT, RTDE_PORT, control_request
from stiffbayes.testing.fake_ur.client import _ports_free, _random_loopback
from fake_rig import ANCHOR, L_WIRE, OFFSET, V_SUPPLY, campaign_toml, wire_rig_head

pytestmark = pytest.mark.slow

STALE_AFTER = 0.25  # s: ur.URRobot's default at 125 Hz, max(0.25, 20 / 125)

RIG = wire_rig_head("fake-cli-rig") + """
[hardware]
robot = "ur"
host = "{host}"
frequency = 125.0
tool_mass = 0.3
tool_cog = [0.25, 0.0, 0.0]
load_handler = "automatic"
[hardware.force_rig]
driver = "fake-ur-force-rig"
host = "{host}"
timeout = 30.0
[hardware.sensor]
port = "{port}"
protocol = "volts"
request = "R"
length_m = {L}
supply_volts = {V}
n_average = 5
timeout_s = 0.5
"""

CAMPAIGN = campaign_toml("cli.db", seed=3, max_experiments=6)


def _cli() -> list[str]:
    script = os.path.join(os.path.dirname(sys.executable), "stiffbayes")
    return [script] if os.path.exists(script) else [sys.executable, "-m", "stiffbayes"]


def _start_fake(log, k_true, timeout=300.0):
    """``python -m stiffbayes.testing.fake_ur`` on a free loopback address; (process, host)."""
    for _ in range(8):
        host = _random_loopback()
        if _ports_free(host, (RTDE_PORT, 29999, 30003, CONTROL_PORT)):
            break
    cmd = [sys.executable, "-m", "stiffbayes.testing.fake_ur", "--host", host, "--log", str(log),
           "--plant", "stiffbayes.testing.fake_ur:SimPlant",
           "--plant-kwargs", json.dumps({"k_true": [float(k) for k in k_true], "seed": 0})]
    # everything else at its default: motions in real time, the plant at 125 Hz, control at 500 Hz
    err = open(str(log) + ".stderr", "wb")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL)
    err.close()
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    line = proc.stdout.readline().decode() if ready else ""
    if "listening on" not in line:
        proc.kill()
        proc.wait()
        pytest.fail(f"the fake controller did not start: {line!r}; {open(str(log) + '.stderr').read()[-2000:]}")
    return proc, host


def _stop(proc, timeout=10.0):
    if proc.poll() is None:
        proc.terminate()  # SIGTERM: the fake shuts down cleanly and logs its "stop" record
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_cli_fake_with_simplant_runs_a_campaign_without_a_stale_stream(tmp_path):
    ur5 = stiffbayes.load_robot("ur5")
    k_true = draw_true_stiffness(ur5, 5)
    log = tmp_path / "fake.jsonl"
    fake, host = _start_fake(log, k_true)
    busy = master = slave = None
    try:
        def tcp_pose():
            return ur_pose_to_matrix(control_request(host, CONTROL_PORT, "state")["tcp_pose"])

        with FakeSerialDevice(PoseWire(tcp_pose, ANCHOR, OFFSET), mode="poll", request=b"R", length_m=L_WIRE,
                              supply_volts=V_SUPPLY, noise_m=1e-6, decimals=7, seed=1) as dev:
            (tmp_path / "rig.toml").write_text(RIG.format(anchor=ANCHOR, offset=OFFSET, host=host, port=dev.port,
                                                          L=L_WIRE, V=V_SUPPLY))
            (tmp_path / "campaign.toml").write_text(CAMPAIGN)
            master, slave = pty.openpty()  # the armed confirmation wants a terminal
            os.write(master, b"yes\n")
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])  # one core kept busy
            run = subprocess.run(_cli() + ["campaign", "run", "--config", str(tmp_path / "campaign.toml"), "--armed",
                                           "--no-progress"], cwd=tmp_path, stdin=slave, capture_output=True, text=True,
                                 timeout=600)
            busy.kill()
            busy.wait()
            busy = None
            assert dev.n_requests >= 2 * 5  # the wire was read (unloaded + loaded, 5 samples each)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)
        _stop(fake)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "ARMED" in run.stderr
    # the campaign: no pause, no reconnection, every experiment measured
    assert "campaign paused" not in run.stderr and "reconnect" not in run.stderr, run.stderr[-3000:]
    with CampaignStore(tmp_path / "cli.db", create=False) as st:
        exps = st.experiments()
        assert st.campaign()["status"] == "finished"
    assert len(exps) >= 4 and set(exps.status) == {"measured"}
    # the controller: no stale-stream stop
    recs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    assert recs[0]["kind"] == "start" and recs[0]["config"]["plant_hz"] == 125.0
    assert recs[-1]["kind"] == "stop", "the fake did not shut down cleanly"
    commands = [r["name"] for r in recs if r["kind"] == "command"]
    assert commands.count("moveJ") >= len(exps) and "stopJ" not in commands and "stopL" not in commands
    assert not [r for r in recs if r["kind"] in ("plant_error", "controller_error", "fault")]
    # the client's RTDE streams (its probe, the receive interface, the control interface's): opened
    # once, closed only when the campaign closed the robot; none reopened after a stall
    streams = [r for r in recs if r["kind"] == "disconnect" and "max_send_gap_s" in r]
    probes = [r for r in streams if r["packages"] <= 10]
    sessions = [r for r in streams if r["packages"] > 10]
    last_command = max(r["t"] for r in recs if r["kind"] == "command")
    assert len(probes) == 1 and len(sessions) == 2, streams
    assert all(r["t"] >= last_command for r in sessions)
    assert sum(r["kind"] == "connect" and r["service"] == "rtde" for r in recs) == 3
    gaps = [r["max_send_gap_s"] for r in sessions]  # what the client saw: never near the stale limit
    assert max(gaps) < STALE_AFTER, gaps
