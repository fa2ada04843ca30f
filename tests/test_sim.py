"""The simulated rig: hidden truth, exact physics, seeded noise of the stated size."""

import numpy as np
import pytest

import stiffbayes as sb
from stiffbayes.campaign.config import (
    campaign_config_from_dict,
    demo_config,
    simulation_from_dict,
)
from stiffbayes.hardware.sim import SimulatedRobot, SimulatedSensor
from stiffbayes.hardware.sim_effects import ARCMIN, realistic_effects
from stiffbayes.mechanics.elastostatics import (
    deflection_exact,
    deflection_linear,
    gravity_torques,
    joint_torques,
)
from stiffbayes.mechanics.joints import HarmonicDrive, hd_differential
from stiffbayes.mechanics.links import UR5_TUBES, link_tcp_displacement
from stiffbayes.mechanics.loads import THESIS_LOAD, ForcePull, HangingMass, wrench_base
from stiffbayes.mechanics.sensors import (
    JointEncoders,
    PointTracker,
    PoseTracker,
    WirePotentiometer,
    design_matrix,
    differential,
    reading,
)

K = np.array([1.0e5, 1.0e5, 5.0e4, 1.0e4, 1.0e4, 1.0e4])
Q = np.array([0.3, -1.2, 1.5, -0.5, 1.2, 0.4])


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


def test_truth_is_hidden_but_revealable(robot):
    sim = SimulatedRobot(robot, K, seed=1)
    public = {k: v for k, v in vars(sim).items() if not k.startswith("_")}
    assert not any(isinstance(v, np.ndarray) and np.array_equal(v, K) for v in public.values())
    assert "1e+05" not in repr(sim) and "100000" not in repr(sim)
    np.testing.assert_array_equal(sim.reveal_truth(), K)


def test_physics_is_the_exact_model(robot):
    sim = SimulatedRobot(robot, K, seed=0)
    sim.move_joints(Q)
    np.testing.assert_array_equal(sim.actual_q(), Q)  # motor side: what was commanded
    sag = np.asarray(deflection_exact(robot, Q, None, K))
    np.testing.assert_allclose(sim.tcp_pose(), np.asarray(sb.fk(robot, Q + sag)), atol=1e-14)
    np.testing.assert_allclose(sim.tcp_wrench(), 0.0)
    sim.apply_load(THESIS_LOAD)
    assert sim.current_load is THESIS_LOAD
    loaded = np.asarray(deflection_exact(robot, Q, THESIS_LOAD, K))
    np.testing.assert_allclose(sim.tcp_pose(), np.asarray(sb.fk(robot, Q + loaded)), atol=1e-14)
    np.testing.assert_allclose(sim.tcp_wrench(), np.asarray(wrench_base(robot, THESIS_LOAD, Q + loaded)), atol=1e-12)
    assert sim.is_steady()
    sim.remove_load()
    assert sim.current_load is None
    flat = SimulatedRobot(robot, K, gravity=False)
    flat.move_joints(Q)
    np.testing.assert_allclose(flat.tcp_pose(), np.asarray(sb.fk(robot, Q)), atol=1e-15)


def test_noise_free_measure_matches_the_linear_model(robot):
    sim = SimulatedRobot(robot, K, seed=0)
    tracker = PointTracker([0.0, 0.1, 0.1], sigma=0.0)
    enc = JointEncoders(6, sigma=0.0)
    load = ForcePull(30.0, [1.0, 0.0, -1.0], [0.0, 0.0, 0.05])
    (u_t, u_e), (l_t, l_e) = sim.measure(Q, load, [tracker, enc])
    assert sim.current_load is None
    w = np.asarray(wrench_base(robot, load, Q))
    linear = np.asarray(design_matrix(robot, tracker, Q, w)) @ (1.0 / K)
    np.testing.assert_allclose(l_t - u_t, linear, rtol=3e-2, atol=1e-3 * np.abs(linear).max())
    exact = np.asarray(deflection_exact(robot, Q, load, K)) - np.asarray(deflection_exact(robot, Q, None, K))
    np.testing.assert_allclose(l_e - u_e, exact, atol=1e-15)  # link-side encoders read δq itself
    np.testing.assert_allclose(exact, np.asarray(deflection_linear(robot, Q, w, K)), rtol=3e-2, atol=1e-3 * np.abs(exact).max())


