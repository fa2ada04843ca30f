"""Measured loads (issue 13): the simulated F/T meter, the table's wrench-sd columns,
and the errors-in-variables likelihood against exact oracles."""

from __future__ import annotations

import numpy as np
import pytest

from stiffbayes.errors import ConfigurationError, HardwareError
from stiffbayes.hardware.sim import SimulatedForceMeter, SimulatedRobot
from stiffbayes.kinematics.robots import load_robot
from stiffbayes.mechanics.loads import ForcePull, HangingMass

Q = np.array([0.3, -1.2, 1.3, -1.6, -1.5, 0.2])


@pytest.fixture(scope="module")
def ur5():
    return load_robot("ur5")


def test_force_meter_reads_the_true_wrench_plus_noise(ur5):
    sim = SimulatedRobot(ur5, np.asarray(ur5.nominal_stiffness), seed=1, effects={"pull_loss": 0.05})
    fm = SimulatedForceMeter(sim, sigma_force=3.5, sigma_moment=0.2, seed=3, bias_force=5.0, bias_moment=0.3)
    sim.move_joints(Q)
    fm.zero()
    sim.apply_load(ForcePull(100.0, [0.0, 0.0, -1.0], [0.0, 0.0, 0.1], label="pull"))
    w, sd = fm.read()
    assert sd.tolist() == [3.5, 3.5, 3.5, 0.2, 0.2, 0.2]
    reads = np.array([w] + [fm.read()[0] for _ in range(3999)])
    truth = sim.tcp_wrench()
    (label, factor), = sim.truth["load_factors"]
    assert 0.95 < factor <= 1.0 and abs(truth[2] + 100.0 * factor) < 1e-9
    # the mean is the true (lossy) wrench, not the nominal one; the spread is sd
    se = sd / np.sqrt(len(reads))
    assert np.all(np.abs(reads.mean(0) - truth) < 4.5 * se)
    np.testing.assert_allclose(reads.std(0), sd, rtol=0.05)


def test_force_meter_zero_removes_the_bias_and_close_ends_it(ur5):
    sim = SimulatedRobot(ur5, np.asarray(ur5.nominal_stiffness), seed=2)
    fm = sim.force_meter(0.0, 0.0, seed=4)
    assert np.all(fm.read()[0] == 0.0)  # no bias by default, no noise
    biased = SimulatedForceMeter(sim, 0.0, 0.0, seed=5, bias_force=10.0)
    sim.move_joints(Q)
    raw = biased.read()[0]
    assert np.linalg.norm(raw[:3]) > 1.0  # un-tared: the bias shows
    biased.zero()
    np.testing.assert_allclose(biased.read()[0], 0.0, atol=1e-12)
    sim.apply_load(HangingMass(2.0, [0.0, 0.0, 0.05]))
    np.testing.assert_allclose(biased.read()[0], sim.tcp_wrench(), atol=1e-12)
    biased.close()
    with pytest.raises(HardwareError, match="after close"):
        biased.read()
    with pytest.raises(ConfigurationError, match="sigma_force"):
        SimulatedForceMeter(sim, sigma_force=-1.0)


def test_load_errors_per_application_and_per_case(ur5):
    k = np.asarray(ur5.nominal_stiffness)
    sim = SimulatedRobot(ur5, k, seed=7, effects={"pull_loss": 0.05, "load_case_error_sd": 0.02})
    pull = ForcePull(50.0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], label="p")
    mass = HangingMass(1.0, [0.0, 0.0, 0.0], label="m")
    for _ in range(20):
        for load in (pull, mass):
            sim.apply_load(load)
            sim.remove_load()
    f = sim.truth["load_factors"]
    fp = np.array([x for lab, x in f if lab == "p"])
    fmass = np.array([x for lab, x in f if lab == "m"])
    assert np.ptp(fmass) == 0.0 and fmass[0] != 1.0  # one calibration error per case
    case_p = fp.max()  # the pull's losses are spread below its own case factor
    assert 0.0 < np.ptp(fp) < 0.05 and np.all(fp <= case_p)
    ideal = SimulatedRobot(ur5, k, seed=7)
    ideal.apply_load(pull)
    assert ideal.truth["load_factors"] == []
    with pytest.raises(ConfigurationError, match="pull_loss"):
        SimulatedRobot(ur5, k, effects={"pull_loss": 0.9})


