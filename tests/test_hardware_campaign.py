"""Campaigns on hardware: the real ur_rtde client against the fake UR controller, the
real pyserial against a pty device, the campaign loop of stiffbayes.campaign.loop.

One fake controller (module scope) runs the simulated elastostatic UR5
(``SimPlant``: the exact model with gravity, a hidden true stiffness) with motions
played 25 times faster than real time. The serial device answers each request
with the wire length |T s − a| of the *same* simulated truth (``PoseWire`` on the
fake's streamed TCP pose), encoded in volts (seed 000 eq. 111); the scripted
operator hangs the 1.904 kg mass on the simulated arm when prompted. Faults are
injected through the fake (drop, protective stop), the serial device (silence,
garbage, unplug) and the operator (an interrupt, as a kill).

Oracles: the stopping rule and the report; the truth inside the posterior's 95 %
intervals; every stored differential against the linear model at the true
stiffness (design_matrix @ 1/k_true, 3 % + 3 µm); the store's integrity, statuses and
timestamps against the fake's fault log (no experiment measured across a fault, no
reading of an interrupted experiment); the fake's command log (no moveJ while
stopped or unarmed, setPayload with tool + load).
"""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

import stiffbayes
from stiffbayes.campaign import hardware_session as hardware
from stiffbayes.campaign.loop import draw_true_stiffness
from stiffbayes.campaign.loop import run_campaign as plain_run_campaign
from stiffbayes.campaign.store import CampaignStore, integrity_check
from stiffbayes.errors import HardwareError, SafetyError
from stiffbayes.hardware.prompts import ForceRigLoadHandler
from stiffbayes.mechanics.loads import HangingMass, wrench_base
from stiffbayes.mechanics.sensors import WirePotentiometer, design_matrix
from stiffbayes.testing.fake_serial import FakeSerialDevice, PoseWire
from stiffbayes.testing.fake_ur import HOME_Q
from fake_rig import ANCHOR, L_WIRE, MASS, OFFSET, V_SUPPLY, campaign_toml, sim_controller, wire_rig_head

TOOL_MASS = 0.3
LOAD = {"type": "hanging_mass", "mass": MASS, "offset": OFFSET}

