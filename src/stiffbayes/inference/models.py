r"""The models a fit can choose (issue 12): ``vjm``, ``hd``, ``links``, and nuisance terms.

``vjm`` (the default) is the virtual-joint model of :mod:`stiffbayes.inference.model`,
unchanged: reading i of experiment e is :math:`c\,(H x)_i`, x = 1/k. The others keep
the same stiffness parameter log k_j (for ``hd`` the *middle* slope K2 of the
harmonic drive's curve), so priors and reports stay comparable, and add parameters
of their own. Every per-reading array they need is precomputed once per data set
(:func:`attach_model`) into ``Design.extra``, so the numpyro model stays a few
array operations, jittable and cheap.

``hd`` — harmonic-drive joints (:mod:`stiffbayes.mechanics.joints`)
    The reading is, to first order in the small deflections, the sensor Jacobian times
    the difference of the three-slope curve between the loaded and unloaded torque,
    the pose's gravity preload included:

    .. math:: y_i = S_i(q_e)\,\big[\phi(\tau_g(q_e) + c\,J(q_e)^T w_e) - \phi(\tau_g(q_e))\big]

    with per-joint K2 = k, K1 = K2 e^{ρ_1}, K3 = K2 e^{ρ_3}, T1 = e^{t_1}, T2 = e^{t_2},
    width T1/10. Priors from the catalogue ranges (:data:`HD_PRIOR`): ρ_1 ~ N(log 0.65,
    0.3²), ρ_3 ~ N(log 1.3, 0.3²) (Harmonic Drive CSF/HFUS sizes 20-32: K1 ≈ K3/2),
    t_1 ~ N(log T1_cat, 0.5²), t_2 ~ N(log T2_cat, 0.5²) with (T1_cat, T2_cat) =
    (29, 108) Nm for a joint whose nominal stiffness is ≥ 3e4 Nm/rad (a size-32-class
    drive) and (7, 25) Nm otherwise (size 20). K1 = K2 = K3 is the vjm model. The
    exact (non-linearised) equilibrium of the hd joints is not part of the model: the
    geometric stiffening it adds is ~1e-3 relative at a UR5's stiffness.

``links`` — vjm plus compliant links (:mod:`stiffbayes.mechanics.links`)
    .. math:: y_i = c\,(H x)_i + c \sum_l e^{\lambda_l}\, S^x_i(q_e)\, C_l(q_e)\, w_e,
              \qquad \lambda_l \sim N(0, 0.5^2)

    C_l the TCP compliance of link l's assumed tube (:data:`~stiffbayes.mechanics.links.UR5_TUBES`
    on joints 2 and 3 by default; for another robot the same section with the length
    between the joint origins), S^x the sensor's reading per TCP twist [δp; δθ]
    (point s moves by δp + δθ × r_b), e^λ a factor on the tube's compliance (1/EI).

Nuisance terms (any model; ``nuisance=("loads", "drift", "fixture")``)
    ``loads``: a factor per load application (experiment) c_e ~ LogNormal(0, 0.03²)
    multiplying the load (a pull over a pulley loses a few percent, a hanging mass is
    known to ~1 %), on top of the per-load-case ``load_scale_sd``.
    ``drift``: a per sensor channel (sensor, component) offset and linear trend in the
    experiment order t ∈ [0, 1], y += σ_s (a + b t), a, b ~ N(0, 3²) (weak: a baseline
    that drifts between the unloaded and loaded reading adds rate × Δt to each
    reading).
    ``fixture``: the hand-measured sensor geometry (tool offsets, wire anchors, dial
    axes) is off by δg ~ N(0, tol²); linearised, y += Σ_j Σ_p ∂H_ij/∂g_p x_j δg_p
    (exact in x), tolerances ``offset_sd`` = 2 mm, ``anchor_sd`` = 3 mm, ``axis_sd`` =
    0.01 rad by default (each ≥ 0; 0 = the geometry is exact).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from stiffbayes.errors import ConfigurationError

__all__ = ["MODELS", "NUISANCE", "EXTRA_SITES", "HD_PRIOR", "FIXTURE_TOLERANCE", "check_model", "fixture_sd", "fixture_info", "hd_curve", "HD_SITES", "hd_prior_draws", "attach_model",
           "model_mean", "initial_values"]

MODELS = ("vjm", "hd", "links")
NUISANCE = ("loads", "drift", "fixture")
#: sample sites the models add (what a log-likelihood evaluation must be given)
EXTRA_SITES = ("hd_log_r1", "hd_log_r3", "hd_log_t1", "hd_log_t2", "link_log_scale", "load_factor", "drift_a", "drift_b",
               "fixture")
#: the hd model's catalogue priors (module docstring)
HD_PRIOR = {"k1_ratio": 0.65, "k3_ratio": 1.3, "ratio_sd": 0.3, "t_sd": 0.5, "big_k": 3.0e4, "t_big": (29.0, 108.0),
            "t_small": (7.0, 25.0)}
LINK_LOG_SD = 0.5
LOAD_FACTOR_SD = 0.03
DRIFT_SD = 3.0
FIXTURE_TOLERANCE = {"offset_sd": 0.002, "anchor_sd": 0.003, "axis_sd": 0.01}


def check_model(model, nuisance=(), hd_ratios=None, fixture_tolerance=None, links=None):
    """Refuse an unknown model, nuisance term, a K1 > K3 curve or a negative tolerance (one line).

    Returns the normalised ``(model, nuisance tuple)``.
    """
    if model not in MODELS:
        raise ConfigurationError(f"argument 'model': must be one of {', '.join(MODELS)}, got {model!r}")
    if isinstance(nuisance, str):
        nuisance = tuple(s.strip() for s in nuisance.split(",") if s.strip())
    nuisance = tuple(nuisance or ())
    for term in nuisance:
        if term not in NUISANCE:
            raise ConfigurationError(f"argument 'nuisance': unknown term {term!r} (known: {', '.join(NUISANCE)})")
    nuisance = tuple(t for t in NUISANCE if t in nuisance)
    if hd_ratios is not None:
        r = tuple(float(v) for v in hd_ratios)
        if len(r) != 2 or not all(math.isfinite(v) and v > 0 for v in r):
            raise ConfigurationError(f"argument 'hd_ratios': expected two positive numbers K1/K2, K3/K2, got {hd_ratios!r}")
        if r[0] > r[1]:
            raise ConfigurationError(f"argument 'hd_ratios': a curve with K1 > K3 (K1/K2 = {r[0]:g} > K3/K2 = {r[1]:g}); "
                                     "the harmonic drive stiffens with torque, K1 <= K2 <= K3")
    for key, v in dict(fixture_tolerance or {}).items():
        if key not in FIXTURE_TOLERANCE:
            raise ConfigurationError(f"argument 'fixture_tolerance': unknown key {key!r} (known: {', '.join(FIXTURE_TOLERANCE)})")
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
            raise ConfigurationError(f"argument 'fixture_tolerance': {key} must be a number >= 0, got {v!r}")
    if links is not None:
        for j in links:
            if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or j < 1:
                raise ConfigurationError(f"argument 'links': joints are integers >= 1, got {j!r}")
    return model, nuisance


# ------------------------------------------------------------------ precompute
def _sensor_twist_matrix(robot, sensor, q):
    """S^x(q) (m, 6): the sensor's reading per TCP twist [δp; δθ] (module docstring)."""
    from stiffbayes.kinematics.chain import fk
    from stiffbayes.mechanics.sensors import DialGauge, JointEncoders, PointTracker, PoseTracker, WirePotentiometer
    from stiffbayes.mechanics.links import _skew

    if isinstance(sensor, JointEncoders):
        return np.zeros((sensor.n_components, 6))
    t = np.asarray(fk(robot, q))
    r_b = t[:3, :3] @ np.asarray(sensor.offset_tool)
    pt = np.hstack([np.eye(3), -np.asarray(_skew(jnp.asarray(r_b)))])
    if isinstance(sensor, PointTracker):
        return pt
    if isinstance(sensor, PoseTracker):
        return np.vstack([pt, np.hstack([np.zeros((3, 3)), np.eye(3)])])
    if isinstance(sensor, WirePotentiometer):
        d = t[:3, 3] + r_b - np.asarray(sensor.anchor_base)
        return (d / np.linalg.norm(d)) @ pt[None]
    if isinstance(sensor, DialGauge):
        return np.asarray(sensor.axis_base) @ pt[None]
    raise ConfigurationError(f"model 'links': unknown sensor type {type(sensor).__name__}")