@pytest.mark.parametrize("make", [lambda: PoseTracker([0.05, 0.0, 0.1], 1e-5), lambda: WirePotentiometer([-0.6, -0.4, -0.5], [0, 0, 0.1], 2e-5)])
def test_differential_noise_has_sd_sigma(robot, make):
    """sd of (loaded − unloaded) over N = 2000 pairs is σ within 6 % (≈ 4 standard errors)."""
    sensor = make()
    sim = SimulatedRobot(robot, K, seed=5)
    noisy = SimulatedSensor(sim, sensor, seed=42)
    exact = SimulatedSensor(sim, sensor, seed=0, sigma=0.0)
    sim.move_joints(Q)
    u = np.array([noisy.read() for _ in range(2000)])
    u0 = exact.read()
    sim.apply_load(THESIS_LOAD)
    l_ = np.array([noisy.read() for _ in range(2000)])
    truth = np.asarray(differential(sensor, u0, exact.read()))
    d = np.asarray(differential(sensor, u, l_))
    sigma = float(sensor.sigma)
    np.testing.assert_allclose(d.std(axis=0, ddof=1), sigma, rtol=0.06)
    assert np.all(np.abs(d.mean(axis=0) - truth) < 4 * sigma / np.sqrt(2000))
    assert np.all(np.abs(truth) > 10 * sigma / np.sqrt(2000))  # the signal is really there


def test_deterministic_for_a_seed(robot):
    def run(seed):
        sim = SimulatedRobot(robot, K, seed=seed, q_noise=1e-4)
        u, l_ = sim.measure(Q, THESIS_LOAD, PointTracker([0, 0, 0.1], 1e-5))
        return np.concatenate([sim.actual_q(), u, l_])

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert 0 < np.abs(a[:6] - Q).max() < 1e-3  # positioning noise: actual_q reports where it went


