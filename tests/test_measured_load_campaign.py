"""Campaign (4) of issue 13: a force pull measured by the UR wrist F/T, on the fake UR controller.

The fake controller's plant is the simulated elastostatic UR5 (``SimPlant``, a hidden
true stiffness) whose pull loses 4 % over its pulley (``pull_bias = -0.04``: the
true force is 0.96 x nominal); the declared force rig (``fake-ur-force-rig``) applies
the pull, the wire potentiometer on a pty reads the deflection, and the wrist F/T
(``ur-wrist-ft``) streams the plant's true wrench plus noise (3.5 N, 0.2 N m per
package) offset by its zeroFtSensor.

Oracles: the stopping rule; the truth inside the intervals; each stored measured
wrench against the plant's true pull (0.96 x the nominal wrench at the pose, within
the noise of a mean of n packages), the nominal wrench kept beside it; the exported
table carries the measured wrench and its sd; faults during the loaded read (the link
dropped: redone within the run; the stream stalled for good: a one-line message) store
nothing of the interrupted experiment, and a resume finishes.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

import stiffbayes
from stiffbayes.campaign import hardware_session as hardware
from stiffbayes.campaign.loop import draw_true_stiffness
from stiffbayes.campaign.store import CampaignStore, integrity_check
from stiffbayes.errors import HardwareError
from stiffbayes.mechanics.loads import ForcePull, wrench_base
from stiffbayes.testing.fake_serial import FakeSerialDevice, PoseWire
from stiffbayes.testing.fake_ur import HOME_Q
from fake_rig import ANCHOR, L_WIRE, OFFSET, V_SUPPLY, campaign_toml, sim_controller

PULL_N, DIRECTION, BIAS = 40.0, [0.0, 0.0, -1.0], -0.04
N_SAMPLES = 100
SF, SM = 3.5, 0.2  # the fake F/T's noise per package (a UR5e's stated precision)
FORCE_SD, MOMENT_SD = 1.0, 0.05  # the lab's drift floor between zero and reading, stated in the rig

RIG = """
name = "fake-pull-rig"
robot = "ur5"
[sensors.wire]
type = "wire_potentiometer"
anchor = {anchor}
offset = {offset}
sigma = 2e-6
[loads.pull_40N]
type = "force_pull"
force = {pull}
direction = {direction}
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
reconnect_attempts = 2
backoff_s = 0.2
tool_mass = 0.3
tool_cog = [0.25, 0.0, 0.0]
load_handler = "automatic"
recover_timeout_s = 4.0
[hardware.force_rig]
driver = "fake-ur-force-rig"
host = "{host}"
[hardware.force_meter]
driver = "ur-wrist-ft"
n_samples = {n}
force_sd = {sf}
moment_sd = {sm}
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
    yield from sim_controller(tmp_path_factory, "fake_ur_pull", k_true, plant_kwargs={"effects": {"pull_bias": BIAS}},
                              ft_noise=(SF, SM), ft_seed=11)


def make_config(d, fake, port, *, store="pull.db", seed=3):
    (d / "rig.toml").write_text(RIG.format(anchor=ANCHOR, offset=OFFSET, pull=PULL_N, direction=DIRECTION, host=fake.host,
                                           n=N_SAMPLES, sf=FORCE_SD, sm=MOMENT_SD, port=port, L=L_WIRE, V=V_SUPPLY))
    (d / "campaign.toml").write_text(campaign_toml(store, seed))
    return d / "campaign.toml", d / store


def device(fake):
    return FakeSerialDevice(PoseWire(fake.tcp_pose, ANCHOR, OFFSET), mode="poll", request=b"R", length_m=L_WIRE,
                            supply_volts=V_SUPPLY, noise_m=1e-6, decimals=7, seed=1)