RIG = wire_rig_head("fake-thesis-rig") + """
[hardware]
robot = "ur"
host = "{host}"
frequency = 125.0
command_timeout_s = 3.0
connect_timeout_s = 3.0
reconnect_attempts = 3
backoff_s = 0.2
tool_mass = {tool_mass}
tool_cog = [0.25, 0.0, 0.0]
load_handler = "operator"
prompt_timeout_s = 20.0
recover_timeout_s = 20.0
[hardware.sensor]
port = "{port}"
protocol = "volts"
request = "R"
length_m = {L}
supply_volts = {V}
n_average = 5
timeout_s = 0.5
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
        (d / "rig.toml").write_text(RIG.format(anchor=ANCHOR, offset=OFFSET, mass=MASS, host="127.0.0.1", tool_mass=TOOL_MASS,
                                               port="/dev/null", L=L_WIRE, V=V_SUPPLY))
        (d / "c.toml").write_text(campaign_toml("w.db", 1))
        hardware.dry_run(d / "c.toml", n=2, out=lambda s: None)

    yield from sim_controller(tmp_path_factory, "fake_ur_campaign", k_true, warm)


@pytest.fixture
def rigdir(tmp_path, fake):
    fake.reset(q=HOME_Q)
    fake.plant_call("remove_load")
    return tmp_path


class Operator:
    """The scripted operator: hangs / removes the mass on the simulated arm, clears stops.

    ``hooks[(kind, k)]`` runs at the k-th prompt (from 1) of ``kind`` ("hang",
    "remove", "stop") before the operator acts.
    """

    def __init__(self, fake, hooks=None):
        self.fake, self.hooks = fake, dict(hooks or {})
        self.messages: list[str] = []
        self.count = {"hang": 0, "remove": 0, "stop": 0}

    def __call__(self, message: str) -> str:
        self.messages.append(message)
        kind = "hang" if message.startswith("Hang") else "remove" if message.startswith(("Remove", "The campaign is pausing")) \
            else ("stop" if message.startswith("Safety stop") else None)
        assert kind is not None, message
        self.count[kind] += 1
        hook = self.hooks.get((kind, self.count[kind]))
        if hook is not None:
            hook()
        if kind == "hang":
            self.fake.plant_call("remove_load")
            self.fake.plant_call("apply_load", LOAD)
        elif kind == "remove":
            self.fake.plant_call("remove_load")
        else:  # as told: take any hung load off, clear the stop on the pendant
            self.fake.plant_call("remove_load")
            self.fake.clear_safety()
        return ""


def make_config(d, fake, port, *, store="hw.db", seed=3):
    link = d / "ttyWIRE"  # the configured port; re-pointed when the device is "replugged"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(port)
    (d / "rig.toml").write_text(RIG.format(anchor=ANCHOR, offset=OFFSET, mass=MASS, host=fake.host, tool_mass=TOOL_MASS,
                                           port=link, L=L_WIRE, V=V_SUPPLY))
    (d / "campaign.toml").write_text(campaign_toml(store, seed))
    return d / "campaign.toml", d / store


def device(fake, **kw):
    return FakeSerialDevice(PoseWire(fake.tcp_pose, ANCHOR, OFFSET), mode="poll", request=b"R", length_m=L_WIRE,
                            supply_volts=V_SUPPLY, noise_m=1e-6, decimals=7, seed=1, **kw)


def _t(iso: str) -> float:
    return dt.datetime.fromisoformat(iso).timestamp()


def store_state(path):
    with CampaignStore(path, create=False) as st:
        return st.experiments(), st.readings(), st.campaign()["status"]


def check_store(path, ur5, k_true):
    """Integrity; one good reading per measured experiment, matching the truth; none elsewhere."""
    ok, msgs = integrity_check(path)
    assert ok, msgs
    exps, reads, status = store_state(path)
    measured = exps[exps.status == "measured"]
    for e in exps.itertuples():
        rows = reads[reads.experiment == e.experiment]
        if e.status == "measured":
            assert len(rows) == 1 and bool(rows.good.iloc[0]), (e.experiment, rows)
        else:
            assert len(rows) == 0, (e.experiment, e.status, rows)  # nothing of an interrupted experiment
    good = reads[reads.good].set_index("experiment").loc[measured.experiment]
    np.testing.assert_allclose(good.value, good.loaded - good.unloaded, rtol=0, atol=1e-15)
    q = np.stack(measured.q.to_numpy())
    w = np.asarray(wrench_base(ur5, HangingMass(MASS, OFFSET), q))
    np.testing.assert_allclose(np.stack(measured.wrench.to_numpy()), w, rtol=1e-9, atol=1e-9)
    h = np.asarray(design_matrix(ur5, WirePotentiometer(ANCHOR, OFFSET), q, w))[:, 0, :]
    predicted = h @ (1.0 / k_true)  # seed 000 eq. 97: the linear model at the true stiffness
    np.testing.assert_allclose(good.value.to_numpy(), predicted, rtol=0.03, atol=3e-6)
    assert np.all(np.abs(predicted) > 5e-6)  # far above the noise of a differential (0.6 um)
    return exps, reads, status


def fault_times(fake, kind):
    return [r["t"] for r in fake.read_log() if r["kind"] == "fault" and r["fault"] == kind] + \
        [r["t"] for r in fake.read_log() if r["kind"] == "safety" and r.get("event") == kind]


def assert_nothing_measured_across(exps, times):
    for e in exps[exps.status == "measured"].itertuples():
        t0, t1 = _t(e.planned_at), _t(e.measured_at)
        for t in times:
            assert not (t0 <= t <= t1), (e.experiment, t0, t, t1)


# ======================================================================= tests
def test_whole_campaign_reaches_its_stopping_rule_and_writes_a_report(rigdir, fake, ur5, k_true):
    from stiffbayes.campaign.report import write_report

    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port)
        op, out = Operator(fake), []
        n_log = len(fake.read_log())
        res = hardware.run_campaign(cfg, armed=True, confirm=lambda m: "ARMED" in m, prompt=op, out=out.append, progress=False)
        assert dev.n_requests >= 2 * 5 * res.n_experiments  # n_average samples, unloaded + loaded
    assert res.stopped_reason == "target" and res.reached_target
    assert 4 <= res.n_experiments <= 10 and res.unexcitable == (0,)  # a hanging mass cannot load joint 1
    summ = res.summary()
    ident = summ[summ.identified]
    assert len(ident) == 5
    assert np.all(ident.rel_halfwidth <= 0.3)
    inside = (ident.ci_low <= k_true[ident.index]) & (k_true[ident.index] <= ident.ci_high)
    assert inside.sum() >= 4, (ident, k_true)
    exps, _, status = check_store(store, ur5, k_true)
    assert status == "finished" and set(exps.status) == {"measured"}
    # the operator hung and removed the mass once per experiment, told where
    hangs = [m for m in op.messages if m.startswith("Hang")]
    assert len(hangs) == res.n_experiments == op.count["remove"]
    assert "1.904 kg mass 0.5 m along tool +x" in hangs[0]
    # the controller: capped moveJ, payload tool + mass while it hangs, back to the tool
    log = fake.read_log()[n_log:]
    moves = [r for r in log if r["kind"] == "command" and r["name"] == "moveJ"]
    assert len(moves) >= res.n_experiments
    assert all(m["speed"] <= 0.5 and m["acceleration"] <= 1.0 for m in moves)
    payloads = [round(r["mass"], 9) for r in log if r["kind"] == "command" and r["name"] == "setPayload"]
    assert payloads[0] == TOOL_MASS and payloads.count(round(TOOL_MASS + MASS, 9)) == res.n_experiments
    report = write_report(res, rigdir / "report.html", truth=k_true)
    text = report.read_text()
    assert text.startswith("<!DOCTYPE html>") or "<html" in text[:200]
    assert "data:image/png;base64" in text and str(res.n_experiments) in text


def test_connection_drops_pause_reconnect_and_never_store_a_reading_across(rigdir, fake, ur5, k_true):
    out = []
    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port, seed=4)
        fake.arm("drop", after_s=0.05, refuse_s=0.6)  # during the first moveJ
        op = Operator(fake, {("hang", 2): lambda: fake.drop(refuse_s=0.4)})  # while the mass is being hung
        res = hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, prompt=op, out=out.append, progress=False)
    assert res.stopped_reason == "target"
    text = "\n".join(out)
    assert "campaign paused: UR controller" in text and "connection lost during moveJ" in text
    assert "interrupted between the readings" in text
    assert text.count("reconnected to") == 2
    exps, reads, status = check_store(store, ur5, k_true)
    assert status == "finished"
    failed = exps[exps.status == "failed"]
    assert len(failed) == 2 and all("redone" in r for r in failed.reason)
    for e in failed.itertuples():  # each interrupted experiment was redone at the same pose and measured
        again = exps[(exps.status == "measured") & (exps.experiment > e.experiment)]
        assert any(np.allclose(q, e.q, atol=1e-12) for q in again.q)
    assert_nothing_measured_across(exps, fault_times(fake, "drop"))


def test_protective_stop_is_detected_the_operator_told_nothing_stored(rigdir, fake, ur5, k_true):
    out = []
    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port, seed=5)
        fake.arm("protective_stop", after_s=0.05)  # during the first moveJ
        op = Operator(fake, {("hang", 2): lambda: fake.protective_stop("operator bumped the arm")})
        res = hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, prompt=op, out=out.append, progress=False)
    assert res.stopped_reason == "target"
    assert op.count["stop"] == 2  # the operator was asked to clear it, twice
    stops = [m for m in out if m.startswith("campaign paused") and "protective stop" in m]
    assert len(stops) == 2 and "clear it on the teach pendant" in stops[0]
    exps, reads, status = check_store(store, ur5, k_true)
    assert status == "finished" and (exps.status == "failed").sum() == 2
    assert_nothing_measured_across(exps, fault_times(fake, "protective_stop"))
    # no motion was commanded while the arm was in a protective stop
    stopped = False
    for r in fake.read_log():
        if r["kind"] == "safety":
            stopped = r["event"] == "protective_stop"
        assert not (stopped and r["kind"] == "command" and r["name"] == "moveJ"), r


def test_a_killed_campaign_resumes(rigdir, fake, ur5, k_true):
    def kill():
        raise KeyboardInterrupt  # the campaign dies at the 2nd load prompt (no clean stop)

    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port, seed=6)
        op = Operator(fake, {("hang", 2): kill})
        with pytest.raises(KeyboardInterrupt):
            hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, prompt=op, out=lambda s: None, progress=False)
        exps, reads, status = store_state(store)
        assert status == "running" and list(exps.status) == ["measured", "planned"]
        assert integrity_check(store)[0] and len(reads) == 1
        before = reads.set_index("id")
        op2 = Operator(fake)
        res = hardware.resume_campaign(store, armed=True, confirm=lambda m: True, prompt=op2, out=lambda s: None, progress=False)
    assert res.stopped_reason == "target"
    exps, reads, status = check_store(store, ur5, k_true)
    assert status == "finished" and exps.status.iloc[1] == "failed"
    after = reads.set_index("id").loc[before.index]
    assert after[["experiment", "unloaded", "loaded", "value", "good"]].equals(before[["experiment", "unloaded", "loaded", "value", "good"]])


def test_sensor_faults_give_clear_errors_and_corrupt_nothing(rigdir, fake, ur5, k_true):
    dev = device(fake)
    cfg, store = make_config(rigdir, fake, dev.port, seed=7)
    faults = [("no complete line within the 0.5 s time-out", lambda: dev.silence(True), lambda: dev.silence(False)),
              ("unparseable lines", lambda: dev.set(garbage_rate=1.0), lambda: dev.set(garbage_rate=0.0)),
              ("device disconnected or unreadable", dev.unplug, None)]
    for k, (message, inject, undo) in enumerate(faults):
        # the fault hits a loaded reading: of the 2nd experiment, then of each redo
        op = Operator(fake, {("hang", 2 if k == 0 else 1): inject})
        run = (lambda: hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, prompt=op, out=lambda s: None, progress=False)) \
            if k == 0 else (lambda: hardware.resume_campaign(store, armed=True, confirm=lambda m: True, prompt=op, out=lambda s: None,
                                                             progress=False))
        with pytest.raises(HardwareError, match=message) as info:
            run()
        assert "\n" not in str(info.value) and "ttyWIRE" in str(info.value)  # one line, naming the port
        assert op.count["remove"] == op.count["hang"]  # the operator was told to take the mass off
        exps, reads, status = check_store(store, ur5, k_true)
        assert status == "stopped" and exps.status.iloc[-1] == "planned"
        assert (exps.status == "measured").sum() == 1 and (exps.status == "failed").sum() == k
        if undo is not None:
            undo()
    # unplugged: a resume cannot even open the port, and says so before touching the robot
    n_log = len(fake.read_log())
    with pytest.raises(HardwareError, match="could not open the serial port"):
        hardware.resume_campaign(store, armed=True, confirm=lambda m: True, prompt=Operator(fake), out=lambda s: None, progress=False)
    assert not [r for r in fake.read_log()[n_log:] if r["kind"] == "connect"]
    with device(fake) as dev2:  # plugged in again
        make_config(rigdir, fake, dev2.port, seed=7)
        res = hardware.resume_campaign(store, armed=True, confirm=lambda m: True, prompt=Operator(fake), out=lambda s: None,
                                       progress=False)
    assert res.stopped_reason == "target"
    exps, reads, status = check_store(store, ur5, k_true)
    assert status == "finished" and (exps.status == "failed").sum() == 3


def test_an_unarmed_real_robot_never_moves(rigdir, fake):
    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port, seed=8)
        n_log = len(fake.read_log())
        # declined confirmation: refused before anything connects
        with pytest.raises(SafetyError, match="did not confirm"):
            hardware.run_campaign(cfg, armed=True, confirm=lambda m: False, prompt=Operator(fake), progress=False)
        assert not [r for r in fake.read_log()[n_log:] if r["kind"] == "connect"] and not store.exists()
        # not armed, through this module and through the campaign's own backend registry
        for k, run in enumerate((hardware.run_campaign, plain_run_campaign)):
            path = rigdir / f"unarmed{k}.db"
            with pytest.raises(SafetyError, match="not_armed"):
                run(cfg, path, armed=False, progress=False, out=lambda s: None)
            with CampaignStore(path, create=False) as st:
                assert "not armed" in st.refusals().reason.iloc[0]
        log = fake.read_log()[n_log:]
        assert [r for r in log if r["kind"] == "connect"]  # it did connect (to read where the arm is) ...
        assert not [r for r in log if r["kind"] == "command" and r["name"] == "moveJ"]  # ... and never moved
        assert dev.n_requests == 0


def test_dry_run_prints_the_plan_and_connects_to_nothing(rigdir, fake):
    from typer.testing import CliRunner

    from stiffbayes.cli import app

    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port, seed=9)
        n_log = len(fake.read_log())
        lines = []
        motions = hardware.dry_run(cfg, n=3, out=lines.append)
        cli = CliRunner().invoke(app, ["campaign", "run", "--config", str(cfg), "--dry-run"])
        assert cli.exit_code == 0, cli.output
        assert not fake.read_log()[n_log:]  # not a single connection to the controller
        assert dev.n_requests == 0 and not store.exists()
    assert "nothing is connected, nothing moves" in lines[0]
    assert any(f"UR at {fake.host}" in s and "NOT contacted" in s for s in lines)
    assert any("NOT opened" in s for s in lines) and sum(": safe" in s for s in lines) == len(motions) >= 3
    assert all(m.ok and m.duration_s > 0 for m in motions)
    assert "moveJ to q =" in cli.output


def test_automatic_force_rig_applies_the_load(rigdir, fake, ur5):
    with device(fake) as dev:
        cfg, _ = make_config(rigdir, fake, dev.port)
        rig = (rigdir / "rig.toml").read_text().replace('load_handler = "operator"', 'load_handler = "automatic"')
        rig += f'[hardware.force_rig]\ndriver = "fake-ur-force-rig"\nhost = "{fake.host}"\n'
        (rigdir / "rig.toml").write_text(rig)
        backends = hardware.build_backends(cfg, armed=True, confirmed=True)
        try:
            assert isinstance(backends.load_handler, ForceRigLoadHandler)
            load = HangingMass(MASS, OFFSET)
            backends.load_handler.apply(backends.robot, load, "mass_1904g")
            np.testing.assert_allclose(fake.state()["tcp_force"][:3], [0.0, 0.0, -MASS * 9.80665], atol=1e-9)
            assert fake.state()["payload"] == pytest.approx(TOOL_MASS + MASS)
            backends.load_handler.remove(backends.robot, load, "mass_1904g")
            np.testing.assert_allclose(fake.state()["tcp_force"], 0.0, atol=1e-12)
            assert fake.state()["payload"] == pytest.approx(TOOL_MASS)
        finally:
            backends.close()