def _default_links(robot, joints=None):
    """joint -> Tube: the assumed UR5 tubes (module docstring)."""
    from stiffbayes.kinematics.chain import joint_frames
    from stiffbayes.mechanics.links import UR5_TUBES, Tube

    joints = tuple(joints) if joints else tuple(UR5_TUBES)
    n = robot.n_joints
    frames = np.asarray(joint_frames(robot, np.zeros(n)))
    out = {}
    for j in joints:
        if not 1 <= j < n:
            raise ConfigurationError(f"model 'links': joint {j} carries no link of {robot.name!r} (joints 1..{n - 1})")
        base = UR5_TUBES.get(j, UR5_TUBES[2])
        length = float(base.length) if (robot.name.lower().startswith("ur5") and j in UR5_TUBES) else \
            float(np.linalg.norm(frames[j, :3, 3] - frames[j - 1, :3, 3]))
        if length <= 0:
            raise ConfigurationError(f"model 'links': joint {j}'s link of {robot.name!r} has no length")
        out[int(j)] = Tube(float(base.outer_d), float(base.inner_d), length, float(base.e), float(base.nu))
    return out


def _geometry_params(sensor, tol):
    """(sd,) of the fixture parameters of one sensor (offset, then anchor or axis), and a setter g -> sensor."""
    from stiffbayes.mechanics.sensor_geometry import geometry_size, with_geometry
    from stiffbayes.mechanics.sensors import WirePotentiometer

    size = geometry_size(sensor)
    sd = [tol["offset_sd"]] * min(size, 3)
    if size == 6:
        sd += [tol["anchor_sd" if isinstance(sensor, WirePotentiometer) else "axis_sd"]] * 3
    return np.asarray(sd, np.float64), lambda g: with_geometry(sensor, g)