def test_refusals(robot):
    sim = SimulatedRobot(robot, K)
    with pytest.raises(sb.SafetyError, match="joint 2"):
        sim.move_joints([0.0, 7.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(sb.ConfigurationError, match="'q'"):
        sim.move_joints(np.zeros(5))
    with pytest.raises(sb.SafetyError, match="'speed'"):
        sim.move_joints(Q, speed=50.0)
    with pytest.raises(sb.SafetyError, match="payload"):
        sim.apply_load(HangingMass(6.0, [0, 0, 0.1]))
    with pytest.raises(sb.ConfigurationError, match="'sigma'"):
        SimulatedSensor(sim, PointTracker([0, 0, 0]))  # sigma "infer" has no true value
    with pytest.raises(sb.ConfigurationError, match="'k_true'"):
        SimulatedRobot(robot, -K)
    with pytest.raises(sb.ConfigurationError, match="'k_true'"):
        SimulatedRobot(robot, K[:5])
    sim.apply_load(THESIS_LOAD)
    with pytest.raises(sb.HardwareError, match="already applied"):
        sim.apply_load(THESIS_LOAD)
    sim.close()
    with pytest.raises(sb.HardwareError, match="close"):
        sim.actual_q()


# ------------------------------------------------------------ non-ideal effects (issue 12)

PULL_X = ForcePull(40.0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.05])
PULL_MX = ForcePull(40.0, [-1.0, 0.0, 0.0], [0.0, 0.0, 0.05])


def _stream(robot, effects, sensor, seed=7, loads=(THESIS_LOAD, PULL_X)):
    sim = SimulatedRobot(robot, K, seed=seed, q_noise=1e-5, effects=effects)
    b = sim.sensor(sensor, name="tracker")
    out = []
    for ld in loads:
        u, l_ = sim.measure(Q, ld, b)
        out += [sim.actual_q(), u, l_, sim.tcp_pose().ravel()]
    return np.concatenate(out), sim


def test_effects_off_are_the_ideal_simulator_bit_for_bit(robot):
    sensor = PointTracker([0.1, 0.0, 0.05], 1e-5)
    ideal, _ = _stream(robot, None, sensor)
    zeros = {"load_error_sd": 0.0, "pull_bias": 0.0, "drift_per_s": 0.0, "outlier_rate": 0.0, "outlier_sd": 5.0,
             "fixture": {"offset_sd": 0.0, "load_offset_sd": 0.0}, "harmonic_drive": False, "links": False}
    for fx in ({}, zeros):
        np.testing.assert_array_equal(_stream(robot, fx, sensor)[0], ideal)


def test_realistic_stream_is_seeded_and_reproducible(robot):
    fx = realistic_effects(robot, K)
    sensor = PointTracker([0.1, 0.0, 0.05], 1e-5)
    a, sim_a = _stream(robot, fx, sensor, seed=3)
    b, sim_b = _stream(robot, fx, sensor, seed=3)
    c, _ = _stream(robot, fx, sensor, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert sim_a.truth == sim_b.truth and sim_a.truth["k_true"] == K.tolist()
    assert "harmonic_drive" not in repr(sim_a) and "1e+05" not in repr(sim_a)


def test_harmonic_drive_meets_the_tangent_slope_at_the_gravity_preload(robot):
    """Link-side encoders read δq: the differential is φ(τ_g + Jᵀw) − φ(τ_g), to first order."""
    fx = {"harmonic_drive": True}
    enc = JointEncoders(6, sigma=0.0)
    sim = SimulatedRobot(robot, K, effects=fx)
    u, l_ = sim.measure(Q, PULL_X, enc)
    hd = HarmonicDrive(*(np.asarray(sim.truth["effects"]["harmonic_drive"][k]) for k in ("k1", "k2", "k3", "t1", "t2")))
    tau_g = np.asarray(gravity_torques(robot, u))
    tau_w = np.asarray(joint_torques(robot, u, wrench_base(robot, PULL_X, u)))
    pred = np.asarray(hd_differential(hd, tau_g, tau_w))
    np.testing.assert_allclose(l_ - u, pred, rtol=0.02, atol=1e-3 * np.abs(pred).max())
    ideal = SimulatedRobot(robot, K)
    ui, li = ideal.measure(Q, PULL_X, enc)
    # the wrist joints sit below T1 (7 Nm): they meet K1 = 0.65 k_true, i.e. 1/0.65 the ideal deflection
    assert np.all(np.abs(tau_g[3:] + tau_w[3:]) < 6.0)
    np.testing.assert_allclose((l_ - u)[3:5] / (li - ui)[3:5], 1 / 0.65, rtol=0.05)  # joint 6: no moment


def test_lost_motion_reading_after_unloading_depends_on_the_way_in(robot):
    """Joint 1 (vertical axis) carries no gravity: a pull reverses it, the play remembers the sign."""
    band = 2e-4
    fx = {"hysteresis": {"band": [band] * 6, "torque": [0.5] * 6}}
    enc = JointEncoders(6, sigma=0.0)
    sim = SimulatedRobot(robot, K, effects=fx)
    sim.measure(Q, PULL_X, enc)
    after_plus = enc_read = sim.sensor(enc).read()
    sim.measure(Q, PULL_MX, enc)
    after_minus = sim.sensor(enc).read()
    assert abs(float(gravity_torques(robot, Q)[0])) < 1e-9
    np.testing.assert_allclose(after_plus[0] - after_minus[0], band, rtol=1e-6)  # the whole band, joint 1
    assert np.all(np.abs(np.asarray(sim.truth["lost_motion"])) <= band / 2 + 1e-18)
    # a gravity-preloaded joint (2: ~30 Nm) never leaves its side of the band
    np.testing.assert_allclose(after_plus[1], after_minus[1], atol=1e-9)
    del enc_read


def test_compliant_links_add_the_closed_form_twist(robot):
    sensor = PointTracker([0.1, 0.0, 0.05], 0.0)
    fx = {"links": True}
    sim, ideal = SimulatedRobot(robot, K, effects=fx), SimulatedRobot(robot, K)
    u, l_ = sim.measure(Q, THESIS_LOAD, sensor)
    ui, li = ideal.measure(Q, THESIS_LOAD, sensor)
    np.testing.assert_array_equal(u, ui)  # unloaded: the links carry no load wrench
    sim.move_joints(Q)
    sim.apply_load(THESIS_LOAD)
    ql = sim._link_q()
    tw = np.asarray(link_tcp_displacement(robot, ql, wrench_base(robot, THESIS_LOAD, ql), dict(UR5_TUBES)))
    r_base = np.asarray(sb.fk(robot, ql))[:3, :3] @ np.array([0.1, 0.0, 0.05])
    extra = tw[:3] + np.cross(tw[3:], r_base)
    np.testing.assert_allclose((l_ - u) - (li - ui), extra, rtol=1e-3, atol=1e-9)
    assert np.linalg.norm(extra) > 5e-6  # tens of micrometres: more than a 20 um tracker's sigma
    enc = JointEncoders(6, sigma=0.0)
    np.testing.assert_array_equal(sim.sensor(enc).read(), ideal.sensor(enc).read() * 0 + sim._link_q())  # encoders: joints only


def test_fixture_errors_are_drawn_once_per_sensor_name(robot):
    sd = 0.002
    fx = {"fixture": {"offset_sd": sd, "anchor_sd": 0.003, "wire": {"offset_sd": 0.0}}}
    sim = SimulatedRobot(robot, K, seed=2, effects=fx)
    tr = PointTracker([0.1, 0.0, 0.05], 0.0)
    sim.move_joints(Q)
    a, b, other = sim.sensor(tr, name="tracker").read(), sim.sensor(tr, name="tracker").read(), sim.sensor(tr, name="tracker2").read()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, other)
    off = np.asarray(sim.truth["sensors"]["tracker"]["offset"])
    assert 0 < np.abs(off - [0.1, 0.0, 0.05]).max() < 5 * sd
    np.testing.assert_allclose(a, np.asarray(reading(robot, PointTracker(off, 0.0), sim._link_q())), atol=1e-15)
    wire = WirePotentiometer([-0.6, -0.4, -0.5], [0.0, 0.0, 0.1], 0.0)
    sim.sensor(wire, name="wire").read()
    t = sim.truth["sensors"]["wire"]
    np.testing.assert_array_equal(t["offset"], [0.0, 0.0, 0.1])  # its own tolerance: 0
    assert 0 < np.abs(np.asarray(t["anchor"]) - [-0.6, -0.4, -0.5]).max() < 5 * 0.003


def test_load_errors_per_application_and_pull_bias(robot):
    sim = SimulatedRobot(robot, K, seed=1, effects={"load_error_sd": 0.02, "pull_bias": -0.03})
    for _ in range(3):
        sim.move_joints(Q)
        sim.apply_load(THESIS_LOAD)
        f = sim.tcp_wrench()[:3]
        sim.remove_load()
    factors = [f for _, f in sim.truth["load_factors"]]
    assert len(set(factors)) == 3 and all(abs(x - 1) < 0.1 for x in factors)
    np.testing.assert_allclose(np.linalg.norm(f), 1.904 * 9.80665 * factors[-1], rtol=1e-12)
    biased = SimulatedRobot(robot, K, effects={"pull_bias": -0.03})
    biased.move_joints(Q)
    biased.apply_load(PULL_X)
    np.testing.assert_allclose(np.linalg.norm(biased.tcp_wrench()[:3]), 40.0 * 0.97, rtol=1e-12)
    assert biased.current_load is PULL_X  # the rig's nominal load: what the campaign records


def test_baseline_drift_is_linear_in_the_clock(robot):
    sensor = PointTracker([0.1, 0.0, 0.05], 1e-5)
    drift = SimulatedRobot(robot, K, effects={"drift_per_s": 1e-3, "load_time_s": 60.0})
    plain = SimulatedRobot(robot, K, effects={"load_time_s": 60.0})
    a, b = drift.sensor(sensor, seed=9, name="tracker"), plain.sensor(sensor, seed=9, name="tracker")
    ua, la = drift.measure(Q, THESIS_LOAD, a)
    ub, lb = plain.measure(Q, THESIS_LOAD, b)
    rate = np.asarray(drift.truth["drift_per_s"]["tracker"])
    assert drift.clock_s == 10.0 + 60.0 + 60.0
    np.testing.assert_allclose(ua - ub, rate * 10.0, rtol=0, atol=1e-15)  # rounding of ~0.5 m readings
    np.testing.assert_allclose((la - ua) - (lb - ub), rate * 60.0, rtol=0, atol=1e-15)
    assert np.all(np.abs(rate) < 5 * 1e-3 * 1e-5) and np.any(rate != 0)


def test_gross_outliers_are_rare_and_large(robot):
    sensor = PointTracker([0.1, 0.0, 0.05], 1e-5)
    sim = SimulatedRobot(robot, K, effects={"outlier_rate": 0.05, "outlier_sd": 50.0})
    b = sim.sensor(sensor, seed=1, name="tracker")
    sim.move_joints(Q)
    reads = np.array([b.read() for _ in range(2000)])
    n_out = len(sim.truth["outliers"])
    assert 60 <= n_out <= 140  # 100 expected, ~4.4 sd each side
    dev = np.abs(reads - np.median(reads, axis=0)).max(axis=1)
    assert np.sum(dev > 10 * 1e-5) >= 0.8 * n_out


@pytest.mark.parametrize("table, words", [
    ({"fixture": {"offset_sd": -0.001}}, "key 'fixture.offset_sd' must be >= 0"),
    ({"harmonic_drive": {"k1": [2e5] * 6, "k2": [1e5] * 6, "k3": [1e5] * 6, "t1": [10] * 6, "t2": [20] * 6}}, "'harmonic_drive.k1' must be <= 'k2'"),
    ({"harmonic_drive": {"k1": [1e4] * 6, "k2": [1e5] * 6, "k3": [2e4] * 6, "t1": [10] * 6, "t2": [20] * 6}}, "'harmonic_drive.k2' must be <= 'k3'"),
    ({"harmonic_drive": {"k1": [1e4] * 6}}, "missing key 'harmonic_drive.k2'"),
    ({"hysteresis": {"band": [1e-4] * 5}}, "'hysteresis.band' must be a list of 6"),
    ({"hysteresis": {"band": [ARCMIN] * 6, "width": 1}}, "unknown key 'hysteresis.width'"),
    ({"links": [{"joint": 9, "outer_d": 0.1, "inner_d": 0.09, "length": 0.4}]}, "key 'joint' must be an integer in 1..6"),
    ({"links": [{"joint": 2, "outer_d": 0.1, "inner_d": 0.2, "length": 0.4}]}, "'inner_d'"),
    ({"outlier_rate": 2.0}, "key 'outlier_rate' must be <= 1"),
    ({"load_error_sd": -0.1}, "key 'load_error_sd' must be >= 0"),
    ({"backlash": 1}, "unknown key 'backlash'"),
    ({"realistic": "yes"}, "key 'realistic' must be true or false"),
])
def test_bad_simulation_tables_are_one_line_errors(robot, table, words):
    with pytest.raises(sb.ConfigurationError) as info:
        simulation_from_dict({"k_true": K.tolist(), **table}, robot, "c.toml [simulation]")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("c.toml [simulation]") and words in msg, msg
    with pytest.raises(sb.ConfigurationError):
        SimulatedRobot(robot, K, effects=table if "realistic" not in table else {"realistic": 1})


def test_campaign_simulation_round_trips_into_the_backends(robot):
    from stiffbayes.campaign.backends import make_backends
    from stiffbayes.campaign.config import DEMO_RIG

    doc = {"rig": DEMO_RIG, "simulation": {"truth_seed": 1, "realistic": True, "load_error_sd": 0.05,
                                           "fixture": {"tracker": {"offset_sd": 0.001}}}}
    cfg = campaign_config_from_dict(doc)
    fx = cfg.simulation["effects"]
    assert fx["load_error_sd"] == 0.05 and fx["fixture"]["tracker"] == {"offset_sd": 0.001} and fx["fixture"]["offset_sd"] == 0.002
    np.testing.assert_allclose(fx["harmonic_drive"]["k2"], cfg.simulation["k_true"])
    again = simulation_from_dict(dict(cfg.simulation), robot, "stored")  # what a store gives back rebuilds the same
    assert again == cfg.simulation
    bk = make_backends(cfg, Q)
    assert bk.robot.truth["effects"] == fx
    assert list(bk.sensors(0)) == ["tracker"] and bk.sensors(0)["tracker"].name == "tracker"
    bk.close()
    with pytest.raises(sb.ConfigurationError, match="fixture.laser': the rig has no sensor 'laser'"):
        campaign_config_from_dict({"rig": DEMO_RIG, "simulation": {"fixture": {"laser": {"offset_sd": 0.001}}}})
    assert "effects" not in demo_config(0).simulation and set(demo_config(0, realistic=True).simulation["effects"]) >= {"harmonic_drive", "links"}
