r"""The simulator's non-ideal effects: their table, its validation and the realistic set.

:class:`stiffbayes.hardware.sim.SimulatedRobot` takes ``effects``, a dict (the effect
keys of a campaign's ``[simulation]`` table, or ``stiffbayes simulate --realistic``).
Each effect is off unless named; with none the simulator is the ideal one, bit for bit.

======================  ======================================================================
key                     meaning
======================  ======================================================================
``harmonic_drive``      table ``k1, k2, k3`` [Nm/rad], ``t1, t2`` [Nm], optional ``width`` [Nm]
                        (lists of n), or ``true`` for the realistic curve around ``k_true``:
                        the joints follow :func:`stiffbayes.mechanics.joints.hd_deflection`
``hysteresis``          table ``band`` [rad], ``torque`` [Nm, default 1] (lists of n), or ``true``: a
                        lost-motion band per joint (:func:`stiffbayes.mechanics.joints.play_step`)
``links``               list of tables ``{joint = j, outer_d, inner_d, length, e, nu}`` (an
                        Euler–Bernoulli tube carried by joint j) or ``{joint = j, compliance =
                        6x6}``, or ``true`` (the assumed UR5 tubes on joints 2 and 3)
``fixture``             table ``offset_sd`` [m] (tool-frame sensor offsets), ``anchor_sd`` [m]
                        (wire anchors), ``axis_sd`` [rad] (dial axes), ``load_offset_sd`` [m]
                        (where each load case hangs / pulls: the cantilever), and per sensor
                        name a sub-table with its own ``offset_sd`` / ``anchor_sd`` / ``axis_sd``:
                        the true geometry is drawn once per campaign, the estimator sees the
                        nominal one
``load_error_sd``       sd of ε in true force = nominal × (1 + ε), drawn per application
``pull_bias``           mean of ε for force pulls (a cable over a pulley loses to friction: < 0)
``pull_loss``           largest friction loss of a force pull: true force = nominal × (1 − λ),
                        λ ~ U(0, pull_loss) per application (e.g. 0.05: up to 5 % lost)
``load_case_error_sd``  sd of a load case's own calibration error ε_c (a hanging mass that
                        is not its label's mass), drawn once per load label: × (1 + ε_c)
``drift_per_s``         sd of each sensor component's baseline drift rate, in units of the
                        sensor's σ per second (drawn once per sensor); the simulated clock runs
                        ``move_time_s`` per move and ``load_time_s`` per load change
``outlier_rate``        probability that a reading carries a gross error
``outlier_sd``          its sd, in units of the sensor's σ
``move_time_s``         simulated seconds per move (default 10)
``load_time_s``         simulated seconds per load change (default 30)
======================  ======================================================================

Realistic set (:func:`realistic_effects`; magnitudes and where they come from)
    - harmonic drive: K2 = k_true, K1 = 0.65 K2, K3 = 1.3 K2 (so K1 ≈ K3/2, as in the
      catalogue curves); T1, T2 = 29, 108 Nm on joints whose nominal stiffness is
      ≥ 3e4 Nm/rad (the UR5's base, shoulder, elbow: size-32-class drives) and 7, 25 Nm
      on the others (wrists: size-20-class). Harmonic Drive CSF/HFUS catalogue tables
      give for sizes 20-32 (ratio ≥ 80) K1 ≈ 1.3e4-5.4e4 Nm/rad, T1 ≈ 7-29 Nm,
      T2 ≈ 25-108 Nm; the ratios K1:K2:K3 and the size per UR5 joint are assumptions.
      Smoothing width T1/10.
    - hysteresis: band 1 arc-min (2.91e-4 rad) on every joint (the catalogue's
      hysteresis loss / lost motion for these sizes), crossed over 4 % of the joint's
      rated torque (150 Nm big joints, 28 Nm wrists: 6 and 1.12 Nm) — an assumption.
    - links: aluminium tubes 0.090/0.082 m (outer/inner) on the upper arm (0.425 m) and
      forearm (0.392 m), :data:`stiffbayes.mechanics.links.UR5_TUBES` — an assumption (UR
      publishes no link geometry); for another robot the same section on joints 2-3
      with the lengths between the joint origins.
    - fixture: offset_sd = 2 mm, anchor_sd = 3 mm (measured by hand), axis_sd = 0.01 rad,
      load_offset_sd = 2 mm.
    - loads: load_error_sd = 0.01, pull_bias = -0.03 (a few percent lost over a pulley).
    - drift: 1e-3 σ/s (a 20 µm tracker drifts ~1.2 µm per minute; thermal, assumed).
    - outliers: 1 % of readings, 20 σ.
"""

