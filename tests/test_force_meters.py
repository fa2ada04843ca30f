"""The force meters of [hardware.force_meter], each against a faithful fake on 127.0.0.0/8.

- ur-wrist-ft: the real ur_rtde client (URRobot) against the fake UR controller, whose
  FkPlant streams a known wrench plus seeded Gaussian noise (ft_noise) offset by the
  zeroFtSensor it receives through ur_rtde's control script;
- ati-netft: our RDT client against stiffbayes.testing.fake_netft (the Net F/T's UDP
  packet layout); silence and garbage;
- modbus-loadcell: pymodbus's client against pymodbus's own server (TCP), and over a
  pty pair (RTU framer); server gone.

Oracles: the plant's / server's true wrench (a mean of n noisy samples within 5 σ/√n),
the controller's command log (zeroFtSensor sent), the packet counts, the wrench of a
pull of the measured magnitude along its nominal line (wrench_base), one-line errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.testing.fake_ur import FakeURController

TRUE_WRENCH = np.array([3.0, -12.0, -30.0, 1.5, -0.6, 0.25])
SF, SM = 3.5, 0.2


# ============================================================== ur-wrist-ft
@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    log = tmp_path_factory.mktemp("fake_ur_ft") / "commands.jsonl"
    with FakeURController(log_path=log, control_hz=125.0, plant_kwargs={"wrench": [0.0] * 6}, ft_noise=(SF, SM),
                          ft_seed=3) as f:
        yield f


@pytest.fixture(scope="module")
def robot(fake):
    from stiffbayes.hardware.ur import URRobot

    r = URRobot(fake.host, command_timeout=2.0, connect_timeout=2.0, reconnect_attempts=2, backoff=0.1,
                operator=lambda m: None)
    yield r
    r.close()


def test_ur_wrist_ft_zeroes_unloaded_then_averages_fresh_packages(fake, robot):
    from stiffbayes.hardware.ur_ft import URWristFT

    base = np.array([0.5, 0.2, -4.0, 0.1, 0.0, 0.05])  # what the sensor reads unloaded (tool, bias): zeroed away
    fake.plant_call("set_wrench", base.tolist())
    meter = URWristFT.from_config({"n_samples": 50}, where="rig [hardware.force_meter]", robot=robot)
    n_log = len(fake.read_log())
    meter.zero()
    assert [r for r in fake.read_log()[n_log:] if r["kind"] == "command" and r["name"] == "zeroFtSensor"]
    fake.plant_call("set_wrench", (base + TRUE_WRENCH).tolist())  # the load goes on
    w, sd = meter.read()
    se = np.array([SF] * 3 + [SM] * 3) / np.sqrt(50)
    assert np.all(np.abs(w - TRUE_WRENCH) < 5 * se), (w, TRUE_WRENCH)
    assert np.any(np.abs(w - TRUE_WRENCH) > 0.05 * se)  # noisy: a mean of noisy packages, not the truth itself
    np.testing.assert_allclose(sd, np.sqrt(np.array([SF] * 3 + [SM] * 3) ** 2 + se**2), rtol=0.05)  # precision + sem


def test_ur_wrist_ft_refuses_a_stalled_stream_and_bad_keys(fake, robot):
    from stiffbayes.hardware.ur_ft import URWristFT

    with pytest.raises(ConfigurationError, match=r"unknown key 'samples'"):
        URWristFT.from_config({"samples": 5}, where="rig [hardware.force_meter]", robot=robot)
    with pytest.raises(ConfigurationError, match="robot = 'ur'"):
        URWristFT.from_config({}, where="rig [hardware.force_meter]", robot=None)
    assert URWristFT.from_config({"force_sd": 5.0}, where="w", open=False)["force_sd"] == 5.0
    meter = URWristFT.from_config({"n_samples": 5, "timeout_s": 0.5}, where="rig [hardware.force_meter]", robot=robot)
    with pytest.raises(HardwareError, match="read before zero"):
        meter.read()
    meter.zero()
    fake.stale("freeze")
    try:
        with pytest.raises(HardwareError) as info:
            meter.read()
        assert "\n" not in str(info.value) and any(w in str(info.value) for w in ("stale", "stalled", "not streaming"))
    finally:
        fake.resume_stream()
        fake.reset()


# ============================================================== modbus-loadcell
class ModbusServer:
    """pymodbus's own TCP server on 127.0.0.x, in a thread: one device (id 3) whose registers an
    ``action`` (pymodbus's SimDevice hook) fills on every request from ``holding`` / ``input``."""

    def __init__(self, host="127.0.0.7", port=15020, scale=0.01):
        import asyncio
        import socket
        import threading
        import time

        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import DataType, SimData, SimDevice

        self.host, self.port, self.scale = host, port, scale
        self.holding: dict[int, int] = {}
        self.input: dict[int, int] = {}
        self.n_requests = 0

        async def action(function_code, start_address, address, count, current_registers, set_values):
            self.n_requests += 1
            regs = {3: self.holding, 4: self.input}.get(function_code, {})
            for a, v in regs.items():
                if 0 <= a - start_address < len(current_registers):
                    current_registers[a - start_address] = v
            return None

        device = SimDevice(id=3, simdata=[SimData(0, count=64, values=0, datatype=DataType.REGISTERS)], action=action)
        self.loop = asyncio.new_event_loop()

        async def main():
            self.server = ModbusTcpServer(device, address=(host, port))  # built on its loop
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

    def set(self, newtons: float, register: int = 4, *, table="holding", word_order="big"):
        """The amplifier's value: int32 counts of ``scale`` N in two registers."""
        raw = int(round(newtons / self.scale)) & 0xFFFFFFFF
        hi, lo = raw >> 16, raw & 0xFFFF
        regs = getattr(self, table)
        regs[register], regs[register + 1] = (hi, lo) if word_order == "big" else (lo, hi)

    def stop(self):
        import asyncio

        asyncio.run_coroutine_threadsafe(self.server.shutdown(), self.loop).result(5)
        self.thread.join(5)


def _modbus_table(srv, **kw):
    t = {"transport": "tcp", "host": srv.host, "port": srv.port, "unit_id": 3, "register": 4, "data_type": "int32",
         "scale": srv.scale, "force_sd": 0.2, "n_samples": 4, "timeout_s": 0.5}
    t.update(kw)
    return t


def test_modbus_loadcell_against_pymodbus_server_gives_the_pull_on_its_nominal_line():
    from stiffbayes.hardware.modbus_cell import ModbusLoadCell
    from stiffbayes.mechanics.loads import ForcePull, wrench_base
    import stiffbayes

    ur5 = stiffbayes.load_robot("ur5")
    q = np.array([0.1, -1.4, 1.5, -1.6, -1.5, 0.2])
    pull = ForcePull(40.0, np.array([0.6, 0.0, -0.8]), np.array([0.5, 0.0, 0.0]))
    w0 = np.asarray(wrench_base(ur5, pull, q))
    srv = ModbusServer()
    try:
        cell = ModbusLoadCell.from_config(_modbus_table(srv), where="rig [hardware.force_meter]")
        srv.set(1.25)  # the cable's pretension, tared away
        cell.zero()
        srv.set(1.25 + 38.4)  # 4 % lost over the pulley
        w, sd = cell.read(nominal_wrench=w0)
        np.testing.assert_allclose(w, w0 * 38.4 / 40.0, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(sd, np.abs(w0) * 0.2 / 40.0, rtol=1e-9)
        # little word order and an input register read the same physical value
        srv.set(38.4, table="input", word_order="little")  # the same physical value, low word first
        cell2 = ModbusLoadCell.from_config(_modbus_table(srv, register_type="input", word_order="little"), where="w")
        cell2._zero = 0.0
        np.testing.assert_allclose(cell2.read(nominal_wrench=w0)[0], w0 * 38.4 / 40.0, rtol=1e-9)
        cell2.close()
        with pytest.raises(HardwareError, match="refused reading holding register 4 of unit 9"):
            _read_zeroed(_modbus_table(srv, unit_id=9), w0)
    finally:
        srv.stop()
    # the server is gone: one line naming it, nothing returned
    with pytest.raises(HardwareError) as info:
        cell.read(nominal_wrench=w0)
    assert "\n" not in str(info.value) and f"{srv.host}:{srv.port}" in str(info.value)
    cell.close()
    with pytest.raises(HardwareError, match="cannot connect to the Modbus load-cell amplifier"):
        ModbusLoadCell.from_config(_modbus_table(srv), where="w")
    with pytest.raises(ConfigurationError, match="missing key 'force_sd'"):
        ModbusLoadCell.from_config({"host": "127.0.0.7"}, where="w", open=False)
    with pytest.raises(ConfigurationError, match="key 'data_type'"):
        ModbusLoadCell.from_config({"host": "127.0.0.7", "force_sd": 1.0, "data_type": "int8"}, where="w", open=False)


def _read_zeroed(table, w0):
    from stiffbayes.hardware.modbus_cell import ModbusLoadCell

    cell = ModbusLoadCell.from_config(table, where="w")
    try:
        cell.zero()
        return cell.read(nominal_wrench=w0)
    finally:
        cell.close()


# ============================================================== ati-netft
def _netft_table(box, **kw):
    t = {"host": box.host, "port": box.port, "n_samples": 40, "timeout_s": 0.3, "force_sd": 0.1, "moment_sd": 0.005}
    t.update(kw)
    return t


def test_netft_rdt_client_rotates_and_transports_the_sensor_wrench():
    from stiffbayes.hardware.netft import NetFT
    from stiffbayes.kinematics.transforms import rot_z

    r = np.asarray(rot_z(np.pi / 2))  # the sensor's axes in the base frame
    off = [0.0, 0.0, 0.12]  # the TCP 12 cm along the sensor's z
    ws = np.array([2.0, -1.0, -20.0, 0.3, 0.1, -0.05])
    with FakeNetFTBox(sigma_force=0.05, sigma_moment=0.002, seed=2) as box:
        meter = NetFT.from_config(_netft_table(box, rotation=r.tolist(), tcp_offset=off), where="rig [hardware.force_meter]")
        box.set([0.4, 0.1, -1.0, 0.01, 0.0, 0.0])  # the unloaded reading (tare)
        meter.zero()
        box.set(np.array([0.4, 0.1, -1.0, 0.01, 0.0, 0.0]) + ws)
        w, sd = meter.read()
        expect = np.concatenate([r @ ws[:3], r @ (ws[3:] - np.cross(off, ws[:3]))])
        se = np.array([0.05] * 3 + [0.002 + 0.12 * 0.05] * 3) * np.sqrt(2.0 / 40)
        assert np.all(np.abs(w - expect) < 5 * se + 1e-6), (w, expect)
        assert np.all(sd[:3] >= 0.1) and np.all(sd[3:] >= 0.005) and np.all(sd < [0.2] * 3 + [0.05] * 3)
        assert box.n_requests >= 2  # a start request per reading (the stop may still be in flight)
        # faults: one line each, naming the box
        for mode, message in (("silence", "then nothing for"), ("garbage", "malformed RDT record"),
                              ("status", "reports status 0x8001"), ("replay", "went back")):
            box.fault(mode)
            with pytest.raises(HardwareError, match=message) as info:
                meter.read()
            assert "\n" not in str(info.value) and box.host in str(info.value)
            box.fault("normal")
        meter.close()
    with pytest.raises(ConfigurationError, match="key 'rotation' must be a 3x3 rotation"):
        NetFT.from_config({"host": "127.0.0.9", "force_sd": 1, "moment_sd": 1, "rotation": [[1, 0, 0], [0, 2, 0], [0, 0, 1]]},
                          where="w", open=False)
    with pytest.raises(ConfigurationError, match="frame = 'tool' needs the robot"):
        NetFT.from_config({"host": "127.0.0.9", "force_sd": 1, "moment_sd": 1, "frame": "tool"}, where="w")


def FakeNetFTBox(**kw):
    from stiffbayes.testing.fake_netft import FakeNetFT

    return FakeNetFT("127.0.0.9", 49152, **kw)


# ============================================================== configuration and wiring
_RIG = """
name = "cfg"
robot = "ur5"
[sensors.wire]
type = "wire_potentiometer"
anchor = [0.9, 0.0, 0.3]
offset = [0.5, 0.0, 0.0]
sigma = 2e-6
[loads.pull]
type = "force_pull"
force = 40.0
direction = [0.0, 0.0, -1.0]
offset = [0.5, 0.0, 0.0]
[hardware]
robot = "ur"
host = "127.0.0.3"
load_handler = "automatic"
[hardware.force_rig]
driver = "fake-ur-force-rig"
host = "127.0.0.3"
[hardware.sensor]
port = "/dev/null"
length_m = 1.524
supply_volts = 10.0
"""


def _rig(extra: str):
    import tomllib

    from stiffbayes.campaign.rig import rig_from_dict

    return rig_from_dict(tomllib.loads(_RIG + extra), where="rig.toml")


def test_force_meter_table_is_validated_and_its_driver_checked_before_anything_opens():
    from stiffbayes.campaign.backends import check_rig_drivers
    from stiffbayes.campaign.config import CampaignConfig
    from stiffbayes.campaign.measured_load import check_force_meter
    from stiffbayes.hardware.config import HardwareConfig
    from stiffbayes.hardware.drivers import driver_names, list_drivers

    assert {"ur-wrist-ft", "ati-netft", "modbus-loadcell"} <= set(list_drivers())
    hw = HardwareConfig.from_rig(_rig('[hardware.force_meter]\ndriver = "ati-netft"\nhost = "127.0.0.9"\nforce_sd = 0.1\n'
                                      'moment_sd = 0.01\n'))
    assert hw.force_meter["driver"] == "ati-netft"
    assert ("[hardware.force_meter]", "ati-netft") in driver_names({"force_meter": hw.force_meter})
    check_force_meter(hw)  # its keys: fine
    with pytest.raises(ConfigurationError, match=r"\[hardware.force_meter\]: missing key 'driver'"):
        HardwareConfig.from_rig(_rig('[hardware.force_meter]\nhost = "127.0.0.9"\n'))
    bad = HardwareConfig.from_rig(_rig('[hardware.force_meter]\ndriver = "ati-netft"\nhost = "127.0.0.9"\nforce_sd = 0.1\n'))
    with pytest.raises(ConfigurationError, match="missing key 'moment_sd'"):
        check_force_meter(bad)
    rig = _rig('[hardware.force_meter]\ndriver = "no-such-meter"\n')
    with pytest.raises(ConfigurationError, match="driver 'no-such-meter' is not an installed driver"):
        check_rig_drivers(CampaignConfig(rig=rig), HardwareConfig.from_rig(rig))
    raw = _rig('[hardware.force_meter]\ndriver = "os:system"\n')
    with pytest.raises(ConfigurationError, match="names code to import"):
        check_rig_drivers(CampaignConfig(rig=raw), HardwareConfig.from_rig(raw))


def test_simulation_force_meter_measures_the_simulators_true_load():
    from stiffbayes.campaign.backends import make_backends
    from stiffbayes.campaign.config import demo_config, simulation_from_dict
    from stiffbayes.campaign.routes import home_pose
    import dataclasses

    cfg = demo_config()
    sim = simulation_from_dict({**cfg.simulation, "force_meter": {"sigma_force": 0.5, "sigma_moment": 0.02}, "pull_bias": -0.05},
                               cfg.rig.robot, "[simulation]")
    with pytest.raises(ConfigurationError, match="unknown key 'force_meter.sigma'"):
        simulation_from_dict({"force_meter": {"sigma": 1.0}}, cfg.rig.robot, "[simulation]")
    cfg = dataclasses.replace(cfg, simulation=sim)
    b = make_backends(cfg, home_pose(cfg.rig.robot, cfg.rig.envelope, cfg.settings.home))
    try:
        from stiffbayes.hardware.sim import SimulatedForceMeter

        assert isinstance(b.force_meter, SimulatedForceMeter)
        pull = next(l for l in cfg.rig.loads if type(l).__name__ == "ForcePull")
        b.force_meter.zero()
        b.robot.apply_load(pull)
        w, sd = b.force_meter.read()
        true = b.robot.tcp_wrench()
        assert np.all(np.abs(w - true) < 5 * sd) and np.linalg.norm(true[:3]) == pytest.approx(0.95 * float(pull.force), rel=1e-9)
        np.testing.assert_allclose(sd, [0.5] * 3 + [0.02] * 3)
    finally:
        b.close()


def test_modbus_loadcell_over_rtu_on_a_pty_pair():
    """The RTU framer over a serial line: pymodbus's serial server and client on two ptys bridged by a thread."""
    import asyncio
    import os
    import select
    import threading
    import time

    from pymodbus.server import ModbusSerialServer
    from pymodbus.simulator import DataType, SimData, SimDevice

    from stiffbayes.hardware.modbus_cell import ModbusLoadCell

    (ma, sa), (mb, sb) = os.openpty(), os.openpty()
    import tty

    for fd in (sa, sb):
        tty.setraw(fd)
    stop = threading.Event()

    def bridge():  # the RS-485 line between the two ends
        while not stop.is_set():
            r, _, _ = select.select([ma, mb], [], [], 0.05)
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                os.write(mb if fd == ma else ma, data)

    threading.Thread(target=bridge, daemon=True).start()
    value = {"raw": 0}

    async def action(function_code, start_address, address, count, current_registers, set_values):
        raw = value["raw"] & 0xFFFFFFFF
        current_registers[0], current_registers[1] = raw >> 16, raw & 0xFFFF
        return None

    device = SimDevice(id=1, simdata=[SimData(0, count=8, values=0, datatype=DataType.REGISTERS)], action=action)
    loop = asyncio.new_event_loop()
    box = {}

    async def main():
        box["server"] = ModbusSerialServer(device, port=os.ttyname(sb), baudrate=115200)
        await box["server"].serve_forever()

    th = threading.Thread(target=lambda: loop.run_until_complete(main()), daemon=True)
    th.start()
    time.sleep(0.3)
    try:
        cell = ModbusLoadCell.from_config({"transport": "rtu", "serial_port": os.ttyname(sa), "baudrate": 115200, "unit_id": 1,
                                           "register": 0, "scale": 0.001, "force_sd": 0.05, "n_samples": 3, "timeout_s": 0.5},
                                          where="rig [hardware.force_meter]")
        value["raw"] = 500  # 0.5 N of pretension
        cell.zero()
        value["raw"] = 500 + 25_000  # 25 N
        w0 = np.array([0.0, 0.0, -30.0, 0.0, 15.0, 0.0])  # nominal 30 N down, 0.5 m out
        w, sd = cell.read(nominal_wrench=w0)
        np.testing.assert_allclose(w, w0 * 25.0 / 30.0, rtol=1e-12)
        np.testing.assert_allclose(sd, np.abs(w0) * 0.05 / 30.0, rtol=1e-12)
        cell.close()
    finally:
        if "server" in box:
            asyncio.run_coroutine_threadsafe(box["server"].shutdown(), loop).result(5)
        stop.set()
        th.join(5)
        for fd in (ma, sa, mb, sb):
            os.close(fd)
