"""Hardware campaigns with three dial gauges: the real ur_rtde client against the fake UR
controller, the real pyserial against three ptys (or one multi-channel box), the campaign loop.

One fake controller (module scope) runs the simulated elastostatic UR5 (``SimPlant``, a
hidden true stiffness, motions 25 times faster than real time). Three gauges touch the
cantilever end along base x, y and z; each device encodes e · s of the *same* simulated
truth (``PoseGauge`` on the fake's streamed TCP pose): gauges x and y answer requests,
gauge z streams lines stamped by its own clock (skewed by 1234.5 s from the host's).

Oracles: the stopping rule; the truth inside the 95 % intervals; every stored differential
of every gauge against the linear model at the true stiffness (design_matrix @ 1/k_true,
3 % + 3 µm); three readings per measured experiment, none elsewhere; the store's
integrity; the gauge faults (silence, garbage, unplug, a stuck stream) each a one-line
error naming the port, nothing wrong stored, and resume finishing the campaign.
"""

from __future__ import annotations

import os
import pty
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import stiffbayes
from stiffbayes.campaign import hardware_session as hardware
from stiffbayes.campaign.loop import draw_true_stiffness
from stiffbayes.campaign.store import CampaignStore, integrity_check
from stiffbayes.errors import HardwareError
from stiffbayes.hardware.serial_box import open_boxes
from stiffbayes.mechanics.loads import HangingMass, wrench_base
from stiffbayes.mechanics.sensors import DialGauge, design_matrix
from stiffbayes.testing.fake_serial import FakeSerialBox, FakeSerialDevice, PoseGauge
from stiffbayes.testing.fake_ur import HOME_Q
from fake_rig import MASS, OFFSET, campaign_toml, sim_controller

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
AXES = {"gauge_x": [1.0, 0.0, 0.0], "gauge_y": [0.0, 1.0, 0.0], "gauge_z": [0.0, 0.0, 1.0]}
LOAD = {"type": "hanging_mass", "mass": MASS, "offset": OFFSET}
SKEW = 1234.5  # s, gauge z's clock ahead of the host's
PLUGIN = "plugin_sensor:DigimaticGauge"

RIG = """
name = "fake-three-gauges"
robot = "ur5"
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
reconnect_attempts = 3
backoff_s = 0.2
tool_mass = 0.3
tool_cog = [0.25, 0.0, 0.0]
prompt_timeout_s = 20.0
recover_timeout_s = 20.0
"""
GAUGE = """
[sensors.{name}]
type = "dial_gauge"
axis = {axis}
offset = {offset}
sigma = 2e-6
"""
POLL = """
[hardware.sensors.{name}]
port = "{port}"
protocol = "distance"
request = "R"
n_average = 5
timeout_s = 0.5
"""
TIMED = """
[hardware.sensors.{name}]
port = "{port}"
protocol = {{ preset = "distance", timestamp = true }}
n_average = 5
timeout_s = 0.5
"""
BOX = """
[hardware.sensors.{name}]
driver = "serial-box"
port = "{port}"
channels = 3
channel = {channel}
unit = "mm"
timestamp = true
n_average = 5
timeout_s = 0.5
"""
PLUGGED = """
[hardware.sensors.{name}]
driver = "{plugin}"
port = "{port}"
n_average = 5
"""


@pytest.fixture(scope="module")
def ur5():
    return stiffbayes.load_robot("ur5")


@pytest.fixture(scope="module")
def k_true(ur5):
    return draw_true_stiffness(ur5, 5)


@pytest.fixture(scope="module")
def fake(tmp_path_factory, k_true):
    def warm(d):
        write_rig(d, "127.0.0.1", {nm: POLL.format(name=nm, port="/dev/null") for nm in AXES}, store="w.db", seed=1)
        hardware.dry_run(d / "campaign.toml", n=2, out=lambda s: None)

    yield from sim_controller(tmp_path_factory, "fake_ur_gauges", k_true, warm)


@pytest.fixture
def rigdir(tmp_path, fake):
    fake.reset(q=HOME_Q)
    fake.plant_call("remove_load")
    return tmp_path