def fixture_info(design, nuisance) -> dict:
    """``{"fixture_sd": [...]}`` for a posterior's info when the fit has the ``fixture`` term (else {}).

    The fit samples z ~ N(0, 1) per geometry parameter; δg = sd · z (what the design
    marginalises: :meth:`stiffbayes.inference.posterior.Posterior.fixture_draws`).
    """
    if "fixture" not in tuple(nuisance) or not design.extra or "fixture_sd" not in design.extra:
        return {}
    return {"fixture_sd": [float(v) for v in np.asarray(design.extra["fixture_sd"])]}


def fixture_sd(sensors: dict, fixture_tolerance=None) -> np.ndarray:
    """sd (p,) of every fixture parameter of the sensors, in the sensors' order (the ``fixture`` site)."""
    tol = dict(FIXTURE_TOLERANCE, **dict(fixture_tolerance or {}))
    sds = [_geometry_params(s, tol)[0] for s in sensors.values()]
    return np.concatenate(sds) if sds else np.zeros(0)


def _hd_prior_means(robot, hd_ratios=None) -> tuple[np.ndarray, np.ndarray]:
    """Prior medians of the hd curve: (log K1/K2, log K3/K2) (2,) and (log T1, log T2) (2, n) (module docstring)."""
    big = np.asarray(robot.nominal_stiffness) >= HD_PRIOR["big_k"]
    r = tuple(hd_ratios) if hd_ratios is not None else (HD_PRIOR["k1_ratio"], HD_PRIOR["k3_ratio"])
    t = np.stack([np.where(big, HD_PRIOR["t_big"][i], HD_PRIOR["t_small"][i]) for i in range(2)])
    return np.array([math.log(r[0]), math.log(r[1])]), np.log(t)


