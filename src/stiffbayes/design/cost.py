r"""The rig's cost model: how long an experiment, a batch and a campaign take [s].

A lab pays per hour, not per experiment. The time of a campaign on a rig is made of

- moveJ motions, timed by UR's profile at the rig's speed and acceleration caps
  (:func:`stiffbayes.hardware.ur_pose.movej_time`, the one copy of the formula; the
  fake controller's ``MoveJ`` is its reference):
  T(D) = D/v + v/a if D >= v²/a, else 2·sqrt(D/a), D the largest joint travel;
- ``settle_s`` after every motion and after hanging a load (the arm and the mass stop
  swinging), ``unloaded_s`` per unloaded reading, ``dwell_s`` per loaded reading;
- a load change, ``load_change_s`` by default, or per pair of load states (``none``
  is the unloaded arm): hanging a second mass on the same hook is quicker than
  re-routing a cable over a pulley;
- ``overhead_s`` per experiment (storing, the posterior update, the next proposal).

The ``[cost]`` table of a rig TOML (every key optional)::

    [cost]
    settle_s = 2.0          # s after every motion and every load hung
    dwell_s = 2.0           # s per loaded reading
    unloaded_s = 2.0        # s per unloaded reading
    load_change_s = 60.0    # s per load change (the operator walks in, hangs or unhooks, confirms)
    overhead_s = 1.0        # s per experiment
    [cost.load_change]      # optional, per pair "from -> to" (load names, or none)
    "none -> mass_2500g_x45" = 45.0
    "pull_x_80N -> none" = 90.0

One experiment as the per-experiment loop runs it (move, read unloaded, hang, read
loaded, unhook) takes

.. math:: t_e = T(q_0, q) + s + u + c_{\varnothing l} + s + d + o + c_{l \varnothing}

and a *batch* of B poses under one load l, visited along the route r_1 … r_B
(unloaded readings on the way out, one load change, the loaded readings on the way
back, r_B … r_1):

.. math:: t_b = T(q_0, r_1) + s + 2\sum_{i<B} \big(T(r_i, r_{i+1}) + s\big)
          + B\,(u + d + o) + c_{\varnothing l} + s + c_{l \varnothing}

(s settle, u unloaded reading, d dwell, o overhead, c load change). Every function
here is pure over arrays (``xp`` = ``numpy`` or ``jax.numpy``; vmap-able with the latter).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from stiffbayes.errors import ConfigurationError
from stiffbayes.hardware.ur_pose import movej_time

__all__ = [
    "COST_KEYS",
    "CostModel",
    "cost_from_dict",
    "move_time",
    "change_time",
    "experiment_time",
    "batch_time",
    "marginal_time",
]

#: scalar keys of the ``[cost]`` table and their defaults [s]
COST_KEYS = {"settle_s": 2.0, "dwell_s": 2.0, "unloaded_s": 2.0, "load_change_s": 60.0, "overhead_s": 1.0}
#: the unloaded arm in ``[cost.load_change]`` pairs
NONE = "none"


@dataclasses.dataclass(frozen=True, eq=False)
class CostModel:
    """Times of a rig's steps (module docstring).

    Attributes
    ----------
    speed, acc : moveJ joint speed [rad/s] and acceleration [rad/s²] (the envelope's caps)
    settle_s, dwell_s, unloaded_s, load_change_s, overhead_s : [s]
    change : (L+1, L+1) load-change times [s], row = from, column = to, index L = unloaded
        (zero on the diagonal)
    load_names : the rig's load names (the order of ``change``)
    pairs : the ``[cost.load_change]`` table as written (for ``to_dict``)
    """

    speed: float
    acc: float
    settle_s: float = 2.0
    dwell_s: float = 2.0
    unloaded_s: float = 2.0
    load_change_s: float = 60.0
    overhead_s: float = 1.0
    change: np.ndarray | None = None
    load_names: tuple = ()
    pairs: dict = dataclasses.field(default_factory=dict)

    @property
    def unloaded_index(self) -> int:
        """Index of the unloaded arm in :attr:`change` (= number of loads)."""
        return len(self.load_names)

    def to_dict(self) -> dict:
        """The ``[cost]`` table (what a store keeps; speed and acc come from the envelope)."""
        out = {k: float(getattr(self, k)) for k in COST_KEYS}
        if self.pairs:
            out["load_change"] = dict(self.pairs)
        return out


def _seconds(value, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ConfigurationError(f"{where}: key {key!r} must be a number of seconds >= 0, got {value!r}")
    return float(value)


def cost_from_dict(doc: dict | None, *, load_names, speed: float, acc: float, where: str = "[cost]") -> CostModel:
    """The validated cost model of a ``[cost]`` table (None or {} = the defaults).

    ``load_names`` are the rig's loads (the names a ``"from -> to"`` pair may use, beside
    ``none``); ``speed``/``acc`` the envelope's caps. Errors: one line naming ``where``
    (the file and table) and the key.
    """
    doc = {} if doc is None else doc
    if not isinstance(doc, dict):
        raise ConfigurationError(f"{where}: expected a table, got {type(doc).__name__}")
    known = set(COST_KEYS) | {"load_change"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise ConfigurationError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    vals = {k: _seconds(doc.get(k, d), k, where) for k, d in COST_KEYS.items()}
    names = tuple(str(n) for n in load_names)
    if NONE in names:
        raise ConfigurationError(f"{where}: a load may not be called {NONE!r} (it names the unloaded arm in [cost.load_change])")
    n_l = len(names)
    change = np.full((n_l + 1, n_l + 1), vals["load_change_s"])
    np.fill_diagonal(change, 0.0)
    pairs = doc.get("load_change", {})
    if not isinstance(pairs, dict):
        raise ConfigurationError(f"{where}: key 'load_change' must be a table of \"from -> to\" = seconds")
    index = {nm: i for i, nm in enumerate(names)} | {NONE: n_l}
    for key, value in pairs.items():
        parts = [p.strip() for p in str(key).split("->")]
        if len(parts) != 2 or not all(parts):
            raise ConfigurationError(f"{where} [load_change]: key {key!r} must read \"from -> to\" (load names or {NONE!r})")
        for p in parts:
            if p not in index:
                raise ConfigurationError(f"{where} [load_change]: key {key!r}: no load {p!r} (loads: {', '.join(names)}, or {NONE!r})")
        if parts[0] == parts[1]:
            raise ConfigurationError(f"{where} [load_change]: key {key!r}: a load does not change into itself")
        change[index[parts[0]], index[parts[1]]] = _seconds(value, f"load_change.{key}", where)
    for name, v in (("speed_cap", speed), ("acc_cap", acc)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigurationError(f"{where}: the envelope's {name} must be > 0 to time a motion, got {v!r}")
    return CostModel(speed=float(speed), acc=float(acc), change=change, load_names=names,
                     pairs={str(k): float(v) for k, v in pairs.items()}, **vals)


# ================================================================ pure times
def move_time(cost: CostModel, q_from, q_to, xp=np):
    """moveJ time T(q_from, q_to) at the rig's caps [s], broadcast over leading axes."""
    return movej_time(q_from, q_to, cost.speed, cost.acc, xp=xp)