from __future__ import annotations

import math

import numpy as np

from stiffbayes.errors import ConfigurationError

__all__ = ["EFFECT_KEYS", "effects_from_dict", "realistic_effects", "merge_effects", "ARCMIN"]

ARCMIN = math.pi / (180.0 * 60.0)
EFFECT_KEYS = ("harmonic_drive", "hysteresis", "links", "fixture", "load_error_sd", "pull_bias", "pull_loss",
               "load_case_error_sd", "drift_per_s", "outlier_rate", "outlier_sd", "move_time_s", "load_time_s")
_HD_KEYS = ("k1", "k2", "k3", "t1", "t2", "width")
_FIXTURE_SDS = ("offset_sd", "anchor_sd", "axis_sd")
_TUBE_KEYS = {"joint", "outer_d", "inner_d", "length", "e", "nu"}


def _num(v, key, where, *, lo=None, strict=False, hi=None):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise ConfigurationError(f"{where}: key {key!r} must be a finite number, got {v!r}")
    v = float(v)
    if lo is not None and (v <= lo if strict else v < lo):
        raise ConfigurationError(f"{where}: key {key!r} must be {'>' if strict else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise ConfigurationError(f"{where}: key {key!r} must be <= {hi:g}, got {v:g}")
    return v


def _per_joint(v, key, where, n):
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v] * n
    ok = isinstance(v, (list, tuple, np.ndarray)) and len(v) == n
    if ok:
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            ok = False
    if not ok or a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ConfigurationError(f"{where}: key {key!r} must be a list of {n} finite numbers (one per joint), got {v!r}")
    return a


def _big_joints(k_nominal) -> np.ndarray:
    return np.asarray(k_nominal, dtype=np.float64) >= 3.0e4


def realistic_effects(robot, k_true) -> dict:
    """The documented realistic set (module docstring) for ``robot`` around ``k_true``, normalised."""
    k = np.asarray(k_true, dtype=np.float64)
    big = _big_joints(robot.nominal_stiffness)
    t1, t2 = np.where(big, 29.0, 7.0), np.where(big, 108.0, 25.0)
    rated = np.where(big, 150.0, 28.0)
    raw = {
        "harmonic_drive": {"k1": list(0.65 * k), "k2": list(k), "k3": list(1.3 * k), "t1": list(t1), "t2": list(t2)},
        "hysteresis": {"band": [ARCMIN] * robot.n_joints, "torque": list(0.04 * rated)},
        "links": True,
        "fixture": {"offset_sd": 0.002, "anchor_sd": 0.003, "axis_sd": 0.01, "load_offset_sd": 0.002},
        "load_error_sd": 0.01, "pull_bias": -0.03, "drift_per_s": 1e-3, "outlier_rate": 0.01, "outlier_sd": 20.0,
    }
    return effects_from_dict(raw, robot, k, "realistic effects")


def _default_links(robot) -> list:
    from stiffbayes.kinematics.chain import joint_frames
    from stiffbayes.mechanics.links import UR5_TUBES

    if robot.n_joints < 4:
        raise ConfigurationError(f"links = true needs at least 4 joints ({robot.name!r} has {robot.n_joints}); give [[simulation.links]] tables")
    frames = np.asarray(joint_frames(robot, np.zeros(robot.n_joints)))
    out = []
    for j, tube in UR5_TUBES.items():
        length = float(tube.length) if robot.name.lower().startswith("ur5") else float(np.linalg.norm(frames[j, :3, 3] - frames[j - 1, :3, 3]))
        if length <= 0:
            raise ConfigurationError(f"links = true: joint {j}'s link of {robot.name!r} has no length; give [[simulation.links]] tables")
        out.append({"joint": j, "outer_d": float(tube.outer_d), "inner_d": float(tube.inner_d), "length": length,
                    "e": float(tube.e), "nu": float(tube.nu)})
    return out