# ------------------------------------------------------------------ the table
from stiffbayes.data.table import make_dataset, read_table, write_table  # noqa: E402
from stiffbayes.errors import DataError  # noqa: E402
from stiffbayes.mechanics.sensors import DialGauge, PointTracker  # noqa: E402

SD = np.array([3.5, 3.5, 3.5, 0.2, 0.2, 0.2])


def _dataset(robot, e=5, seed=0, wrench_sd=True, sd=SD):
    rng = np.random.default_rng(seed)
    q = Q + 0.3 * rng.standard_normal((e, 6))
    w = np.hstack([rng.normal(0, 80, (e, 3)), rng.normal(0, 5, (e, 3))])
    sensors = {"pt": PointTracker([0, 0, 0.1], 2e-5), "dial": DialGauge([0, 0, 1.0], [0, 0.05, 0.0], 5e-6)}
    vals = {"pt": rng.normal(0, 1e-4, (e, 3)), "dial": rng.normal(0, 1e-4, (e, 1))}
    wsd = None
    if wrench_sd:
        wsd = np.tile(sd, (e, 1))
        wsd[1] = 0.0  # a nominal load beside measured ones
    return make_dataset(robot, sensors, q, w, vals, wrench_sd=wsd)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_wrench_sd_columns_round_trip(ur5, tmp_path, suffix):
    ds = _dataset(ur5)
    path, _ = write_table(ds, tmp_path / f"t{suffix}")
    back = read_table(path)
    assert back.frame.columns[-6:].tolist() == ["sd_fx_N", "sd_fy_N", "sd_fz_N", "sd_mx_Nm", "sd_my_Nm", "sd_mz_Nm"]
    np.testing.assert_array_equal(back.wrench_sd, ds.wrench_sd)
    np.testing.assert_array_equal(back.arrays().wrench_sd, ds.wrench_sd)
    assert back.wrench_sd[1].tolist() == [0.0] * 6 and back.wrench_sd[0].tolist() == SD.tolist()
    plain = _dataset(ur5, wrench_sd=False)
    assert plain.wrench_sd is None and plain.arrays().wrench_sd is None
    assert not any(c.startswith("sd_") for c in plain.frame.columns)


def test_wrench_sd_validation_names_file_row_and_column(ur5, tmp_path):
    ds = _dataset(ur5)
    path, _ = write_table(ds, tmp_path / "t.csv")
    text = path.read_text().splitlines()
    header = text[0].split(",")

    def broken(edit, name):
        p = tmp_path / f"{name}.csv"
        lines = [line.split(",") for line in text]
        edit(lines)
        p.write_text("\n".join(",".join(r) for r in lines) + "\n")
        (tmp_path / f"{name}.toml").write_text((tmp_path / "t.toml").read_text())
        return p

    col = header.index("sd_fz_N")
    p = broken(lambda rows: [r.pop(col) for r in rows], "five")
    with pytest.raises(DataError, match=r"five.csv, row 1 \(header\), column 'sd_fz_N': missing column .*all six"):
        read_table(p)
    col = header.index("sd_mx_Nm")
    p = broken(lambda rows: rows[3].__setitem__(col, "-0.1"), "negative")
    with pytest.raises(DataError, match=r"negative.csv, row 4 \(header is row 1\), column 'sd_mx_Nm': a wrench sd must be >= 0"):
        read_table(p)
    p = broken(lambda rows: rows[2].__setitem__(col, "0.3"), "varies")
    with pytest.raises(DataError, match=r"varies.csv, row 3 .*column 'sd_mx_Nm': experiment 0 has .*wrench sd"):
        read_table(p)
    p = broken(lambda rows: rows[2].__setitem__(col, ""), "empty")
    with pytest.raises(DataError, match=r"empty.csv, row 3 .*column 'sd_mx_Nm': empty cell"):
        read_table(p)
    with pytest.raises(ConfigurationError, match="wrench_sd"):
        make_dataset(ur5, {"pt": PointTracker([0, 0, 0.1], 2e-5)}, Q[None], np.zeros((1, 6)), {"pt": np.zeros((1, 3))},
                     wrench_sd=np.zeros((2, 6)))