def change_time(cost: CostModel, from_index, to_index, xp=np):
    """Load-change time [s] between load states (index L = unloaded), broadcast."""
    return xp.asarray(cost.change)[from_index, to_index]


def experiment_time(cost: CostModel, q_from, q, load_index, xp=np):
    r"""Time of one per-experiment cycle from ``q_from`` to ``q`` under load ``load_index`` [s].

    t_e = T(q_from, q) + s + u + c_∅l + s + d + o + c_l∅ (module docstring; the unloaded
    arm at both ends). ``q`` (..., n) and ``load_index`` broadcast: a pool (C, 1, n)
    against loads (L,) gives (C, L).
    """
    u = cost.unloaded_index
    t = move_time(cost, q_from, q, xp=xp)
    fixed = 2.0 * cost.settle_s + cost.unloaded_s + cost.dwell_s + cost.overhead_s
    return t + fixed + change_time(cost, u, load_index, xp=xp) + change_time(cost, load_index, u, xp=xp)


def batch_time(cost: CostModel, q_start, route, load_index, xp=np):
    r"""Time of a batch: the unloaded pass q_start → r_1 … r_B, one load change, the
    loaded pass back r_B … r_1, the load off [s] (module docstring, t_b).

    ``route`` (B, n) in visiting order; ``load_index`` an int. A batch of one pose is
    :func:`experiment_time`.
    """
    route = xp.asarray(route)
    b = route.shape[0]
    u = cost.unloaded_index
    first = move_time(cost, q_start, route[0], xp=xp)
    legs = move_time(cost, route[:-1], route[1:], xp=xp) if b > 1 else xp.zeros((0,))
    moving = xp.sum(legs + cost.settle_s)
    return (first + cost.settle_s + 2.0 * moving + b * (cost.unloaded_s + cost.dwell_s + cost.overhead_s)
            + change_time(cost, u, load_index, xp=xp) + cost.settle_s + change_time(cost, load_index, u, xp=xp))


def marginal_time(cost: CostModel, q_prev, q, xp=np):
    r"""Time a pose ``q`` adds to a batch after ``q_prev`` [s]: there and back
    2 (T(q_prev, q) + s), one unloaded and one loaded reading, the overhead
    (the greedy step's price; the route is re-optimised afterwards)."""
    return 2.0 * (move_time(cost, q_prev, q, xp=xp) + cost.settle_s) + cost.unloaded_s + cost.dwell_s + cost.overhead_s