def check_store(path, ur5):
    """Integrity; measured experiments carry the nominal and the measured wrench; nothing elsewhere."""
    assert integrity_check(path)[0]
    with CampaignStore(path, create=False) as st:
        exps, reads = st.experiments(), st.readings()
        frame, _ = st.readings_table()
    measured = exps[exps.status == "measured"]
    for e in exps.itertuples():
        rows = reads[reads.experiment == e.experiment]
        assert len(rows) == (1 if e.status == "measured" else 0), (e.experiment, e.status, rows)
    q = np.stack(measured.q.to_numpy())
    nominal = np.asarray(wrench_base(ur5, ForcePull(PULL_N, np.asarray(DIRECTION), np.asarray(OFFSET)), q))
    np.testing.assert_allclose(np.stack(measured.wrench.to_numpy()), nominal, rtol=1e-9, atol=1e-9)  # kept as planned
    w = np.stack(measured.measured_wrench.to_numpy())
    se = np.array([SF] * 3 + [SM] * 3) / np.sqrt(N_SAMPLES)
    assert np.all(np.abs(w - (1 + BIAS) * nominal) < 5 * se + 1e-3 * np.abs(nominal)), (w, nominal)
    ratio = -w[:, 2] / PULL_N
    assert abs(ratio.mean() - (1 + BIAS)) < 4 * se[2] / PULL_N / np.sqrt(len(ratio))  # measuring matters: 0.96, not 1
    sd = np.stack(measured.wrench_sd.to_numpy())  # the stated floor and the sem of the mean
    np.testing.assert_allclose(sd, np.broadcast_to(np.sqrt(np.array([FORCE_SD] * 3 + [MOMENT_SD] * 3) ** 2 + se**2), sd.shape),
                               rtol=0.1)
    by_exp = frame.set_index("experiment")  # the table: measured wrench in fx_N.., its sd beside it
    np.testing.assert_allclose(by_exp.loc[measured.experiment, ["fx_N", "fy_N", "fz_N", "mx_Nm", "my_Nm", "mz_Nm"]].to_numpy(), w)
    np.testing.assert_allclose(by_exp.loc[measured.experiment, ["sd_fx_N", "sd_fy_N", "sd_fz_N", "sd_mx_Nm", "sd_my_Nm",
                                                                "sd_mz_Nm"]].to_numpy(), sd)
    return exps


@pytest.fixture
def rigdir(tmp_path, fake):
    fake.disarm()
    fake.resume_stream()
    fake.reset(q=HOME_Q)
    fake.plant_call("remove_load")
    return tmp_path


def test_a_pull_measured_by_the_wrist_ft_reaches_the_stopping_rule(rigdir, fake, ur5, k_true):
    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port)
        n_log = len(fake.read_log())
        res = hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, out=lambda s: None, progress=False)
    assert res.stopped_reason == "target" and res.reached_target
    assert res.unexcitable == (0,)  # a vertical pull cannot load joint 1 (the F/T's noise barely does)
    summ = res.summary().iloc[list(res.identifiable)]
    inside = (summ.ci_low <= k_true[summ.index]) & (k_true[summ.index] <= summ.ci_high)
    assert len(summ) == 5 and inside.all(), (summ, k_true)
    assert np.all(summ.rel_halfwidth <= 0.3)
    exps = check_store(store, ur5)
    assert set(exps.status) == {"measured"}
    zeros = [r for r in fake.read_log()[n_log:] if r["kind"] == "command" and r["name"] == "zeroFtSensor"]
    assert len(zeros) == res.n_experiments  # zeroed once per experiment, unloaded
    # the exported table: the measured wrench and its sd, read back as the fit reads it
    from stiffbayes.campaign.export import export_table
    from stiffbayes.data.table import read_table

    table, _ = export_table(store, rigdir / "pull.csv")
    ds = read_table(table)
    w = np.stack(exps.measured_wrench.to_numpy())
    np.testing.assert_allclose(ds.arrays().wrench, w, rtol=1e-12)
    np.testing.assert_allclose(ds.wrench_sd, np.stack(exps.wrench_sd.to_numpy()), rtol=1e-12)


def test_ft_faults_during_the_loaded_read_store_nothing_and_resume_finishes(rigdir, fake, ur5):
    out: list[str] = []
    with device(fake) as dev:
        cfg, store = make_config(rigdir, fake, dev.port, seed=4)
        # the link drops while the pull is on and the F/T is read: paused, reconnected, the experiment redone
        fake.arm("drop", after_s=0.3, on="zeroFtSensor", refuse_s=0.5)
        res = hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, out=out.append, progress=False, max_experiments=3)
        assert res.n_experiments == 3 and any("campaign paused" in m for m in out)
        exps = check_store(store, ur5)
        assert (exps.status == "failed").sum() == 1 and (exps.status == "measured").sum() == 3
        # the F/T stream stalls for good during the loaded read: one line, nothing stored of that experiment
        fake.arm("stale", after_s=0.3, on="zeroFtSensor", mode="freeze")
        with pytest.raises(HardwareError) as info:
            hardware.resume_campaign(store, armed=True, confirm=lambda m: True, out=out.append, progress=False, max_experiments=6)
        assert "\n" not in str(info.value) and "did not come back" in str(info.value)
        exps = check_store(store, ur5)
        assert exps.status.iloc[-1] == "planned" and (exps.status == "measured").sum() == 3
        fake.resume_stream()
        res = hardware.resume_campaign(store, armed=True, confirm=lambda m: True, out=out.append, progress=False, max_experiments=10)
    assert res.stopped_reason == "target"
    exps = check_store(store, ur5)
    assert (exps.status == "failed").sum() == 2