# ------------------------------------------------------ the likelihood and its oracles
def _loglik(design, prior, log_k):
    import jax.numpy as jnp
    from numpyro.infer.util import log_density

    from stiffbayes.inference.model import stiffness_model

    ld, tr = log_density(stiffness_model, (design, prior), {"observations": design.value}, {"log_k": jnp.asarray(log_k)})
    return float(ld) - float(tr["log_k"]["fn"].log_prob(tr["log_k"]["value"]))


def _dense_oracle(robot, ds, log_k):
    """(mean, Σ) of the table's readings built from the robot's Jacobians directly:
    y_e = S_e K⁻¹ J_eᵀ w_e, Σ = R + A_e D_e A_eᵀ within an experiment."""
    from stiffbayes.kinematics.chain import jacobian_base
    from stiffbayes.mechanics.sensors import sensor_jacobian

    arr = ds.arrays()
    x = np.exp(-np.asarray(log_k))
    sensors = ds.meta.sensors
    a = np.array([np.asarray(sensor_jacobian(robot, sensors[arr.sensor_names[s]], arr.q[e]))[c] @ np.diag(x)
                  @ np.asarray(jacobian_base(robot, arr.q[e])).T
                  for e, s, c in zip(arr.experiment, arr.sensor, arr.component)])
    ex = arr.experiment
    mean = np.einsum("ik,ik->i", a, arr.wrench[ex])
    sig = np.array([sensors[arr.sensor_names[s]].sigma for s in arr.sensor])
    d2 = arr.wrench_sd[ex] ** 2 if arr.wrench_sd is not None else np.zeros((ex.size, 6))
    cov = np.diag(sig**2) + (ex[:, None] == ex[None, :]) * ((a * d2) @ a.T)
    return arr.value, mean, cov


def test_marginal_likelihood_is_the_dense_gaussian(ur5):
    from scipy import stats

    from stiffbayes.inference.measured_loads import dense_covariance
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import prior_from_meta

    ds = _dataset(ur5)
    prior = prior_from_meta(ds.meta)
    design = design_from_dataset(ds, prior)
    assert design.load_noise is not None and design.load_noise.shape == (design.n_padded, 6, 6)
    rng = np.random.default_rng(4)
    for _ in range(3):
        log_k = np.log(np.asarray(ur5.nominal_stiffness)) + 0.3 * rng.standard_normal(6)
        y, mean, cov = _dense_oracle(ur5, ds, log_k)
        oracle = stats.multivariate_normal(mean, cov).logpdf(y)
        assert abs(_loglik(design, prior, log_k) - oracle) < 1e-8 * abs(oracle)
        sig = np.where(np.asarray(design.mask), np.asarray(design.sigma), 1.0)
        np.testing.assert_allclose(dense_covariance(design, log_k, sig), cov, rtol=1e-10, atol=1e-30)
        # the load error correlates readings of one experiment, across sensors
        assert abs(cov[0, 3]) > 1e-3 * np.sqrt(cov[0, 0] * cov[3, 3])
    # far out (k 400x too soft, the load term dominating Σ by ~1e5) the density stays exact
    # and finite: the textbook Woodbury difference cancels there (an optimiser's NaN)
    log_k = np.log(np.asarray(ur5.nominal_stiffness)) - 6.0
    y, mean, cov = _dense_oracle(ur5, ds, log_k)
    oracle = stats.multivariate_normal(mean, cov).logpdf(y)
    assert abs(_loglik(design, prior, log_k) - oracle) < 1e-6 * abs(oracle)
    assert np.isfinite(_loglik(design, prior, log_k - 12.0))


def test_without_wrench_sd_it_is_todays_model_exactly(ur5):
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import prior_from_meta

    plain = _dataset(ur5, wrench_sd=False)
    zero = _dataset(ur5, sd=np.zeros(6))  # every sd 0: the loads are exactly known
    prior = prior_from_meta(plain.meta)
    dp, dz = design_from_dataset(plain, prior), design_from_dataset(zero, prior)
    assert dp.load_noise is None and dz.load_noise is None
    log_k = np.log(np.asarray(ur5.nominal_stiffness)) + 0.1
    assert _loglik(dp, prior, log_k) == _loglik(dz, prior, log_k)
    # and the oracle with D = 0 is the independent Gaussian
    from scipy import stats

    y, mean, cov = _dense_oracle(ur5, plain, log_k)
    assert abs(_loglik(dp, prior, log_k) - stats.multivariate_normal(mean, cov).logpdf(y)) < 1e-8 * abs(_loglik(dp, prior, log_k))