def _links(v, robot, where) -> list:
    from stiffbayes.mechanics.links import Tube

    if v is True:
        return _default_links(robot)
    if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
        raise ConfigurationError(f"{where}: key 'links' must be true or a list of tables ([[simulation.links]] joint = j, ...)")
    out, seen = [], set()
    n = robot.n_joints
    for i, t in enumerate(v):
        w = f"{where} links[{i}]"
        j = t.get("joint")
        if isinstance(j, bool) or not isinstance(j, int) or not 1 <= j <= n:
            raise ConfigurationError(f"{w}: key 'joint' must be an integer in 1..{n}, got {j!r}")
        if j in seen:
            raise ConfigurationError(f"{w}: key 'joint': joint {j} has two links")
        seen.add(j)
        if "compliance" in t:
            extra = sorted(set(t) - {"joint", "compliance"})
            if extra:
                raise ConfigurationError(f"{w}: unknown key {extra[0]!r} (a compliance link has joint, compliance)")
            try:
                c = np.asarray(t["compliance"], dtype=np.float64)
            except (TypeError, ValueError):
                c = None
            if c is None or c.shape != (6, 6) or not np.all(np.isfinite(c)):
                raise ConfigurationError(f"{w}: key 'compliance' must be a 6x6 table of numbers [m/N, rad/Nm]")
            if not np.allclose(c, c.T, rtol=1e-9, atol=0.0) or np.min(np.linalg.eigvalsh(0.5 * (c + c.T))) < 0:
                raise ConfigurationError(f"{w}: key 'compliance' must be symmetric positive semi-definite")
            out.append({"joint": j, "compliance": c.tolist()})
            continue
        extra = sorted(set(t) - _TUBE_KEYS)
        if extra:
            raise ConfigurationError(f"{w}: unknown key {extra[0]!r} (known: {', '.join(sorted(_TUBE_KEYS))}, or compliance)")
        missing = [k for k in ("outer_d", "inner_d", "length") if k not in t]
        if missing:
            raise ConfigurationError(f"{w}: missing key {missing[0]!r}")
        d = {"joint": j, "outer_d": _num(t["outer_d"], "outer_d", w, lo=0, strict=True), "inner_d": _num(t["inner_d"], "inner_d", w, lo=0),
             "length": _num(t["length"], "length", w, lo=0, strict=True), "e": _num(t.get("e", 70.0e9), "e", w, lo=0, strict=True),
             "nu": _num(t.get("nu", 0.33), "nu", w)}
        try:
            Tube(d["outer_d"], d["inner_d"], d["length"], d["e"], d["nu"])
        except ConfigurationError as exc:
            raise ConfigurationError(f"{w}: {str(exc).split(': ', 1)[-1].replace('argument', 'key')}") from None
        out.append(d)
    return out


def _fixture(v, where) -> dict:
    if not isinstance(v, dict):
        raise ConfigurationError(f"{where}: key 'fixture' must be a table")
    out = {}
    for key, val in v.items():
        if isinstance(val, dict):  # one sensor's own tolerances
            extra = sorted(set(val) - set(_FIXTURE_SDS))
            if extra:
                raise ConfigurationError(f"{where}: unknown key 'fixture.{key}.{extra[0]}' (known: {', '.join(_FIXTURE_SDS)})")
            out[str(key)] = {k: _num(x, f"fixture.{key}.{k}", where, lo=0) for k, x in val.items()}
        elif key in _FIXTURE_SDS or key == "load_offset_sd":
            out[key] = _num(val, f"fixture.{key}", where, lo=0)
        else:
            raise ConfigurationError(f"{where}: unknown key 'fixture.{key}' (known: {', '.join(_FIXTURE_SDS)}, load_offset_sd, "
                                     "or a table per sensor name)")
    return out