class Pose:
    """The fake's streamed TCP pose, fetched at most every 2 ms (the devices sample it at 100-200 Hz)."""

    def __init__(self, fake):
        self.fake, self.t, self.pose, self.lock = fake, -1.0, None, threading.Lock()

    def __call__(self):
        with self.lock:
            if time.monotonic() - self.t > 0.002:
                self.pose, self.t = self.fake.tcp_pose(), time.monotonic()
            return self.pose


class Operator:
    """Hangs / removes the mass on the simulated arm when prompted; ``hooks[k]()`` runs at the k-th hang."""

    def __init__(self, fake, hooks=None):
        self.fake, self.hooks, self.hangs, self.removes = fake, dict(hooks or {}), 0, 0

    def __call__(self, message: str) -> str:
        if message.startswith("Hang"):
            self.hangs += 1
            if self.hangs in self.hooks:
                self.hooks[self.hangs]()
            self.fake.plant_call("remove_load")
            self.fake.plant_call("apply_load", LOAD)
        else:
            assert message.startswith(("Remove", "The campaign is pausing")), message
            self.removes += 1
            self.fake.plant_call("remove_load")
        return ""


def write_rig(d, host, tables, *, store, seed, load_handler="operator", extra=""):
    head = RIG.format(mass=MASS, offset=OFFSET, host=host) + f'load_handler = "{load_handler}"\n' + extra
    gauges = "".join(GAUGE.format(name=nm, axis=ax, offset=OFFSET) for nm, ax in AXES.items())
    (d / "rig.toml").write_text(head + gauges + "".join(tables.values()))
    (d / "campaign.toml").write_text(campaign_toml(store, seed, max_experiments=8))
    return d / "campaign.toml", d / store


def link(d, name, port):
    """The configured port ``d/name``: a link re-pointed when the device is plugged in again."""
    p = d / name
    if p.is_symlink() or p.exists():
        p.unlink()
    p.symlink_to(port)
    return p


def gauges(fake, pose, *, z_mode="timed"):
    """Gauges x and y answering requests, gauge z streaming with its own clock (or polled)."""
    devs = {nm: FakeSerialDevice(PoseGauge(pose, AXES[nm], OFFSET), protocol="distance", mode="poll", request=b"R",
                                 noise_m=1e-6, decimals=5, seed=i) for i, nm in enumerate(("gauge_x", "gauge_y"))}
    devs["gauge_z"] = z_device(pose) if z_mode == "timed" else FakeSerialDevice(
        PoseGauge(pose, AXES["gauge_z"], OFFSET), mode="poll", request=b"1", terminator=b"\r", noise_m=1e-6, seed=2,
        encode=lambda x: f"01A{x * 1e3:+012.5f}".encode())
    return devs


def z_device(pose):
    return FakeSerialDevice(PoseGauge(pose, AXES["gauge_z"], OFFSET), protocol="distance", timestamps=True,
                            clock_skew_s=SKEW, rate_hz=200.0, noise_m=1e-6, decimals=5, seed=2)


def port_tables(d, devs):
    return {nm: (TIMED if nm == "gauge_z" else POLL).format(name=nm, port=link(d, f"tty_{nm}", dev.port))
            for nm, dev in devs.items()}


def check_store(path, ur5, k_true):
    """Integrity; three good readings per measured experiment, matching the truth; none elsewhere."""
    ok, msgs = integrity_check(path)
    assert ok, msgs
    with CampaignStore(path, create=False) as st:
        exps, reads, status = st.experiments(), st.readings(), st.campaign()["status"]
    measured = exps[exps.status == "measured"]
    for e in exps.itertuples():
        rows = reads[reads.experiment == e.experiment]
        if e.status == "measured":
            assert sorted(rows.sensor) == sorted(AXES) and rows.good.all(), (e.experiment, rows)
        else:
            assert len(rows) == 0, (e.experiment, e.status, rows)  # nothing of an interrupted experiment
    if len(measured):
        q = np.stack(measured.q.to_numpy())
        w = np.asarray(wrench_base(ur5, HangingMass(MASS, OFFSET), q))
        big = 0
        for nm, ax in AXES.items():
            good = reads[reads.good & (reads.sensor == nm)].set_index("experiment").loc[measured.experiment]
            h = np.asarray(design_matrix(ur5, DialGauge(ax, OFFSET), q, w))[:, 0, :]
            predicted = h @ (1.0 / k_true)  # seed 000 eq. 97 at the true stiffness
            np.testing.assert_allclose(good.value.to_numpy(), predicted, rtol=0.03, atol=3e-6)
            big += int(np.sum(np.abs(predicted) > 1e-5))
        assert big >= len(measured)  # far above the noise of a differential (~0.6 um)
    return exps, reads, status


