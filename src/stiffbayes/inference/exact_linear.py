r"""The exact conjugate posterior of the linear model with known σ (method ``"exact-linear"``).

The compliances x = 1/k of the identified joints I have the prior x_I ~ N(m, diag v),
(m, v) the mean and variance of x under the log-normal prior
(:func:`~stiffbayes.inference.priors.compliance_moments`), and the readings
y = H x + ε, ε ~ N(0, R) (seed 000 eq. 97-103, with a prior), so

.. math:: P = \mathrm{diag}(1/v) + H^T R^{-1} H, \qquad
          \bar x = P^{-1} (m / v + H^T R^{-1} y).

The other joints are drawn from their prior (they are independent of the data). Draws
of x with any component ≤ 0 are rejected (the posterior truncated to x > 0; the
rejected fraction is reported); k = 1/x. The test oracle of the samplers.
"""

from __future__ import annotations

import numpy as np

from stiffbayes.errors import ConfigurationError
from stiffbayes.inference.model import Design
from stiffbayes.inference.priors import Prior, compliance_moments

__all__ = ["exact_linear_posterior"]


def exact_linear_posterior(design: Design, prior: Prior):
    r"""Conjugate posterior of the identified compliances (module docstring).

    Returns
    -------
    idx : (p,) indices of the identified joints
    mean : (p,) posterior mean of x_idx [rad/Nm]
    cov : (p, p) posterior covariance of x_idx
    """
    rows = design.rows()
    if not np.all(np.asarray(design.sigma_known)[rows]):
        raise ConfigurationError(
            f"method 'exact-linear' needs known noise: sigma of sensor(s) {', '.join(design.infer_names)} is 'infer' "
            "(give sigma in the sidecar or the table, or pass sigma={name: value})"
        )
    idx = np.flatnonzero(np.asarray(design.identified))
    H = np.asarray(design.H)[rows][:, idx]
    y = np.asarray(design.value)[rows]
    s = np.asarray(design.sigma)[rows]
    m, sd = compliance_moments(prior)
    A = H / s[:, None]
    P = A.T @ A + np.diag(1.0 / sd[idx] ** 2)
    b = A.T @ (y / s) + m[idx] / sd[idx] ** 2
    L = np.linalg.cholesky(P)
    mean = np.linalg.solve(L.T, np.linalg.solve(L, b))
    linv = np.linalg.solve(L, np.eye(idx.size))
    cov = linv.T @ linv
    return idx, mean, cov


def _exact_linear(design, prior, cfg, num_draws, seed):
    if cfg.forward != "linear" or cfg.likelihood != "normal" or cfg.load_scale_sd is not None:
        raise ConfigurationError("method 'exact-linear' needs forward='linear', likelihood='normal' and no load_scale_sd")
    if getattr(design, "load_noise", None) is not None:
        raise ConfigurationError("method 'exact-linear': the table's loads are measured (sd_fx_N .. sd_mz_Nm), which is not "
                                 "conjugate; use nuts, laplace or emcee")
    idx, mean, cov = exact_linear_posterior(design, prior)
    rng = np.random.default_rng(seed)
    n = design.n_joints
    L = np.linalg.cholesky(cov) if idx.size else np.zeros((0, 0))
    out = np.empty((0, idx.size))
    tried = 0
    while out.shape[0] < num_draws and tried < 100 * num_draws:
        z = rng.standard_normal((num_draws, idx.size))
        x = mean + z @ L.T
        tried += num_draws
        out = np.concatenate([out, x[np.all(x > 0, axis=1)]])
    accepted = out.shape[0]
    if accepted < num_draws:
        raise ConfigurationError(
            "method 'exact-linear': the Gaussian compliance posterior is mostly negative (the data do not bound the stiffness); use nuts"
        )
    log_k = np.empty((num_draws, n))
    log_k[:, idx] = -np.log(out[:num_draws])
    free = np.setdiff1d(np.arange(n), idx)
    if free.size:
        if prior.space == "log_k":
            log_k[:, free] = np.asarray(prior.log_k_mean)[free] + np.asarray(prior.log_k_sd)[free] * rng.standard_normal((num_draws, free.size))
        else:
            m, sd = compliance_moments(prior)
            xs = np.empty((num_draws, free.size))
            for j, f in enumerate(free):
                v = np.empty(0)
                while v.size < num_draws:
                    c = m[f] + sd[f] * rng.standard_normal(4 * num_draws)
                    v = np.concatenate([v, c[c > 0]])
                xs[:, j] = v[:num_draws]
            log_k[:, free] = -np.log(xs)
    info = {"truncated_fraction": float(1.0 - accepted / tried), "identified_mean_x": [float(v) for v in mean]}
    return {"log_k": log_k[None]}, {}, info
