"""The wire-potentiometer rig that the hardware tests run against the fake UR controller.

One UR5, the thesis's LX-PA-style wire potentiometer (anchor and hook below), the
thesis's 1.904 kg mass on the 0.5 m cantilever and a test safety envelope; each test
appends the ``[hardware]`` tables it needs (host, serial port, load handler, driver).
"""

ANCHOR = [0.9, 0.0, 0.3]  # m, base frame: the wire's anchor
OFFSET = [0.5, 0.0, 0.0]  # m, tool frame: the hook (and the mass) at the cantilever's end
MASS = 1.904  # kg
L_WIRE, V_SUPPLY = 1.524, 10.0  # m stroke, V supply of the potentiometer (seed 000 eq. 112)


def wire_rig_head(name: str) -> str:
    """The rig TOML up to its ``[hardware]`` tables (robot, the wire sensor, the mass, the envelope)."""
    return f"""
name = "{name}"
robot = "ur5"
[sensors.wire]
type = "wire_potentiometer"
anchor = {ANCHOR}
offset = {OFFSET}
sigma = 2e-6
[loads.mass_1904g]
type = "hanging_mass"
mass = {MASS}
offset = {OFFSET}
[safety]
box_lo = [-1.0, -1.0, 0.0]
box_hi = [1.0, 1.0, 1.1]
sigma_min = 0.05
"""


def campaign_toml(store: str, seed: int, max_experiments: int = 10) -> str:
    """The short random campaign every hardware campaign test runs (target ±30 %, Laplace)."""
    return f"""
store = "{store}"
rig = "rig.toml"
[campaign]
strategy = "random"
target = 0.3
max_experiments = {max_experiments}
seed = {seed}
n_candidates = 256
n_draws = 16
laplace_draws = 1000
final_method = "laplace"
refine = false
settle_timeout_s = 10.0
"""


def sim_controller(tmp_path_factory, name: str, k_true, warm=None, plant_kwargs=None, **kwargs):
    """A fake UR controller whose plant is the simulator at ``k_true``, for a module fixture.

    Starts it in a thread while ``warm(folder)`` (if given: a dry run of the test's own
    campaign) compiles the campaign in this process, then yields the started controller
    and stops it. The plant's extra keyword arguments (``plant_kwargs``, e.g. effects) and
    the controller's (``kwargs``, e.g. ``ft_noise``) are passed through.
    """
    import threading

    from stiffbayes.testing.fake_ur import FakeURController

    log = tmp_path_factory.mktemp(name) / "commands.jsonl"
    f = FakeURController(log_path=log, plant="stiffbayes.testing.fake_ur:SimPlant",
                         plant_kwargs={"k_true": [float(k) for k in k_true], "seed": 0, **(plant_kwargs or {})}, control_hz=125.0,
                         plant_hz=5.0, time_scale=25.0, finish_delay_s=0.05, start_timeout=240.0, **kwargs)
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault("f", f.start()), daemon=True)
    th.start()  # the plant compiles in its own process while this one compiles the campaign
    if warm is not None:
        warm(tmp_path_factory.mktemp("warm"))
    th.join(300)
    assert "f" in box, "fake controller did not start"
    yield f
    f.stop()