def check_result(res, k_true):
    assert res.stopped_reason == "target" and res.reached_target and res.unexcitable == (0,)
    summ = res.summary()
    ident = summ[summ.identified]
    assert len(ident) == 5 and np.all(ident.rel_halfwidth <= 0.3)
    inside = (ident.ci_low <= k_true[ident.index]) & (k_true[ident.index] <= ident.ci_high)
    assert inside.sum() >= 4, (ident, k_true)


# ======================================================================= tests
def test_three_gauges_campaign_from_the_command_line_with_a_plugin_gauge(rigdir, fake, ur5, k_true, monkeypatch, capsys):
    """``stiffbayes campaign run --armed --allow-driver``: gauges x, y on the serial driver, z through the
    example plug-in (examples/plugin_sensor.py), the fake's force rig hanging the mass; the armed
    confirmation typed on a pseudo-terminal."""
    from stiffbayes.cli import main

    monkeypatch.syspath_prepend(str(EXAMPLES))
    pose = Pose(fake)
    devs = gauges(fake, pose, z_mode="plugin")
    master = slave = None
    try:
        tables = {nm: POLL.format(name=nm, port=devs[nm].port) for nm in ("gauge_x", "gauge_y")}
        tables["gauge_z"] = PLUGGED.format(name="gauge_z", plugin=PLUGIN, port=devs["gauge_z"].port)
        cfg, store = write_rig(rigdir, fake.host, tables, store="cli.db", seed=3, load_handler="automatic",
                               extra=f'[hardware.force_rig]\ndriver = "fake-ur-force-rig"\nhost = "{fake.host}"\n')
        # without --allow-driver: one line naming the table and the driver, nothing connected or stored
        n_log = len(fake.read_log())
        with pytest.raises(SystemExit) as info:
            main(["campaign", "run", "--config", str(cfg), "--armed", "--no-progress"])
        err = capsys.readouterr().err
        assert info.value.code == 2 and err.count("\n") == 1 and "[hardware.sensors.gauge_z]: driver " in err
        assert f"--allow-driver {PLUGIN}" in err and not store.exists()
        assert not [r for r in fake.read_log()[n_log:] if r["kind"] in ("connect", "command")]  # nothing connected
        master, slave = pty.openpty()  # the armed confirmation wants a terminal
        os.write(master, b"yes\n")
        with os.fdopen(os.dup(slave), "r") as tty_in:
            monkeypatch.setattr(sys, "stdin", tty_in)
            with pytest.raises(SystemExit) as info:
                main(["campaign", "run", "--config", str(cfg), "--armed", "--no-progress", "--allow-driver", PLUGIN])
        out = capsys.readouterr()
        assert info.value.code == 0, out.err[-3000:]
        assert "ARMED" in out.err and "target ±30% reached" in out.out
        assert all(d.n_requests >= 10 for d in devs.values())  # every gauge read, unloaded and loaded
        # resume: the store allows no raw driver; --rig (the same sensor table) or --allow-driver does
        with pytest.raises(SystemExit) as info:
            main(["campaign", "resume", str(store), "--no-progress"])
        err = capsys.readouterr().err
        assert info.value.code == 2 and err.count("\n") == 1 and str(store) in err and f"--allow-driver {PLUGIN}" in err
        with pytest.raises(SystemExit) as info:
            main(["campaign", "resume", str(store), "--no-progress", "--rig", str(rigdir / "rig.toml")])
        assert info.value.code == 0, capsys.readouterr().err[-3000:]
    finally:
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)
        for d in devs.values():
            d.stop()
    exps, reads, status = check_store(store, ur5, k_true)
    assert status == "finished" and set(exps.status) == {"measured"} and 3 <= len(exps) <= 8
    with CampaignStore(store, create=False) as st:
        assert st.campaign()["config"]["allowed_drivers"] == [PLUGIN]
        fit = st.latest_fit()["summary"]
    summ = pd.DataFrame(fit)  # the final fit the command printed (column -> values)
    ident = summ[summ.identified.astype(bool)]
    truth = k_true[ident.joint.to_numpy() - 1]
    assert len(ident) == 5 and np.all(ident.rel_halfwidth <= 0.3)
    assert np.sum((ident.ci_low <= truth) & (truth <= ident.ci_high)) >= 4, (ident, k_true)