def test_monte_carlo_of_the_load_error_gives_the_covariance(ur5):
    # draw the true wrench around the measured one and push it through the elastostatics
    # and sensor models (deflection_linear, predict_linear): the readings' covariance is Σ
    from stiffbayes.mechanics.elastostatics import deflection_linear
    from stiffbayes.mechanics.sensors import predict_linear

    ds = _dataset(ur5, e=2)
    arr = ds.arrays()
    log_k = np.log(np.asarray(ur5.nominal_stiffness))
    _, mean, cov = _dense_oracle(ur5, ds, log_k)
    rng = np.random.default_rng(9)
    n = 20000
    k = np.exp(log_k)
    ys = np.zeros((n, arr.value.size))
    sensors = ds.meta.sensors
    for e in range(2):
        w = arr.wrench[e] + rng.standard_normal((n, 6)) * arr.wrench_sd[e]
        dq = np.asarray(deflection_linear(ur5, np.broadcast_to(arr.q[e], (n, 6)), w, k))
        for si, nm in enumerate(arr.sensor_names):
            pred = np.asarray(predict_linear(ur5, sensors[nm], np.broadcast_to(arr.q[e], (n, 6)), dq))
            sel = np.flatnonzero((arr.experiment == e) & (arr.sensor == si))
            ys[:, sel] = pred[:, arr.component[sel]]
    load_part = cov - np.diag([sensors[arr.sensor_names[s]].sigma ** 2 for s in arr.sensor])
    emp = np.cov(ys.T)
    np.testing.assert_allclose(ys.mean(0), mean, atol=4 * np.sqrt(np.diag(load_part).max() / n))
    # every entry within 5 Monte-Carlo standard errors (se of a covariance: sqrt((s_ii s_jj + s_ij^2) / n))
    d = np.diag(load_part)
    se = np.sqrt((np.outer(d, d) + load_part**2) / n)
    assert np.all(np.abs(emp - load_part) <= 5 * se + 1e-30)
    assert np.all(d[arr.experiment == 0] > 0) and np.all(d[arr.experiment == 1] == 0)  # experiment 1's load is nominal


# ------------------------------------------------------------------- the fits
K_TRUE = np.array([1.3e5, 9.0e4, 6.0e4, 1.6e4, 1.2e4, 1.0e4])


def _pull_data(robot, seed, e=24, measured=True, loss=0.05, sd=SD, sigma=1e-5):
    """Linear-model readings of ``e`` 100 N pulls whose true force is nominal × (1 − λ),
    λ ~ U(0, loss); the table holds the meter's reading (true + N(0, sd²)) and sd, or the
    nominal wrench. Same readings for the same seed either way."""
    from stiffbayes.mechanics.loads import wrench_base
    from stiffbayes.mechanics.sensors import design_matrix

    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.2, 2.2, (e, 6))
    dirs = rng.standard_normal((e, 3))
    w_nom = np.array([np.asarray(wrench_base(robot, ForcePull(100.0, d / np.linalg.norm(d), [0.2, 0.1, 0.0]), qi))
                      for d, qi in zip(dirs, q)])
    w_true = w_nom * (1.0 - rng.uniform(0.0, loss, (e, 1)))
    tracker = PointTracker([0.1, 0.0, 0.05], sigma)
    y = np.asarray(design_matrix(robot, tracker, q, w_true)) @ (1.0 / K_TRUE) + sigma * rng.standard_normal((e, 3))
    w_meas = w_true + sd * rng.standard_normal((e, 6))
    if measured:
        return make_dataset(robot, {"pt": tracker}, q, w_meas, {"pt": y}, wrench_sd=np.tile(sd, (e, 1)))
    return make_dataset(robot, {"pt": tracker}, q, w_nom, {"pt": y})


