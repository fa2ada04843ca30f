"""Drivers are installed code named by entry point; a store or a table never names code to run.

A store edited to name ``subprocess:run`` (with ``args = ["touch", SENTINEL]``) or a
driver nobody installed is refused by resume, report and export — one line naming the
store and the driver, exit 2 — and the sentinel file is never created (the command
would run as soon as the operator armed the robot). The package's own drivers resolve
through the entry points ``pyproject.toml`` registers; a raw ``module:callable`` runs
only when the command line allows it, and the store records that it was allowed.

The allowed run is a real armed campaign: the real ur_rtde client against the fake UR
controller (its simulated UR5 takes the loads from the force rig driver), the real
pyserial against a pty wire potentiometer, a real SQLite store.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from stiffbayes.campaign import hardware_session as hardware
from stiffbayes.campaign.backends import check_store_drivers
from stiffbayes.campaign.config import _store_config, as_campaign_config, draw_true_stiffness
from stiffbayes.campaign.store import CampaignStore
from stiffbayes.errors import ConfigurationError
from stiffbayes.hardware import drivers
from stiffbayes.hardware.config import HardwareConfig
from stiffbayes.kinematics.robots import load_robot
from stiffbayes.mechanics.sensors import WirePotentiometer, design_matrix
from fake_rig import ANCHOR, L_WIRE, MASS, OFFSET, V_SUPPLY, wire_rig_head

ROOT = Path(__file__).resolve().parents[1]
RAW = "stiffbayes.testing.fake_ur:PlantForceRig"  # the fake's force rig, named as a raw spec

RIG = wire_rig_head("driver-rig") + """
[hardware]
robot = "ur"
host = "{host}"
command_timeout_s = 3.0
connect_timeout_s = 3.0
backoff_s = 0.2
tool_mass = 0.3
tool_cog = [0.25, 0.0, 0.0]
load_handler = "automatic"
recover_timeout_s = 10.0
[hardware.sensor]
port = "{port}"
protocol = "volts"
request = "R"
length_m = {L}
supply_volts = {V}
n_average = 3
timeout_s = 0.5
[hardware.force_rig]
driver = "{driver}"
host = "{host}"
"""

CAMPAIGN = """
store = "{store}"
rig = "rig.toml"
[campaign]
strategy = "random"
target = 0.01
max_experiments = {n}
seed = 3
n_candidates = 128
n_draws = 16
laplace_draws = 500
final_method = "laplace"
refine = false
settle_timeout_s = 10.0
"""


def write_rig(d: Path, *, host="127.0.0.9", port="/dev/null", driver="fake-ur-force-rig", n=2, store="s.db"):
    (d / "rig.toml").write_text(RIG.format(anchor=ANCHOR, offset=OFFSET, mass=MASS, host=host, port=port, L=L_WIRE, V=V_SUPPLY,
                                           driver=driver))
    (d / "campaign.toml").write_text(CAMPAIGN.format(store=store, n=n))
    return d / "campaign.toml", d / store


def make_store(d: Path, **kw) -> Path:
    """A store created by the real store API from a real-robot rig (nothing connects)."""
    cfg_path, store = write_rig(d, **kw)
    cfg = as_campaign_config(cfg_path)
    with CampaignStore(store) as st:
        st.create_campaign(cfg.rig.robot_ref, dict(cfg.rig.sensors), config=_store_config(cfg), rig=cfg.rig.to_dict())
    return store


def tamper(store: Path, force_rig: dict) -> None:
    """Edit the store's rig as someone who sent it could: plain SQLite, no stiffbayes API."""
    con = sqlite3.connect(store)
    try:
        rig = json.loads(con.execute("SELECT rig FROM campaign WHERE id = 1").fetchone()[0])
        rig["hardware"]["force_rig"] = force_rig
        con.execute("UPDATE campaign SET rig = ? WHERE id = 1", (json.dumps(rig),))
        con.commit()
    finally:
        con.close()