def test_gauge_faults_end_in_one_line_and_resume_finishes(rigdir, fake, ur5, k_true):
    """Gauge z (a timestamped stream, its clock 1234.5 s ahead) goes silent, sends garbage, repeats a
    stale line, is unplugged; each time the campaign stops with a one-line error naming its port, the
    interrupted experiment leaves nothing, and resume goes on; plugged in again, it finishes."""
    pose = Pose(fake)
    devs = gauges(fake, pose)
    z = devs["gauge_z"]
    cfg, store = write_rig(rigdir, fake.host, port_tables(rigdir, devs), store="faults.db", seed=7)
    faults = [("no complete line within the 0.5 s time-out", lambda: z.silence(True), lambda: z.silence(False)),
              ("unparseable lines", lambda: z.set(garbage_rate=1.0), lambda: z.set(garbage_rate=0.0)),
              ("no fresh sample within the 0.5 s time-out: .* timestamped before the read", z.freeze, lambda: z.freeze(False)),
              ("device disconnected or unreadable", z.unplug, None)]
    try:
        for k, (message, inject, undo) in enumerate(faults):
            op = Operator(fake, {2 if k == 0 else 1: inject})  # the fault hits a loaded reading
            kw = dict(armed=True, confirm=lambda m: True, prompt=op, out=lambda s: None, progress=False)
            with pytest.raises(HardwareError, match=message) as info:
                hardware.run_campaign(cfg, **kw) if k == 0 else hardware.resume_campaign(store, **kw)
            assert "\n" not in str(info.value) and "tty_gauge_z" in str(info.value)  # one line, naming the port
            assert op.removes == op.hangs  # the mass was taken off
            exps, reads, status = check_store(store, ur5, k_true)
            assert status == "stopped" and exps.status.iloc[-1] == "planned"
            assert (exps.status == "measured").sum() == 1 and (exps.status == "failed").sum() == k
            if undo is not None:
                undo()
        devs["gauge_z"] = z = z_device(pose)  # plugged in again
        link(rigdir, "tty_gauge_z", z.port)
        res = hardware.resume_campaign(store, armed=True, confirm=lambda m: True, prompt=Operator(fake), out=lambda s: None,
                                       progress=False)
    finally:
        for d in devs.values():
            d.stop()
    check_result(res, k_true)
    exps, reads, status = check_store(store, ur5, k_true)
    assert status == "finished" and (exps.status == "failed").sum() == 4


def test_three_gauges_on_one_box_campaign(rigdir, fake, ur5, k_true):
    """The three gauges on one multi-channel box (one pty, lines ``t x y z`` stamped by the box's clock,
    skewed by -50 s): the port opened once, one acquisition per reading; the stopping rule reached."""
    pose = Pose(fake)
    box = FakeSerialBox([PoseGauge(pose, ax, OFFSET) for ax in AXES.values()], timestamps=True, clock_skew_s=-50.0,
                        rate_hz=200.0, noise_m=1e-6, decimals=5, seed=4)
    try:
        port = link(rigdir, "ttyBOX", box.port)
        tables = {nm: BOX.format(name=nm, port=port, channel=i + 1) for i, nm in enumerate(AXES)}
        cfg, store = write_rig(rigdir, fake.host, tables, store="box.db", seed=5)
        seen = []
        op = Operator(fake, {1: lambda: seen.append(open_boxes())})
        res = hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, prompt=op, out=lambda s: None, progress=False)
    finally:
        box.stop()
    assert seen == [{str(port): 3}] and open_boxes() == {}  # one box for the three sensors, closed at the end
    check_result(res, k_true)
    exps, reads, status = check_store(store, ur5, k_true)
    assert status == "finished" and set(exps.status) == {"measured"}