def _z(samples):
    lk = np.asarray(samples["log_k"]).reshape(-1, 6)
    return (lk.mean(0) - np.log(K_TRUE)) / lk.std(0), lk


@pytest.mark.slow  # compiles the NUTS driver for the measured-load model
def test_nuts_laplace_and_emcee_share_the_measured_load_posterior(ur5):
    from scipy import stats

    from stiffbayes.inference.fits import sample_design
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.potential import _Config, _model_info
    from stiffbayes.inference.priors import prior_from_meta

    ds = _pull_data(ur5, seed=3, e=40)  # every fit of this file pads to 128 rows: one compilation each
    prior = prior_from_meta(ds.meta)
    design = design_from_dataset(ds, prior)
    # emcee's (and NUTS's) target: the shared potential = prior + the dense Gaussian oracle
    tools = _model_info(design, prior, _Config())
    log_k = np.log(K_TRUE) + 0.05
    y, mean, cov = _dense_oracle(ur5, ds, log_k)
    logp = float(tools["logp_batch"](tools["ravel"]({"log_k": log_k})[None], design, prior)[0])
    oracle = stats.multivariate_normal(mean, cov).logpdf(y) + stats.norm(prior.log_k_mean, prior.log_k_sd).logpdf(log_k).sum()
    assert abs(logp - oracle) < 1e-8 * abs(oracle)
    lap, _, _ = sample_design(design, prior, method="laplace", num_chains=1, num_samples=4000, seed=1)
    nuts, _, _ = sample_design(design, prior, method="nuts", num_chains=2, num_samples=300, num_warmup=200, seed=1)
    (_, a), (_, b) = _z(lap), _z(nuts)
    sd = a.std(0)
    assert np.all(np.abs(a.mean(0) - b.mean(0)) < 0.25 * sd)
    np.testing.assert_allclose(b.std(0), sd, rtol=0.2)


def test_laplace_update_keeps_the_measured_loads(ur5):
    from stiffbayes.data.table import Dataset
    from stiffbayes.inference.laplace import laplace_start, laplace_update

    ds = _pull_data(ur5, seed=5, e=40)
    f = ds.frame
    first = Dataset(frame=f[f.experiment < 36].reset_index(drop=True), meta=ds.meta)
    second = Dataset(frame=f[f.experiment >= 36].reset_index(drop=True), meta=ds.meta)
    whole = laplace_start(ds, num_draws=4000)
    stepped = laplace_update(laplace_start(first, num_draws=4000), second)
    assert stepped.design.load_noise is not None
    np.testing.assert_allclose(np.asarray(stepped.u_map), np.asarray(whole.u_map), atol=1e-6)
    # a nominal update after measured loads: sd 0 there, still the EIV layout
    nominal = _pull_data(ur5, seed=6, e=2, measured=False)
    mixed = laplace_update(stepped, nominal)
    assert mixed.design.load_noise is not None and np.all(np.isfinite(np.asarray(mixed.u_map)))


def test_measured_loads_cover_where_nominal_loads_are_biased(ur5):
    # 8 fixed-seed campaigns whose true pull lost up to 5 %: the EIV posterior's errors
    # are N(0, 1)-sized, the nominal-load posterior is off by several sd (k too stiff)
    from stiffbayes.inference.fits import sample_design
    from stiffbayes.inference.model import design_from_dataset
    from stiffbayes.inference.priors import prior_from_meta

    zs = {"eiv": [], "nominal": []}
    for seed in range(8):
        for name, measured in (("eiv", True), ("nominal", False)):
            ds = _pull_data(ur5, seed=100 + seed, e=40, measured=measured)
            prior = prior_from_meta(ds.meta)
            samples, _, _ = sample_design(design_from_dataset(ds, prior), prior, method="laplace", num_chains=1,
                                          num_samples=4000, seed=seed)
            zs[name].append(_z(samples)[0])
    eiv, nom = np.array(zs["eiv"]), np.array(zs["nominal"])
    assert np.sqrt(np.mean(eiv**2)) < 1.5 and abs(eiv.mean()) < 0.6
    assert nom.mean() > 1.5  # today's model: the load it assumes is 2.5 % too big on average
    assert np.mean(np.abs(eiv) < 1.96) > 0.85 > np.mean(np.abs(nom) < 1.96)
