r"""Load batches in the campaign loop: the ``batched`` strategy's proposer and runner.

:class:`BatchProposer` asks :func:`stiffbayes.design.batches.propose_batch` for a batch (the
load hung once, B poses chosen greedily for information per second of the rig's cost
model, ordered by a nearest-neighbour + 2-opt tour in moveJ time) whenever the last one
is used up, and hands its poses to the loop one at a time, in the order they are
measured loaded. :class:`BatchRunner` measures them (it replaces the loop's
per-experiment cycle for a batch's members)::

    first member of a batch:  the unloaded pass r_1 … r_B (move, settle, read), in memory;
                              the load goes on once, settle
    every member:             move (back along the route, r_B … r_1), settle, read loaded,
                              store both readings (one committed transaction each), as the
                              loop's per-experiment cycle does
    last member:              the load comes off (also at the end of the campaign, or
                              before a batch under another load)

The store records each experiment's batch (``experiment.batch``: one id per batch, the
largest stored id + 1) and its place in the loaded pass (``batch_order``). Kill and
resume: measured experiments keep their readings; the experiment that was being
measured is redone by the loop as one per-experiment cycle (its partial readings unused);
the unloaded readings of the rest of the batch were never stored (the batch is replanned
from the resumed posterior): nothing measured is lost, nothing half-measured is used.

Caveat of a real rig: the unloaded and the loaded reading of an experiment are taken on
two visits of the pose, so the arm's repeatability (UR5 CB3: ±0.1 mm, e-Series ±0.03 mm)
enters the differential reading; a sensor that reads the wrist (a tracker) sees it, the
simulator (``q_noise = 0``) does not.
"""

from __future__ import annotations

import numpy as np

from stiffbayes.campaign.measure import read_all, record_differential, settle
from stiffbayes.errors import SafetyError

__all__ = ["BatchPlan", "BatchMember", "BatchProposer", "BatchRunner", "store_keys"]


class BatchPlan:
    """One proposed batch, shared by its members (the runner keeps its unloaded readings here)."""

    def __init__(self, batch, rig):
        self.batch = batch
        self.load_index = int(batch.load_index)
        self.loaded_q = np.asarray(batch.q)[::-1]  # the loaded pass: the route backwards
        self.id: int | None = None
        self.unloaded: dict | None = None  # order -> {sensor: reading}
        self.errors: dict = {}  # order -> SafetyError of its unloaded visit
        self.sensors: dict | None = None  # the sensor views of the batch (one fault epoch: its unloaded pass)
        self.meter = None  # the force meter, zeroed before the load went on (or None)

    @property
    def size(self) -> int:
        return int(self.loaded_q.shape[0])

    def batch_id(self, store) -> int:
        """The batch's id in the store (the largest stored id + 1, fixed at its first member)."""
        if self.id is None:
            exps = store.experiments()
            ids = exps["batch"].dropna() if "batch" in exps else []
            self.id = int(max(ids) + 1) if len(ids) else 0
        return self.id


class BatchMember:
    """The ``batch`` of a :class:`stiffbayes.campaign.loop.PlannedExperiment`: its plan and order."""

    def __init__(self, plan: BatchPlan, order: int):
        self.plan, self.order = plan, int(order)


def store_keys(plan, store) -> dict:
    """``batch`` / ``batch_order`` keys of ``CampaignStore.add_experiment`` for a planned experiment."""
    m = getattr(plan, "batch", None)
    return {} if m is None else {"batch": m.plan.batch_id(store), "batch_order": m.order}