def hd_prior_draws(robot, num_draws: int, rng, hd_ratios=None) -> np.ndarray:
    """Draws (S, 4, n) of the hd curve's parameters from their priors (sites :data:`HD_SITES`)."""
    r_mu, t_mu = _hd_prior_means(robot, hd_ratios)
    n = robot.n_joints
    mu = np.stack([np.full(n, r_mu[0]), np.full(n, r_mu[1]), t_mu[0], t_mu[1]])
    sd = np.array([HD_PRIOR["ratio_sd"], HD_PRIOR["ratio_sd"], HD_PRIOR["t_sd"], HD_PRIOR["t_sd"]])[:, None]
    return mu[None] + sd[None] * rng.standard_normal((int(num_draws), len(HD_SITES), n))


def attach_model(design, arrays, sensors, *, model="vjm", nuisance=(), links=None, fixture_tolerance=None, hd_ratios=None):
    """The design with the per-reading arrays of ``model`` and ``nuisance`` in ``Design.extra``.

    ``arrays`` is the data set's :class:`~stiffbayes.data.table.DesignArrays` (poses, wrenches,
    experiment/sensor/component of each row), ``sensors`` name -> sensor model. A vjm
    design without nuisance is returned as it is.
    """
    import dataclasses

    from stiffbayes.mechanics.elastostatics import gravity_torques, joint_torques
    from stiffbayes.mechanics.sensors import design_matrix, sensor_jacobian

    model, nuisance = check_model(model, nuisance, hd_ratios, fixture_tolerance, links)
    if model == "vjm" and not nuisance:
        return design
    robot = design.robot
    n, mp = robot.n_joints, design.n_padded
    q = np.asarray(arrays.q, np.float64)
    wrench = np.asarray(arrays.wrench, np.float64)
    exp = np.asarray(arrays.experiment, np.int64)
    sens = np.asarray(arrays.sensor, np.int64)
    comp = np.asarray(arrays.component, np.int64)
    m = exp.shape[0]
    names = list(arrays.sensor_names)
    extra = {}

    def rows(a, tail=()):
        out = np.zeros((mp,) + tuple(tail))
        out[:m] = a
        return jnp.asarray(out)

    if model == "hd":
        S = np.zeros((m, n))
        for si, nm in enumerate(names):
            r = np.flatnonzero(sens == si)
            if r.size:
                jac = np.asarray(sensor_jacobian(robot, sensors[nm], q[exp[r]]))  # (r, m_s, n)
                S[r] = jac[np.arange(r.size), comp[r]]
        extra["S"] = rows(S, (n,))
        extra["tau_g"] = rows(np.asarray(gravity_torques(robot, q))[exp], (n,))
        extra["tau_w"] = rows(np.asarray(joint_torques(robot, q, wrench))[exp], (n,))
        r_mu, t_mu = _hd_prior_means(robot, hd_ratios)
        extra["hd_r_mu"], extra["hd_t_mu"] = jnp.asarray(r_mu), jnp.asarray(t_mu)
    if model == "links":
        from stiffbayes.mechanics.links import link_tcp_compliance

        tubes = _default_links(robot, links)
        A = np.zeros((m, len(tubes)))
        sx = {}  # (experiment, sensor) -> S^x
        for i in range(m):
            if (exp[i], sens[i]) not in sx:
                sx[exp[i], sens[i]] = _sensor_twist_matrix(robot, sensors[names[sens[i]]], q[exp[i]])
        for li, (j, tube) in enumerate(tubes.items()):
            c = np.asarray(link_tcp_compliance(robot, jnp.asarray(q), {j: tube}))  # (E, 6, 6)
            tw = np.einsum("eij,ej->ei", c, wrench)  # TCP twist per unit factor
            A[:, li] = [sx[exp[i], sens[i]][comp[i]] @ tw[exp[i]] for i in range(m)]
        extra["A_links"] = rows(A, (len(tubes),))
    n_exp = int(exp.max()) + 1 if m else 1
    if "loads" in nuisance:
        e_pad = max(4, 1 << (n_exp - 1).bit_length())
        extra["exp_mask"] = jnp.asarray(np.arange(e_pad) < n_exp)
    if "drift" in nuisance:
        key = sens * 64 + comp
        uniq, chan = np.unique(key, return_inverse=True)
        c_pad = max(4, 1 << (len(uniq) - 1).bit_length())
        sig = np.asarray(design.sigma)[:m]
        scale = np.ones(c_pad)
        for ci in range(len(uniq)):
            s = sig[chan == ci]
            v = np.asarray(arrays.value)[chan == ci]
            scale[ci] = float(np.median(s)) if np.all(np.asarray(design.sigma_known)[:m][chan == ci]) else float(np.std(v) + 1e-12)
        extra["channel"] = jnp.asarray(np.concatenate([chan, np.zeros(mp - m, np.int64)]).astype(np.int32))
        extra["channel_scale"] = jnp.asarray(scale)
        extra["drift_t"] = rows(exp / max(n_exp - 1, 1))
    if "fixture" in nuisance:
        tol = dict(FIXTURE_TOLERANCE, **dict(fixture_tolerance or {}))
        sds, blocks = [], []
        for nm in names:
            sd, setter = _geometry_params(sensors[nm], tol)
            blocks.append((len(sds) and sum(len(s) for s in sds), setter, sd.size))
            sds.append(sd)
        sd_all = np.concatenate(sds) if sds else np.zeros(0)
        dH = np.zeros((m, n, max(sd_all.size, 1)))
        for si, nm in enumerate(names):
            start, setter, size = blocks[si]
            r = np.flatnonzero(sens == si)
            if r.size == 0 or size == 0:
                continue
            f = lambda g, setter=setter, r=r: design_matrix(robot, setter(g), jnp.asarray(q[exp[r]]), jnp.asarray(wrench[exp[r]]))
            jac = np.asarray(jax.jacfwd(f)(jnp.zeros(size)))  # (r, m_s, n, size)
            dH[r, :, start:start + size] = jac[np.arange(r.size), comp[r]]
        extra["dH"] = rows(dH, dH.shape[1:])
        extra["fixture_sd"] = jnp.asarray(sd_all if sd_all.size else np.zeros(1))
    return dataclasses.replace(design, extra=extra)