class PullCell:
    """pymodbus's TCP server as the load cell in the pull's cable: its register holds |f| of the
    fake plant's true wrench (int32, 0.01 N per count); ``cut_after`` requests later it goes away."""

    def __init__(self, fake, host="127.0.0.8", port=15021):
        import asyncio
        import socket
        import time

        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import DataType, SimData, SimDevice

        self.host, self.port, self.n = host, port, 0
        self.cut_after = None

        async def action(function_code, start_address, address, count, current_registers, set_values):
            self.n += 1
            if self.cut_after is not None and self.n > self.cut_after:
                asyncio.get_running_loop().create_task(self.server.shutdown())  # the amplifier is unplugged
            raw = int(round(np.linalg.norm(fake.state()["tcp_force"][:3]) / 0.01))
            current_registers[0], current_registers[1] = raw >> 16, raw & 0xFFFF
            return None

        device = SimDevice(id=1, simdata=[SimData(0, count=8, values=0, datatype=DataType.REGISTERS)], action=action)
        self.loop = asyncio.new_event_loop()

        async def main():
            self.server = ModbusTcpServer(device, address=(host, port))
            await self.server.serve_forever()

        self.thread = threading.Thread(target=lambda: self.loop.run_until_complete(main()), daemon=True)
        self.thread.start()
        end = time.monotonic() + 5
        while time.monotonic() < end:
            try:
                socket.create_connection((host, port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)

    def stop(self):
        import asyncio

        if self.thread.is_alive():
            try:
                asyncio.run_coroutine_threadsafe(self.server.shutdown(), self.loop).result(5)
            except Exception:  # noqa: BLE001 - already shut down
                pass
        self.thread.join(5)


def test_a_modbus_load_cell_gone_during_the_loaded_read_stops_with_one_line_and_resume_finishes(rigdir, fake, ur5):
    cell = PullCell(fake)
    meter = (f'[hardware.force_meter]\ndriver = "modbus-loadcell"\nhost = "{cell.host}"\nport = {cell.port}\nunit_id = 1\n'
             'register = 0\nscale = 0.01\nforce_sd = 0.5\nn_samples = 3\ntimeout_s = 0.5\n')
    try:
        with device(fake) as dev:
            cfg, store = make_config(rigdir, fake, dev.port, seed=5)
            rig = (rigdir / "rig.toml").read_text()
            i, j = rig.index("[hardware.force_meter]"), rig.index("[hardware.sensor]")
            (rigdir / "rig.toml").write_text(rig[:i] + meter + rig[j:])
            cell.cut_after = 3 + 3 + 3  # zero and read of experiment 0, the zero of experiment 1: cut during its read
            with pytest.raises(HardwareError) as info:
                hardware.run_campaign(cfg, armed=True, confirm=lambda m: True, out=lambda s: None, progress=False,
                                      max_experiments=3)
            assert "\n" not in str(info.value) and f"Modbus amplifier at {cell.host}:{cell.port}" in str(info.value)
            with CampaignStore(store, create=False) as st:
                exps, reads = st.experiments(), st.readings()
            assert list(exps.status) == ["measured", "planned"] and set(reads.experiment) == {0}
            f = exps.measured_wrench.iloc[0]
            assert abs(-f[2] / PULL_N - (1 + BIAS)) < 1e-3  # the cell read the plant's true pull (0.96 x nominal)
            assert exps.measured_wrench.iloc[1] is None
            cell.stop()
            cell = PullCell(fake)  # plugged in again
            res = hardware.resume_campaign(store, armed=True, confirm=lambda m: True, out=lambda s: None, progress=False)
        assert res.n_experiments == 3
        with CampaignStore(store, create=False) as st:
            exps = st.experiments()
        assert list(exps.status) == ["measured", "failed", "measured", "measured"]
    finally:
        cell.stop()