def merge_effects(base: dict, over: dict) -> dict:
    """``base`` with the effects of ``over`` put over it (normalised tables; the
    ``fixture`` tables merge key by key, every other effect is replaced whole)."""
    out = dict(base)
    for key, v in over.items():
        out[key] = {**out.get(key, {}), **v} if key == "fixture" else v
    return out


def effects_from_dict(d, robot, k_true, where: str = "argument 'effects'") -> dict:
    """Validate the effects table (module docstring) and normalise it to a JSON-ready dict.

    ``true`` shorthands are resolved (with ``k_true`` [Nm/rad] for the harmonic drive),
    so that the result rebuilds the same simulator (it is what a campaign store keeps).
    Idempotent. Raises a one-line ConfigurationError naming ``where`` and the key.
    """
    from stiffbayes.mechanics.joints import HarmonicDrive, LostMotion

    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ConfigurationError(f"{where}: expected a table of effects, got {type(d).__name__}")
    unknown = sorted(set(d) - set(EFFECT_KEYS))
    if unknown:
        raise ConfigurationError(f"{where}: unknown effect key {unknown[0]!r} (known: {', '.join(EFFECT_KEYS)})")
    n = robot.n_joints
    real = None
    out: dict = {}
    for key, v in d.items():
        if v is False or v is None:
            continue
        if key in ("harmonic_drive", "hysteresis", "fixture") and v is True:
            real = real or realistic_effects(robot, k_true)
            out[key] = real[key]
            continue
        if key == "harmonic_drive":
            if not isinstance(v, dict):
                raise ConfigurationError(f"{where}: key 'harmonic_drive' must be true or a table (k1, k2, k3, t1, t2[, width])")
            extra = sorted(set(v) - set(_HD_KEYS))
            if extra:
                raise ConfigurationError(f"{where}: unknown key 'harmonic_drive.{extra[0]}' (known: {', '.join(_HD_KEYS)})")
            missing = [k for k in _HD_KEYS[:5] if k not in v]
            if missing:
                raise ConfigurationError(f"{where}: missing key 'harmonic_drive.{missing[0]}'")
            arrs = {k: _per_joint(v[k], f"harmonic_drive.{k}", where, n) for k in v}
            try:
                hd = HarmonicDrive(*(arrs[k] for k in _HD_KEYS[:5]), width=arrs.get("width"))
            except ConfigurationError as exc:
                msg = str(exc).split(": ", 1)[-1].replace("argument '", "key 'harmonic_drive.")
                raise ConfigurationError(f"{where}: {msg}") from None
            out[key] = hd.to_dict()
        elif key == "hysteresis":
            if not isinstance(v, dict):
                raise ConfigurationError(f"{where}: key 'hysteresis' must be true or a table (band [rad], torque [Nm])")
            extra = sorted(set(v) - {"band", "torque"})
            if extra:
                raise ConfigurationError(f"{where}: unknown key 'hysteresis.{extra[0]}' (known: band, torque)")
            if "band" not in v:
                raise ConfigurationError(f"{where}: missing key 'hysteresis.band' [rad]")
            band = _per_joint(v["band"], "hysteresis.band", where, n)
            torque = _per_joint(v.get("torque", 1.0), "hysteresis.torque", where, n)
            try:
                lm = LostMotion(band, torque)
            except ConfigurationError as exc:
                msg = str(exc).split(": ", 1)[-1].replace("argument '", "key 'hysteresis.")
                raise ConfigurationError(f"{where}: {msg}") from None
            out[key] = lm.to_dict()
        elif key == "links":
            out[key] = _links(v, robot, where)
        elif key == "fixture":
            out[key] = _fixture(v, where)
        elif key == "pull_bias":
            out[key] = _num(v, key, where, lo=-0.5, hi=0.5)
        elif key == "pull_loss":
            out[key] = _num(v, key, where, lo=0, hi=0.5)
        elif key == "outlier_rate":
            out[key] = _num(v, key, where, lo=0, hi=1)
        else:  # sds, drift, times
            out[key] = _num(v, key, where, lo=0)
    return out