class BatchProposer:
    """Proposes batches and hands their members to the loop one at a time."""

    def __init__(self, config, pool, home):
        self.rig, self.s, self.pool = config.rig, config.settings, np.asarray(pool)
        self.q_now = np.asarray(home, dtype=np.float64)  # where the last batch leaves the arm
        self.queue: list = []

    def next(self, step: int, draws, excluded, make):
        """The next member as ``make(q, load_index, criterion, score, why, pool_index=, batch=)``
        (the loop's PlannedExperiment), or None when no candidate is left."""
        from stiffbayes.design.batches import propose_batch

        if not self.queue:
            if len(excluded) >= len(self.pool):
                return None
            s, rig = self.s, self.rig
            b = propose_batch(draws, rig, self.pool, q_start=self.q_now, criterion=s.criterion, batch_size=s.batch_size, n_draws=s.n_draws,
                              seed=s.seed * 100003 + step, target=s.target, prob=s.prob, excluded=sorted(excluded),
                              rule=s.batch_rule)
            plan = BatchPlan(b, rig)
            name = rig.load_names[plan.load_index]
            rates = ", ".join(f"{n} {r:.3g}" for n, r in zip(rig.load_names, b.rates))
            info = b.info[::-1]
            for k in range(plan.size):
                why = (f"load batch of {plan.size} pose(s) under {name!r} (hung once), pose {k + 1} of the loaded pass: information "
                       f"{info[k]:.3g} ({b.criterion}, given the batch's earlier poses); batch {b.time_s:.0f} s predicted, "
                       f"{b.rate:.3g} per s (best rate per load: {rates}); route nearest neighbour + 2-opt in moveJ time")
                self.queue.append(make(plan.loaded_q[k], plan.load_index, f"batched-{b.criterion}", float(info[k]) / b.time_s, why,
                                       pool_index=int(b.pool_index[::-1][k]), batch=BatchMember(plan, k)))
            self.q_now = np.asarray(b.q[0])
        return self.queue.pop(0)


class BatchRunner:
    """Measures a batch's members (module docstring); keeps which load is on the arm."""

    def __init__(self):
        self.on = None  # (load, name) hung by a batch, or None

    def _go(self, safe, rig, home, q, settings) -> None:
        from stiffbayes.campaign.routes import plan_route

        if np.allclose(safe.actual_q(), q, rtol=0, atol=1e-12):
            return
        for w in plan_route(rig.robot, rig.envelope, safe.actual_q(), q, home, speed=safe.speed, acc=safe.acc, payload_kg=safe.payload_kg):
            safe.move_joints(w)
            settle(safe, settings)

    def finish(self, safe, backends) -> None:
        """Take the batch's load off (the end of a batch, a campaign, or before another batch)."""
        if self.on is not None:
            load, name = self.on
            self.on = None
            backends.load_handler.remove(safe, load, name)

    def measure(self, store, safe, backends, rig, settings, home, idx: int, plan):
        """Measure member ``plan.batch`` as experiment ``idx``; returns (q actual, wrench) as the loop's ``_measure``."""
        from stiffbayes.campaign import measured_load
        from stiffbayes.mechanics.loads import wrench_base

        m = plan.batch
        bp, k = m.plan, m.order
        load, name = rig.loads[bp.load_index], rig.load_names[bp.load_index]
        try:
            if bp.unloaded is None:  # the unloaded pass over this member and the ones after it
                self.finish(safe, backends)
                bp.unloaded = {}
                # one set of sensor views for the whole batch: on hardware each checks that no
                # link fault or stop happened since the unloaded pass began (a fault between a
                # member's unloaded and loaded reading interrupts it, it is redone alone)
                bp.sensors = backends.sensors(idx)
                for j in reversed(range(k, bp.size)):  # the route's order
                    try:
                        self._go(safe, rig, home, bp.loaded_q[j], settings)
                    except SafetyError as err:
                        bp.errors[j] = err
                        continue
                    bp.unloaded[j] = read_all(bp.sensors)
                bp.meter = measured_load.zero(backends)  # the force meter (if any), zeroed settled and unloaded
                backends.load_handler.apply(safe, load, name)
                self.on = (load, name)
                settle(safe, settings)
            if k in bp.errors:
                raise bp.errors.pop(k)
            self._go(safe, rig, home, bp.loaded_q[k], settings)
            q_act = np.asarray(safe.actual_q(), dtype=np.float64)
            loaded = read_all(bp.sensors)
            measured = measured_load.read(bp.meter, rig.robot, load, q_act)  # (wrench, sd) under the load, or None
        except SafetyError:
            if k == bp.size - 1:
                self.finish(safe, backends)
            raise
        except BaseException:
            self.finish(safe, backends)
            raise
        record_differential(store, rig, idx, bp.unloaded.pop(k), loaded)  # as the loop stores them
        measured_load.record(store, idx, measured)
        if k == bp.size - 1:
            self.finish(safe, backends)
        return q_act, np.asarray(wrench_base(rig.robot, load, q_act), dtype=np.float64)