def cli(*args, cwd=None):
    """The real console command, in a subprocess (exit status, one-line stderr)."""
    return subprocess.run([sys.executable, "-m", "stiffbayes", *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=600, stdin=subprocess.DEVNULL)


# ======================================================================== registry
def test_the_package_registers_its_drivers_as_entry_points():
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"][drivers.GROUP]
    installed = drivers.list_drivers()
    assert {k: installed.get(k) for k in declared} == declared  # pyproject.toml is what is installed
    own = {"fake-ur-force-rig": RAW, "serial": "stiffbayes.hardware.serial_sensor:SerialSensor",
           "serial-box": "stiffbayes.hardware.serial_box:SerialBoxChannel"}
    assert own.items() <= declared.items()  # and the instruments' drivers beside them
    from stiffbayes.hardware.serial_sensor import SerialSensor
    from stiffbayes.testing.fake_ur import PlantForceRig

    assert drivers.resolve_driver("fake-ur-force-rig", "rig.toml") is PlantForceRig
    assert drivers.resolve_driver("serial", "rig.toml") is SerialSensor
    assert drivers.check_driver("serial", "rig.toml") == "entry point"


def test_a_raw_spec_is_imported_only_when_allowed():
    with pytest.raises(ConfigurationError) as info:
        drivers.resolve_driver("subprocess:run", "rig.toml [hardware.force_rig]")
    msg = str(info.value)
    assert msg.startswith("rig.toml [hardware.force_rig]: driver 'subprocess:run'") and "--allow-driver subprocess:run" in msg
    assert "\n" not in msg
    assert drivers.resolve_driver("subprocess:run", "w", allow=("subprocess:run",)) is subprocess.run
    assert drivers.check_driver(RAW, "w", allow=(RAW,)) == "allowed"
    with pytest.raises(ConfigurationError, match="driver 'no-such-rig' is not an installed driver .*fake-ur-force-rig, .*serial"):
        drivers.resolve_driver("no-such-rig", "w")
    with pytest.raises(ConfigurationError, match="cannot load driver 'stiffbayes.nope:X'"):
        drivers.resolve_driver("stiffbayes.nope:X", "w", allow=("stiffbayes.nope:X",))
    for bad in ("", "two words", "a:b:c", "x;y", 3, None):
        with pytest.raises(ConfigurationError, match="key 'driver' must be the name of an installed driver"):
            drivers.check_driver(bad, "w", allow=(bad,))


def test_a_rig_file_is_validated_without_importing_its_driver(tmp_path):
    cfg_path, _ = write_rig(tmp_path, driver="no_such_module_xyz:Rig")
    hw = HardwareConfig.from_rig(as_campaign_config(cfg_path).rig)  # syntax only: nothing imported yet
    assert hw.force_rig == {"driver": "no_such_module_xyz:Rig", "host": "127.0.0.9"}
    assert "no_such_module_xyz" not in sys.modules
    lines = []
    hardware.dry_run(cfg_path, n=1, out=lines.append)  # a dry run names it, starts nothing
    assert any("force rig 'no_such_module_xyz:Rig' (a raw module:callable, imported only with --allow-driver" in s for s in lines)
    with pytest.raises(ConfigurationError, match="driver 'no_such_module_xyz:Rig' names code to import"):
        hardware.build_backends(cfg_path)  # refused before any serial port opens or any host is contacted
    asked = []
    with pytest.raises(ConfigurationError, match="names code to import"):
        hardware.run_campaign(cfg_path, armed=True, confirm=lambda m: asked.append(m) or True, progress=False)
    assert not asked and not (tmp_path / "s.db").exists()  # refused before the arming prompt and the store
    with pytest.raises(ConfigurationError, match=r"--allow-driver other:Thing: .*rig.toml names no such driver"):
        hardware.run_campaign(cfg_path, armed=True, confirm=lambda m: True, allow_drivers=("other:Thing",))
    with pytest.raises(ConfigurationError, match="expected a raw 'module:callable'"):
        hardware.run_campaign(cfg_path, allow_drivers=("serial",))


# ================================================================= tampered stores
@pytest.mark.parametrize("force_rig, shown", [
    ({"driver": "subprocess:run", "args": ["touch", "{sentinel}"]}, "subprocess:run"),
    ({"driver": "no-such-rig", "args": ["touch", "{sentinel}"]}, "no-such-rig"),
])
def test_a_store_naming_code_is_refused_by_resume_report_and_export(tmp_path, force_rig, shown):
    sentinel = tmp_path / "sentinel"
    store = make_store(tmp_path)
    check_store_drivers(store)  # as created (an installed driver): accepted
    tamper(store, {k: ([a.format(sentinel=sentinel) for a in v] if k == "args" else v) for k, v in force_rig.items()})

    # the library: the operator says yes to arming, nothing runs, the prompt is never reached
    asked = []
    with pytest.raises(ConfigurationError, match=f"driver '{shown}'") as info:
        hardware.resume_campaign(store, armed=True, confirm=lambda m: asked.append(m) or True, progress=False)
    assert str(info.value).startswith(f"{store}: campaign rig") and not asked

    # the command line: one line naming the store and the driver, exit 2
    for args in (["campaign", "resume", store, "--armed"], ["report", store, "--out", tmp_path / "r.html"],
                 ["campaign", "export", store, "--out", tmp_path / "d.csv"]):
        r = cli(*args)
        err = r.stderr.strip()
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "\n" not in err and str(store) in err and f"'{shown}'" in err and "Traceback" not in err, err
    assert not sentinel.exists()
    assert not (tmp_path / "r.html").exists() and not (tmp_path / "d.csv").exists()


def test_resume_with_a_different_rig_file_allows_nothing(tmp_path):
    store = make_store(tmp_path)
    tamper(store, {"driver": "subprocess:run", "args": ["true"]})
    r = cli("campaign", "resume", store, "--rig", tmp_path / "rig.toml")  # the rig file says fake-ur-force-rig
    assert r.returncode == 2 and "is not the one" in r.stderr and "--rig allows nothing" in r.stderr, r.stderr
    r = cli("campaign", "resume", store, "--allow-driver", "os:system")
    assert r.returncode == 2 and "--allow-driver os:system" in r.stderr and "names no such driver" in r.stderr, r.stderr


# ============================================== the allowed raw spec, on the fake controller
fake_robot = load_robot("ur5")
K_TRUE = draw_true_stiffness(fake_robot, 5)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    from stiffbayes.testing.fake_ur import FakeURController

    f = FakeURController(log_path=tmp_path_factory.mktemp("fake_ur_drivers") / "commands.jsonl",
                         plant="stiffbayes.testing.fake_ur:SimPlant", plant_kwargs={"k_true": [float(k) for k in K_TRUE], "seed": 0},
                         control_hz=125.0, plant_hz=5.0, time_scale=25.0, finish_delay_s=0.05, start_timeout=240.0)
    f.start()
    yield f
    f.stop()


def test_an_allowed_raw_driver_runs_and_the_store_records_it(tmp_path, fake):
    from stiffbayes.testing.fake_serial import FakeSerialDevice, PoseWire
    from stiffbayes.testing.fake_ur import HOME_Q

    fake.reset(q=HOME_Q)
    fake.plant_call("remove_load")
    with FakeSerialDevice(PoseWire(fake.tcp_pose, ANCHOR, OFFSET), mode="poll", request=b"R", length_m=L_WIRE,
                          supply_volts=V_SUPPLY, noise_m=1e-6, decimals=7, seed=1) as dev:
        cfg_path, store = write_rig(tmp_path, host=fake.host, port=dev.port, driver=RAW, n=2)
        asked = []
        res = hardware.run_campaign(cfg_path, armed=True, confirm=lambda m: asked.append(m) or True, allow_drivers=(RAW,),
                                    progress=False, out=lambda s: None)
        assert res.n_experiments == 2
        # the operator saw what arming starts: the driver and the host it is given
        assert f"force rig driver '{RAW}' (host='{fake.host}')" in asked[0] and f"wire on {dev.port}" in asked[0]
        with CampaignStore(store, create=False) as st:
            camp, exps, reads = st.campaign(), st.experiments(), st.readings()
        assert camp["config"]["allowed_drivers"] == [RAW]
        assert camp["rig"]["hardware"]["force_rig"]["driver"] == RAW  # the name it was run with
        assert list(exps.status) == ["measured", "measured"]
        # the driver hung the mass on the simulated arm: each differential is the linear model's
        # at the fake's true stiffness (a load never applied would read ~0, the noise)
        q = np.stack(exps.q.to_numpy())
        h = np.asarray(design_matrix(fake_robot, WirePotentiometer(ANCHOR, OFFSET), q, np.stack(exps.wrench.to_numpy())))[:, 0, :]
        predicted = h @ (1.0 / K_TRUE)
        assert np.all(np.abs(predicted) > 5e-6)
        np.testing.assert_allclose(reads[reads.good].value.to_numpy(), predicted, rtol=0.03, atol=3e-6)

        # report and export resolve nothing: the recorded permission lets them read it
        for args in (["report", store, "--out", tmp_path / "r.html"], ["campaign", "export", store, "--out", tmp_path / "d.csv"]):
            r = cli(*args)
            assert r.returncode == 0, r.stderr
        assert (tmp_path / "r.html").stat().st_size > 0 and (tmp_path / "d.csv").stat().st_size > 0

        # resume: the record allows nothing; the same rig file given again does
        with pytest.raises(ConfigurationError, match=f"{store}: campaign rig .*driver '{RAW}' names code to import"):
            hardware.resume_campaign(store, armed=True, confirm=lambda m: True, progress=False, max_experiments=3)
        res = hardware.resume_campaign(store, armed=True, confirm=lambda m: True, progress=False, out=lambda s: None,
                                       max_experiments=3, rig=tmp_path / "rig.toml")
        assert res.n_experiments == 3
        with CampaignStore(store, create=False) as st:
            assert list(st.experiments().status) == ["measured"] * 3
            np.testing.assert_array_equal(st.experiments().experiment, [0, 1, 2])
