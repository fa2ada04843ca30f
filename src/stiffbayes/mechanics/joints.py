r"""Joints that are not ideal springs: the harmonic drive's three-slope curve and lost motion.

Pure JAX on pytrees (``equinox.Module``), batched over leading dimensions and usable
inside ``jit`` / ``vmap`` / ``grad`` and numpyro models (per-joint parameter arrays may
be traced; value checks run only on concrete input).

Three-slope compliance (Harmonic Drive catalogue curve)
    The catalogue gives a joint's torsion angle φ under a torque τ as three straight
    segments of stiffness K1 ≤ K2 ≤ K3 split at 0 < T1 < T2 (odd in τ):

    .. math:: \phi_0(\tau) = \begin{cases}
              \tau/K_1 & |\tau| \le T_1\\
              \operatorname{sgn}\tau\,[T_1/K_1 + (|\tau|-T_1)/K_2] & T_1 < |\tau| \le T_2\\
              \operatorname{sgn}\tau\,[T_1/K_1 + (T_2-T_1)/K_2 + (|\tau|-T_2)/K_3] & |\tau| > T_2
              \end{cases}

    which is exactly :math:`\phi_0(\tau) = \tau/K_3 + (1/K_2 - 1/K_3)\,\mathrm{clip}(\tau, \pm T_2)
    + (1/K_1 - 1/K_2)\,\mathrm{clip}(\tau, \pm T_1)`. :func:`hd_deflection` smooths each
    clip with a softplus of width w [Nm]:

    .. math:: c_w(\tau; T) = \tau - w\,\mathrm{sp}\!\left(\frac{\tau - T}{w}\right)
              + w\,\mathrm{sp}\!\left(\frac{-\tau - T}{w}\right), \qquad \mathrm{sp}(x) = \log(1 + e^x)

    so φ is C^∞, odd (c_w(−τ) = −c_w(τ), φ(0) = 0) and strictly increasing:
    c_w' = 1 − s((τ−T)/w) − s((−τ−T)/w) ∈ (0, 1) (s the logistic sigmoid), hence
    φ' ∈ [1/K3, 1/K1]. Far from the breakpoints (|τ ∓ T_i| ≫ w) the slopes are 1/K1,
    1/K2, 1/K3 to within e^{−|τ ∓ T_i|/w}. The default width is w = T1/10 per joint.
    K1 = K2 = K3 = k gives φ(τ) = τ/k exactly (the ideal spring).

Lost motion (play operator)
    A hysteresis / lost-motion band of full width b [rad] per joint, crossed over a
    torque swing Δ [Nm] after every reversal. The state p [Nm] is the output of the
    classical play (backlash) operator of half-width r = Δ/2 driven by the joint
    torque,

    .. math:: p_k = \min\!\big(\tau_k + r,\ \max(\tau_k - r,\ p_{k-1})\big),

    and the extra link-side rotation is :math:`u_k = (b/2)\,\mathrm{clip}(p_k / r, -1, 1)`.
    Loaded past +Δ the joint sits at +b/2; unloaded back to 0 it stays at +b/2 (the
    catalogue's "hysteresis loss"); a torque of −Δ carries it to −b/2. The reading at
    zero torque therefore depends on the way in (the sign of the last excursion), and
    a load that does not reverse the torque (a gravity-preloaded joint) meets no play.
    :func:`play_step` is the pure step ``(state, tau) -> (state, dq_extra)``;
    :func:`play_history` runs it over a sequence (``jax.lax.scan``).

Forward value of an experiment (what a harmonic-drive inference model evaluates)
    With the gravity torques τ_g(q) and the load's Jᵀw, the joint deflection of a
    loaded-minus-unloaded reading is, to first order in the small deflections,
    φ(τ_g + Jᵀw) − φ(τ_g) (:func:`hd_differential`), and the reading is S(q) times it.

Exact equilibrium (the simulator)
    :func:`deflection_exact_hd` solves δq = φ(τ(q + δq + u)) with τ(q) = J(q)ᵀ w(q) +
    τ_g(q) (the load re-evaluated at the deflected pose, as
    :func:`stiffbayes.mechanics.elastostatics.deflection_exact`) for a given lost-motion
    offset u, by Newton's method (optimistix).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from stiffbayes._validate import is_traced
from stiffbayes.errors import ConfigurationError
from stiffbayes.kinematics.chain import fk, jacobian_base
from stiffbayes.mechanics.elastostatics import gravity_torques
from stiffbayes.mechanics.loads import force_and_offset, wrench_from_pose

__all__ = [
    "HarmonicDrive",
    "LostMotion",
    "hd_deflection",
    "hd_compliance",
    "hd_differential",
    "play_step",
    "play_history",
    "deflection_exact_hd",
]

#: default softplus width of the breakpoints, as a fraction of T1
DEFAULT_WIDTH_FRACTION = 0.1


def _param(x, name, where, n=None):
    """Concrete check of a per-joint parameter array (finite, float64, shape (..., n))."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{where}: argument {name!r} is not numeric") from None
    if a.ndim == 0:
        a = a[None]
    if n is not None and a.shape[-1] not in (1, n):
        raise ConfigurationError(f"{where}: argument {name!r} must have {n} values (one per joint), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"{where}: argument {name!r} has a non-finite value")
    return a


def _first_bad(mask) -> int:
    return int(np.argmax(np.asarray(mask).reshape(-1))) + 1


class HarmonicDrive(eqx.Module):
    r"""Per-joint three-slope torque-deflection curve (module docstring), a pytree.

    Parameters
    ----------
    k1, k2, k3 : (..., n) stiffness of the three segments [Nm/rad], 0 < k1 ≤ k2 ≤ k3
    t1, t2 : (..., n) breakpoints [Nm], 0 < t1 < t2
    width : (..., n), optional, softplus width of the breakpoints [Nm], > 0
        (default t1/10)

    The arrays broadcast against each other; concrete values are checked (a one-line
    :class:`ConfigurationError` naming the argument and the joint), traced ones are not.
    """

    k1: jnp.ndarray
    k2: jnp.ndarray
    k3: jnp.ndarray
    t1: jnp.ndarray
    t2: jnp.ndarray
    width: jnp.ndarray

    def __init__(self, k1, k2, k3, t1, t2, width=None):
        args = (k1, k2, k3, t1, t2, width)
        if is_traced(args):
            self.k1, self.k2, self.k3, self.t1, self.t2 = (jnp.asarray(v, dtype=jnp.float64) for v in args[:5])
            self.width = DEFAULT_WIDTH_FRACTION * self.t1 if width is None else jnp.asarray(width, dtype=jnp.float64)
            return
        where = "HarmonicDrive"
        a = {nm: _param(v, nm, where) for nm, v in zip(("k1", "k2", "k3", "t1", "t2"), args[:5])}
        try:
            shape = np.broadcast_shapes(*(v.shape for v in a.values()))
        except ValueError:
            raise ConfigurationError(f"{where}: arguments k1, k2, k3, t1, t2 have shapes that do not broadcast") from None
        a = {nm: np.broadcast_to(v, shape) for nm, v in a.items()}
        if np.any(a["k1"] <= 0):
            raise ConfigurationError(f"{where}: argument 'k1' must be > 0 Nm/rad (joint {_first_bad(a['k1'] <= 0)})")
        for lo, hi in (("k1", "k2"), ("k2", "k3")):
            bad = a[lo] > a[hi]
            if np.any(bad):
                j = _first_bad(bad)
                raise ConfigurationError(
                    f"{where}: argument {lo!r} must be <= {hi!r} (k1 <= k2 <= k3; joint {j}: {lo} = {a[lo].reshape(-1)[j - 1]:.6g}, "
                    f"{hi} = {a[hi].reshape(-1)[j - 1]:.6g})")
        if np.any(a["t1"] <= 0):
            raise ConfigurationError(f"{where}: argument 't1' must be > 0 Nm (joint {_first_bad(a['t1'] <= 0)})")
        if np.any(a["t2"] <= a["t1"]):
            raise ConfigurationError(f"{where}: argument 't2' must be > 't1' (joint {_first_bad(a['t2'] <= a['t1'])})")
        if width is None:
            w = DEFAULT_WIDTH_FRACTION * a["t1"]
        else:
            w = np.broadcast_to(_param(width, "width", where), shape)
            if np.any(w <= 0):
                raise ConfigurationError(f"{where}: argument 'width' must be > 0 Nm (joint {_first_bad(w <= 0)})")
        self.k1, self.k2, self.k3, self.t1, self.t2 = (jnp.asarray(a[nm]) for nm in ("k1", "k2", "k3", "t1", "t2"))
        self.width = jnp.asarray(w)

    @classmethod
    def linear(cls, k):
        """The ideal spring of stiffness k as a curve (k1 = k2 = k3 = k; φ(τ) = τ/k exactly)."""
        k = jnp.asarray(k, dtype=jnp.float64)
        return cls(k, k, k, jnp.ones_like(k), 2.0 * jnp.ones_like(k))

    def to_dict(self) -> dict:
        """JSON-ready dict of lists (the ``[simulation.harmonic_drive]`` table)."""
        return {nm: [float(v) for v in np.asarray(getattr(self, nm)).reshape(-1)] for nm in ("k1", "k2", "k3", "t1", "t2", "width")}


def _smooth_clip(tau, t, w):
    # c_w(τ; T) = τ − w sp((τ−T)/w) + w sp((−τ−T)/w), odd, slope in (0, 1)
    return tau - w * jax.nn.softplus((tau - t) / w) + w * jax.nn.softplus((-tau - t) / w)


def _smooth_clip_slope(tau, t, w):
    return 1.0 - jax.nn.sigmoid((tau - t) / w) - jax.nn.sigmoid((-tau - t) / w)


def hd_deflection(hd: HarmonicDrive, tau):
    r"""Smoothed three-slope deflection φ(τ) [rad] of each joint, shape broadcast(τ, hd).

    .. math:: \phi(\tau) = \frac{\tau}{K_3} + \Big(\frac{1}{K_2} - \frac{1}{K_3}\Big) c_w(\tau; T_2)
              + \Big(\frac{1}{K_1} - \frac{1}{K_2}\Big) c_w(\tau; T_1)

    (module docstring: c_w the softplus-smoothed clip to [−T, T]). ``tau`` [Nm] is
    (..., n), the signed joint torque; odd, smooth, strictly increasing.
    """
    tau = jnp.asarray(tau, dtype=jnp.float64)
    return (tau / hd.k3 + (1.0 / hd.k2 - 1.0 / hd.k3) * _smooth_clip(tau, hd.t2, hd.width)
            + (1.0 / hd.k1 - 1.0 / hd.k2) * _smooth_clip(tau, hd.t1, hd.width))


def hd_compliance(hd: HarmonicDrive, tau):
    r"""Tangent compliance dφ/dτ [rad/Nm] of each joint (analytic), in [1/K3, 1/K1].

    .. math:: \phi'(\tau) = \frac{1}{K_3} + \Big(\frac{1}{K_2} - \frac{1}{K_3}\Big) c_w'(\tau; T_2)
              + \Big(\frac{1}{K_1} - \frac{1}{K_2}\Big) c_w'(\tau; T_1),
              \quad c_w' = 1 - s\big(\tfrac{\tau - T}{w}\big) - s\big(\tfrac{-\tau - T}{w}\big)

    Its inverse is the tangent stiffness a small load meets at a preload τ.
    """
    tau = jnp.asarray(tau, dtype=jnp.float64)
    return (1.0 / hd.k3 + (1.0 / hd.k2 - 1.0 / hd.k3) * _smooth_clip_slope(tau, hd.t2, hd.width)
            + (1.0 / hd.k1 - 1.0 / hd.k2) * _smooth_clip_slope(tau, hd.t1, hd.width))


def hd_differential(hd: HarmonicDrive, tau_preload, tau_load):
    r"""First-order differential joint deflection of a load at a preload: φ(τ_g + Δτ) − φ(τ_g).

    ``tau_preload`` (..., n) [Nm] is what the joint carries unloaded (gravity, τ_g(q)),
    ``tau_load`` (..., n) [Nm] what the load adds (J(q)ᵀ w). Tends to
    φ'(τ_g) Δτ for a small load (the tangent stiffness at the preload), and to Δτ/k
    for the ideal spring. A sensor's differential reading is S(q) times this.
    """
    tau_preload = jnp.asarray(tau_preload, dtype=jnp.float64)
    return hd_deflection(hd, tau_preload + jnp.asarray(tau_load, dtype=jnp.float64)) - hd_deflection(hd, tau_preload)


class LostMotion(eqx.Module):
    r"""Per-joint lost-motion band (module docstring), a pytree.

    Parameters
    ----------
    band : (..., n) full width b of the band [rad], >= 0 (b = 0: no play at that joint)
    torque : (..., n) torque swing Δ [Nm] over which the band is crossed after a
        reversal, > 0 (the play operator's half-width is r = Δ/2)
    """

    band: jnp.ndarray
    torque: jnp.ndarray

    def __init__(self, band, torque):
        if is_traced((band, torque)):
            self.band = jnp.asarray(band, dtype=jnp.float64)
            self.torque = jnp.asarray(torque, dtype=jnp.float64)
            return
        where = "LostMotion"
        b, t = _param(band, "band", where), _param(torque, "torque", where)
        if np.any(b < 0):
            raise ConfigurationError(f"{where}: argument 'band' must be >= 0 rad (joint {_first_bad(b < 0)})")
        if np.any(t <= 0):
            raise ConfigurationError(f"{where}: argument 'torque' must be > 0 Nm (joint {_first_bad(t <= 0)})")
        self.band, self.torque = jnp.asarray(b), jnp.asarray(t)

    def initial_state(self, tau0=None):
        """The virgin state p = τ0 (default 0): the joint sits in the middle of its band at τ0."""
        shape = jnp.broadcast_shapes(self.band.shape, self.torque.shape)
        return jnp.zeros(shape) if tau0 is None else jnp.broadcast_to(jnp.asarray(tau0, dtype=jnp.float64), shape)

    def to_dict(self) -> dict:
        """JSON-ready dict of lists (the ``[simulation.hysteresis]`` table)."""
        return {nm: [float(v) for v in np.asarray(getattr(self, nm)).reshape(-1)] for nm in ("band", "torque")}


def play_step(lm: LostMotion, state, tau):
    r"""One step of the play operator: ``(state, tau) -> (state, dq_extra)``.

    .. math:: p' = \min(\tau + r, \max(\tau - r, p)), \qquad
              u = \tfrac{b}{2}\,\mathrm{clip}(p'/r, -1, 1), \quad r = \Delta/2

    ``state`` p [Nm] and ``tau`` [Nm] are (..., n); returns the new state and the
    extra link-side rotation u [rad] (|u| ≤ b/2). Pure: the caller carries the state
    through the history of torques (:func:`play_history`).
    """
    r = 0.5 * lm.torque
    tau = jnp.asarray(tau, dtype=jnp.float64)
    p = jnp.minimum(tau + r, jnp.maximum(tau - r, jnp.asarray(state, dtype=jnp.float64)))
    return p, 0.5 * lm.band * jnp.clip(p / r, -1.0, 1.0)


def play_history(lm: LostMotion, state, taus):
    r"""Run :func:`play_step` over a sequence of torques ``taus`` (T, ..., n) from ``state``.

    Returns ``(final_state, dq_extra)`` with dq_extra of shape (T, ..., n).
    """
    return jax.lax.scan(lambda s, t: play_step(lm, s, t), jnp.asarray(state, dtype=jnp.float64), jnp.asarray(taus, dtype=jnp.float64))


# ---------------------------------------------------------------- exact equilibrium
def _torques(robot, q, force, point, gravity):
    tau = jacobian_base(robot, q).T @ wrench_from_pose(fk(robot, q), force, point)
    return tau + gravity_torques(robot, q) if gravity else tau


@functools.partial(jax.jit, static_argnames=("gravity", "rtol", "atol", "max_steps"))
def _hd_jit(robot, q, force, point, hd, offset, gravity, rtol, atol, max_steps):
    def residual(dq, _):
        return dq - hd_deflection(hd, _torques(robot, q + dq + offset, force, point, gravity))

    dq0 = hd_deflection(hd, _torques(robot, q + offset, force, point, gravity))
    sol = optx.root_find(residual, optx.Newton(rtol=rtol, atol=atol), dq0, max_steps=max_steps, throw=False)
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return sol.value, ok, _torques(robot, q + sol.value + offset, force, point, gravity)


def deflection_exact_hd(robot, q, load, hd: HarmonicDrive, *, offset=None, gravity=True,
                        rtol=1e-12, atol=1e-15, max_steps=64, return_torque=False):
    r"""Elastic joint deflection δq [rad] of a harmonic-drive arm at one motor-side pose q, (n,).

    Solves (module docstring)

    .. math:: \delta q = \phi\big(J(q')^T w(q') + \tau_g(q')\big), \qquad q' = q + \delta q + u

    by Newton's method (``optimistix.Newton``, residual in rad, started from φ(τ(q + u))),
    q' the link side and u = ``offset`` a lost-motion offset held fixed (default 0).
    ``load=None`` is the gravity-only sag; ``gravity=False`` drops τ_g. With
    ``hd = HarmonicDrive.linear(k)`` and u = 0 this is
    :func:`stiffbayes.mechanics.elastostatics.deflection_exact`. ``return_torque``:
    also return the joint torques τ(q') at the solution.

    Raises
    ------
    ConfigurationError
        when Newton does not converge (concrete input only).
    """
    n = robot.n_joints
    q = jnp.asarray(q, dtype=jnp.float64)
    if q.shape != (n,):
        raise ConfigurationError(f"argument 'q': expected shape ({n},), got {q.shape}")
    force, point = force_and_offset(robot, load)
    u = jnp.zeros(n) if offset is None else jnp.asarray(offset, dtype=jnp.float64)
    dq, ok, tau = _hd_jit(robot, q, force, point, hd, u, bool(gravity), float(rtol), float(atol), int(max_steps))
    if not is_traced((q, hd, u, force)) and not bool(ok):
        raise ConfigurationError("deflection_exact_hd: no static equilibrium found (joints too soft for the load and gravity?)")
    return (dq, tau) if return_torque else dq
