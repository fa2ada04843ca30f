"""A small simulation-based calibration (Talts et al. 2018); the full one is experiments/sbc.py.

Cheap fits only: the exact conjugate posterior (200 data sets) and the Laplace fit with
known σ and with inferred σ (importance-corrected, 100 data sets), on the fixed UR5
design of experiments/sbc.py. With fixed seeds
the χ² p-values are deterministic; each parameter must pass p > 0.001. A negative
control shows the test has power: fitting with a too-narrow prior fails it.
"""

import importlib.util
from pathlib import Path

import pytest

from stiffbayes.inference.priors import default_prior

_PATH = Path(__file__).resolve().parents[1] / "experiments" / "sbc.py"
_spec = importlib.util.spec_from_file_location("sbc_experiment", _PATH)
sbc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sbc)


def _pvalues(res):
    return {k: v["p_value"] for k, v in res["parameters"].items()}


def test_exact_linear_is_calibrated():
    res = sbc.run_sbc("exact-linear", n=200, n_draws=99, bins=10, seed=0)
    p = _pvalues(res)
    assert len(p) == 6 and min(p.values()) > 1e-3, p


def test_laplace_with_known_sigma_is_calibrated():
    res = sbc.run_sbc("laplace", n=60, n_draws=49, bins=5, seed=1, sigma_known=1e-5)
    p = _pvalues(res)
    assert len(p) == 6 and min(p.values()) > 1e-3, p


def test_laplace_with_inferred_sigma_is_calibrated_by_the_importance_correction():
    res = sbc.run_sbc("laplace", n=100, n_draws=49, bins=5, seed=3)
    p = _pvalues(res)
    assert len(p) == 7 and min(p.values()) > 1e-3, p
    assert res["laplace_importance"] and res["psis_khat"]["above_0.7"] == 0, res["psis_khat"]
    # without it the joint mode underestimates σ (degrees of freedom spent on log k): ranks pile up high
    plain = sbc.run_sbc("laplace", n=100, n_draws=49, bins=5, seed=3, importance=False)
    assert _pvalues(plain)["sigma[tracker]"] < 1e-3
    assert plain["parameters"]["sigma[tracker]"]["counts"][-1] > 2 * 100 / 5


def test_sbc_detects_a_wrong_posterior():
    _, _, robot = sbc.sbc_design("compliance", sigma_known=1e-5)
    narrow = default_prior(robot, log_k_sd=0.25, space="compliance")  # data drawn with log_k_sd = 1
    res = sbc.run_sbc("exact-linear", n=200, n_draws=99, bins=10, seed=2, fit_prior=narrow)
    assert min(_pvalues(res).values()) < 1e-3


def test_rank_and_chi2_helpers():
    import numpy as np

    draws = np.arange(100.0)[:, None]
    assert sbc.ranks_of(draws, np.array([49.5]), 100).tolist() == [50]
    counts, chi2, p = sbc.chi2_uniform(np.repeat(np.arange(10), 10), 9, 10)
    assert counts.tolist() == [10] * 10 and chi2 == 0.0 and p == pytest.approx(1.0)


def test_sbc_of_another_model_ranks_its_own_sites():
    """--model links: θ (log k, σ and the tube factors) from links' prior, readings from its own program, links' fit."""
    import numpy as np

    res = sbc.run_sbc("laplace", n=6, n_draws=19, bins=4, seed=5, model="links", laplace_draws=400)
    names = list(res["parameters"])
    assert res["model"] == "links" and names[-2:] == ["link_log_scale[1]", "link_log_scale[2]"] and len(names) == 9
    ranks = np.asarray(res["ranks"])
    assert ranks.shape == (6, 9) and ranks.min() >= 0 and ranks.max() <= 19
    assert res["primary_parameters"] == names[:7]
    # the prior predictive of links draws its own site; vjm's has none
    design, prior, _ = sbc.sbc_design("moderate", model="links")
    assert set(sbc.simulate(design, prior, 3, 5, model="links")) == {"log_k", "sigma", "link_log_scale", "obs"}
    design, prior, _ = sbc.sbc_design("moderate")
    assert set(sbc.simulate(design, prior, 3, 5)) == {"log_k", "sigma", "obs"}