# ------------------------------------------------------------------ the model
def hd_curve(log_k, r1, r3, t1, t2):
    """The hd model's three-slope curve of its parameters (module docstring), broadcast; traceable.

    K2 = e^{log k}, K1 = K2 e^{r1}, K3 = K2 e^{r3}, T1 = e^{t1}, T2 = e^{t2}, width T1/10:
    what :func:`stiffbayes.mechanics.joints.hd_deflection` takes (without its value checks).
    """
    k2 = jnp.exp(log_k)
    return SimpleNamespace(k1=k2 * jnp.exp(r1), k2=k2, k3=k2 * jnp.exp(r3), t1=jnp.exp(t1), t2=jnp.exp(t2), width=0.1 * jnp.exp(t1))


#: the hd model's sites besides log k, in the order the design stacks them (θ, then these)
HD_SITES = ("hd_log_r1", "hd_log_r3", "hd_log_t1", "hd_log_t2")


def model_mean(design, log_k, load_scale, *, model="vjm", nuisance=()):
    """Noise-free readings (M,) of ``model`` with its nuisance terms; samples their sites (numpyro)."""
    import numpyro  # numpyro only where a model is traced (a warm process loads programs)
    import numpyro.distributions as dist

    ex = design.extra or {}
    x = jnp.exp(-log_k)
    c = jnp.ones(design.value.shape[0]) if load_scale is None else load_scale[design.load_case]
    if "loads" in nuisance:
        e = ex["exp_mask"].shape[0]
        lf = numpyro.sample("load_factor", dist.LogNormal(0.0, LOAD_FACTOR_SD).expand([e]).to_event(1))
        c = c * lf[jnp.clip(design.experiment, 0, e - 1)]
    if model == "hd":
        n = log_k.shape[0]
        rs = HD_PRIOR["ratio_sd"]
        r1 = numpyro.sample("hd_log_r1", dist.Normal(ex["hd_r_mu"][0] * jnp.ones(n), rs).to_event(1))
        r3 = numpyro.sample("hd_log_r3", dist.Normal(ex["hd_r_mu"][1] * jnp.ones(n), rs).to_event(1))
        t1 = numpyro.sample("hd_log_t1", dist.Normal(ex["hd_t_mu"][0], HD_PRIOR["t_sd"]).to_event(1))
        t2 = numpyro.sample("hd_log_t2", dist.Normal(ex["hd_t_mu"][1], HD_PRIOR["t_sd"]).to_event(1))
        from stiffbayes.mechanics.joints import hd_differential

        dphi = hd_differential(hd_curve(log_k, r1, r3, t1, t2), ex["tau_g"], c[:, None] * ex["tau_w"])
        mean = jnp.sum(ex["S"] * dphi, axis=1)
    else:
        mean = c * (design.H @ x)
    if model == "links":
        nl = ex["A_links"].shape[1]
        lam = numpyro.sample("link_log_scale", dist.Normal(jnp.zeros(nl), LINK_LOG_SD).to_event(1))
        mean = mean + c * (ex["A_links"] @ jnp.exp(lam))
    if "drift" in nuisance:
        nc = ex["channel_scale"].shape[0]
        a = numpyro.sample("drift_a", dist.Normal(jnp.zeros(nc), DRIFT_SD).to_event(1))
        b = numpyro.sample("drift_b", dist.Normal(jnp.zeros(nc), DRIFT_SD).to_event(1))
        ch = ex["channel"]
        mean = mean + ex["channel_scale"][ch] * (a[ch] + b[ch] * ex["drift_t"])
    if "fixture" in nuisance:
        p = ex["fixture_sd"].shape[0]
        z = numpyro.sample("fixture", dist.Normal(jnp.zeros(p), 1.0).to_event(1))
        mean = mean + c * jnp.einsum("mnp,n,p->m", ex["dH"], x, ex["fixture_sd"] * z)
    return mean


def initial_values(design, model="vjm", nuisance=()) -> dict:
    """Unconstrained starting values of the sites the model adds (their prior medians)."""
    ex = design.extra or {}
    out = {}
    n = design.n_joints
    if model == "hd":
        out["hd_log_r1"] = np.full(n, float(ex["hd_r_mu"][0]))
        out["hd_log_r3"] = np.full(n, float(ex["hd_r_mu"][1]))
        out["hd_log_t1"] = np.asarray(ex["hd_t_mu"][0])
        out["hd_log_t2"] = np.asarray(ex["hd_t_mu"][1])
    if model == "links":
        out["link_log_scale"] = np.zeros(ex["A_links"].shape[1])
    if "loads" in nuisance:
        out["load_factor"] = np.zeros(ex["exp_mask"].shape[0])
    if "drift" in nuisance:
        out["drift_a"] = np.zeros(ex["channel_scale"].shape[0])
        out["drift_b"] = np.zeros(ex["channel_scale"].shape[0])
    if "fixture" in nuisance:
        out["fixture"] = np.zeros(ex["fixture_sd"].shape[0])
    return out
