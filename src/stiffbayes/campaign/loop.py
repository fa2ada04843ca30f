r"""The adaptive stiffness campaign: propose, check, move, measure, store, update, stop.

The loop of DESIGN §10, one experiment at a time::

    propose (strategy) -> safety check of the route -> move -> settle -> read unloaded
      -> apply the load (automatic in simulation, an operator prompt on a real rig)
      -> settle -> read loaded -> remove the load
      -> store every reading (one committed transaction each, before anything else)
      -> mark the experiment measured -> Laplace update of the posterior -> stop?

and, when the stopping rule holds (or the budget is spent), a final NUTS fit.

Stopping rule
-------------
Each joint the rig can excite must reach a relative credible half-width h_j <= ``target``
(:mod:`stiffbayes.campaign.results`: the quantity, the rule and :class:`CampaignResult`),
or the budget ``max_experiments`` is spent. The rule is checked on the Laplace
approximation after every experiment and confirmed on the final fit; if the final
fit misses it and the budget allows, the loop goes on.

Strategies
----------
``adaptive``  :func:`stiffbayes.design.proposals.next_experiment` with any criterion of the
              design module (A, D, worst, eig, task) on the current posterior draws;
``random``    a uniformly random candidate pose and a random load case;
``offline``   the classical batch D-optimal design at the prior mean
              (:func:`stiffbayes.design.proposals.offline_design`), in its order;
``thesis``    the thesis's protocol (seed 000 §5.2-5.3, :func:`stiffbayes.design.protocols.
              thesis_design`): its poses, the rig's load closest to the thesis's
              1.904 kg on 0.5 m;
``oracle``    (simulation only, a benchmark reference) the greedy design of
              ``adaptive`` linearised at the *true* stiffness: the posterior draws
              shifted so that their mean is the truth (same covariance).
``plan``      after every reading, the optimal approximate design of the experiments
              still needed under the current posterior (:mod:`stiffbayes.design.optimal`,
              ``next_experiment(..., plan=True)``); measures its largest-weight candidate.
``batched``   load batches chosen for information per second of the rig's cost model, the
              load hung once per batch (:mod:`stiffbayes.campaign.batch_plan`).

Candidate poses and routes (:mod:`stiffbayes.campaign.routes`)
------------------------------------------------------
Every strategy but ``offline``/``thesis`` draws from one *candidate pool*: poses that
pass :func:`stiffbayes.hardware.safety.pose_ok` and whose straight moveJ path from the home
pose stays above the table and inside the workspace box (:func:`reachable_from`),
so that every candidate can be reached directly or through home. Each motion is
planned by :func:`plan_route` (direct, else via home, with
:func:`stiffbayes.hardware.safety.check_motion`) and then commanded through
:class:`stiffbayes.hardware.safe_robot.SafeRobot`; a route the safety layer refuses is logged in
the store and the experiment is marked ``refused``.

Resume
------
Everything a campaign needs is in its store (settings, rig, prior, the simulated
truth): :func:`resume_campaign` refits the posterior from the measured experiments
and goes on. An experiment whose readings are incomplete (status still ``planned``)
is marked ``failed`` and redone as a new experiment with the same pose and load;
its partial readings are never used.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from stiffbayes.campaign import nuisance_draws
from stiffbayes.campaign.backends import make_backends
from stiffbayes.campaign.measure import read_all, record_differential, settle
from stiffbayes.campaign.batch_plan import BatchProposer, BatchRunner, store_keys
from stiffbayes.campaign.config import (
    DEMO_DESCRIPTION,
    DEMO_RIG,
    STRATEGIES,
    CampaignConfig,
    CampaignSettings,
    _store_config,
    as_campaign_config,
    campaign_config_from_dict,
    config_from_store,
    demo_config,
    draw_true_stiffness,
    load_campaign_config,
    simulation_from_dict,
)
from stiffbayes.campaign.results import CampaignResult, relative_halfwidths, target_reached
from stiffbayes.campaign.routes import (
    _FATAL_CHECKS,
    candidate_pool,
    home_pose,
    nearest_equivalent,
    plan_route,
    reachable_from,
)
from stiffbayes.errors import ConfigurationError, SafetyError, StiffbayesError
from stiffbayes.hardware.bundle import AutomaticLoadHandler, Backends, OperatorLoadHandler

__all__ = [
    "STRATEGIES",
    "CampaignSettings",
    "CampaignConfig",
    "PlannedExperiment",
    "AutomaticLoadHandler",
    "OperatorLoadHandler",
    "Backends",
    "as_campaign_config",
    "load_campaign_config",
    "campaign_config_from_dict",
    "draw_true_stiffness",
    "simulation_from_dict",
    "home_pose",
    "reachable_from",
    "candidate_pool",
    "plan_route",
    "nearest_equivalent",
    "run_campaign",
    "resume_campaign",
    "config_from_store",
    "dry_run",
    "demo_config",
    "DEMO_RIG",
    "DEMO_DESCRIPTION",
]

#: consecutive refused experiments after which the campaign stops
_MAX_REFUSALS_IN_A_ROW = 20


@dataclasses.dataclass(frozen=True)
class PlannedExperiment:
    """A proposed experiment: pose, load, and how it was chosen."""

    q: np.ndarray
    load_index: int
    criterion: str
    score: float | None
    why: str
    slot: int | None = None  # position in a fixed plan (offline / thesis)
    pool_index: int | None = None  # candidate of the pool it came from (adaptive, random)
    batch: object = None  # its load batch (campaign.batch_plan.BatchMember) or None


# =================================================================== proposers
class _Proposer:
    """Chooses the next experiment for a strategy (holds the fixed plan or pool)."""

    def __init__(self, config: CampaignConfig, home, truth, prior):
        from stiffbayes.design.proposals import offline_design
        from stiffbayes.design.protocols import thesis_design

        self.config, self.rig, self.s = config, config.rig, config.settings
        self.truth = None if truth is None else np.log(np.asarray(truth, dtype=np.float64))
        if self.s.strategy == "oracle" and self.truth is None:
            raise ConfigurationError("strategy 'oracle' needs the true stiffness: only a simulated rig has one")
        rig, s = self.rig, self.s
        self.pool = None
        self.plan = None
        if s.strategy in ("adaptive", "random", "oracle", "plan", "batched"):
            self.pool = candidate_pool(rig.robot, rig.envelope, home, s.n_candidates, seed=s.seed)
            self.batches = BatchProposer(config, self.pool, home)  # used by "batched"
        elif s.strategy == "offline":
            d = offline_design(rig.robot, rig, s.max_experiments, prior, n_candidates=s.n_candidates, seed=s.seed)
            m = rig.envelope.joint_margin
            self.plan = [(nearest_equivalent(rig.robot, d.q[i], home, m), int(d.load_indices[i]), f"D-optimal at the prior mean, point {i + 1} of {len(d.q)}")
                         for i in range(len(d.q))]
        else:  # thesis
            t = thesis_design(rig.robot, s.max_experiments, seed=s.seed)
            li = _closest_load(rig, t.load)
            m = rig.envelope.joint_margin
            self.plan = [(nearest_equivalent(rig.robot, t.q[i], home, m), li,
                          f"thesis protocol (seed 000 §5.2), zone {t.zone_name[i] or 'outside'}, load {rig.load_names[li]!r}")
                         for i in range(len(t.q))]

    def propose(self, step: int, draws: np.ndarray, slot: int, excluded: set, fixture=None, hd=None) -> PlannedExperiment | None:
        """The next experiment; ``fixture`` (S, p) / ``hd`` (S, 4, n): the fit's draws of them, which the design marginalises."""
        from stiffbayes.design.proposals import next_experiment

        s, rig = self.s, self.rig
        if self.plan is not None:
            if slot >= len(self.plan):
                return None
            q, li, why = self.plan[slot]
            return PlannedExperiment(np.asarray(q), li, s.strategy, None, why, slot)
        if s.strategy == "batched":
            return self.batches.next(step, draws, excluded, PlannedExperiment)
        rng = np.random.default_rng(np.random.SeedSequence([s.seed, step, 0xD1CE]))
        if s.strategy == "random":
            keep = np.array([i for i in range(len(self.pool)) if i not in excluded])
            if keep.size == 0:
                return None
            i = int(keep[rng.integers(keep.size)])
            return PlannedExperiment(self.pool[i], int(rng.integers(rig.n_loads)), "random", None,
                                     "uniformly random candidate pose and load case", pool_index=i)
        if s.strategy == "oracle":
            draws = draws - draws.mean(axis=0) + self.truth
        pool = self.pool
        if excluded:  # keep the shape (one compilation): replace refused candidates
            keep = np.array([i for i in range(len(pool)) if i not in excluded])
            if keep.size == 0:
                return None
            pool = pool[np.resize(keep, len(pool))]
        plan = s.strategy == "plan"
        from stiffbayes.inference.models import LOAD_FACTOR_SD  # the fit's load-factor prior: the design marginalises it too

        prop = next_experiment(draws, rig, criterion=s.criterion, n_draws=s.n_draws, seed=s.seed * 100003 + step,
                               refine=s.refine and not excluded and not plan, candidates=pool, target=s.target, prob=s.prob, plan=plan,
                               load_sd=LOAD_FACTOR_SD if "loads" in s.nuisance and s.criterion != "eig" else 0.0,
                               fixture=fixture if s.criterion != "eig" and not plan else None,
                               hd=hd if s.criterion in ("A", "D", "worst", "worst_rel") and not plan else None)
        tag = {"adaptive": s.criterion, "plan": "plan"}.get(s.strategy, f"oracle-{s.criterion}")
        near = int(np.argmin(np.sum((self.pool - prop.q) ** 2, axis=1)))  # the candidate it came from (or was refined from)
        return PlannedExperiment(np.asarray(prop.q), int(prop.load_index), tag, float(prop.score), prop.why, pool_index=near)


def _closest_load(rig, load) -> int:
    """Index of the rig load closest to ``load`` (same kind; mass and offset)."""
    from stiffbayes.mechanics.loads import HangingMass

    best, best_d = 0, math.inf
    for i, l in enumerate(rig.loads):
        if type(l) is not type(load):
            continue
        d = abs(float(l.mass) - float(load.mass)) if isinstance(l, HangingMass) else 0.0
        d += float(np.linalg.norm(np.asarray(l.offset_tool) - np.asarray(load.offset_tool)))
        if d < best_d:
            best, best_d = i, d
    return best


# ====================================================================== loop
class _Fitter:
    """Laplace updates of the posterior from the store's measured experiments."""

    def __init__(self, rig, prior, settings):
        from stiffbayes.data.sidecar import Meta

        self.rig, self.prior, self.s = rig, prior, settings
        self.meta = Meta(robot=rig.robot, robot_ref=rig.robot_ref, sensors=dict(rig.sensors), loads={}, source=None)
        self.state = None
        self.exp_ids: list[int] = []  # experiment id of each of the state's experiments, in its order

    def _dataset(self, frame):
        from stiffbayes.data.table import Dataset

        return Dataset(frame=frame.reset_index(drop=True), meta=self.meta)

    def update(self, frame_new, step: int):
        """Add the rows of new experiments; returns (log-k draws, identified mask)."""
        from stiffbayes.inference.laplace import laplace_start, laplace_update

        if len(frame_new) == 0 and self.state is None:
            return self.prior_draws(step), np.zeros(self.rig.robot.n_joints, bool)
        ds = self._dataset(frame_new)
        self.exp_ids.extend(int(i) for i in ds.experiment_ids())
        seed = self.s.seed * 7919 + step
        if self.state is None:
            self.state = laplace_start(ds, prior=self.prior, num_draws=self.s.laplace_draws, seed=seed, model=self.s.model,
                                       nuisance=self.s.nuisance)
        else:
            self.state = laplace_update(self.state, ds, seed=seed)
        return self.state.log_k_draws(), np.asarray(self.state.design.identified)

    def fixture(self, step: int) -> np.ndarray | None:
        """The fixture-geometry draws (S, p) the design marginalises (:func:`~stiffbayes.campaign.nuisance_draws.fixture_draws`)."""
        return nuisance_draws.fixture_draws(self.state, self.rig, self.s, step)

    def hd(self, step: int) -> np.ndarray | None:
        """The hd curve's draws (S, 4, n) the design marginalises (:func:`~stiffbayes.campaign.nuisance_draws.hd_draws`)."""
        return nuisance_draws.hd_draws(self.state, self.rig, self.s, step)

    def checks(self) -> dict | None:
        """The model checks (:mod:`stiffbayes.inference.checks`) of the current Laplace state."""
        from stiffbayes.inference.checks import experiment_covariates, model_checks

        if self.state is None or self.s.model != "vjm" or self.s.nuisance:
            return None  # the checks are of the vjm model (fit --compare judges the others)
        q, w = self.state.raw[0], self.state.raw[1]
        tau_g, tau_l, load = experiment_covariates(self.rig.robot, q, w)
        return model_checks(self.state.design, self.state.samples(), self.state.cfg, prior=self.state.prior, seed=self.s.seed,
                            covariates={"tau_g": tau_g, "tau_load": tau_l, "load": load}, experiment_ids=np.asarray(self.exp_ids))

    def prior_draws(self, step: int) -> np.ndarray:
        rng = np.random.default_rng(np.random.SeedSequence([self.s.seed, step, 0x9A1]))
        mu, sd = np.asarray(self.prior.log_k_mean), np.asarray(self.prior.log_k_sd)
        return rng.normal(mu, sd, (self.s.laplace_draws, mu.size))

    def final(self, frame, method: str):
        from stiffbayes.inference.fits import fit

        s = self.s
        if method == "laplace" and self.state is not None:
            post = self.state.posterior()
            post.checks = self.checks()
            return post
        return fit(self._dataset(frame), method=method, prior=self.prior, num_chains=s.final_chains, num_samples=s.final_samples,
                   num_warmup=s.final_warmup, seed=s.seed, progress=False, model=s.model, nuisance=s.nuisance)


def _fmt_widths(h) -> str:
    return " ".join(f"{100 * v:.0f}%" if v < 10 else ">999%" for v in h)


def _summary_dict(h, med, lo, hi, identified) -> dict:
    return {"joint": list(range(1, len(h) + 1)), "median": med, "ci_low": lo, "ci_high": hi, "rel_halfwidth": h, "identified": identified}


def _measure(store, safe, backends: Backends, rig, settings, home, idx: int, plan: PlannedExperiment) -> tuple[np.ndarray, np.ndarray]:
    """Move, read unloaded, load, read loaded, unload; every reading committed at once.

    With ``settings.bracket`` the sensors are read once more after unloading and the
    unloaded reading stored is the mean of the two (before and after): loaded − mean
    cancels a baseline that drifts linearly in time (the load and unload take the same time).
    """
    from stiffbayes.campaign import measured_load
    from stiffbayes.mechanics.loads import wrench_base

    load, name = rig.loads[plan.load_index], rig.load_names[plan.load_index]
    for q in plan_route(rig.robot, rig.envelope, safe.actual_q(), plan.q, home, speed=safe.speed, acc=safe.acc,
                        payload_kg=safe.payload_kg):
        safe.move_joints(q)
        settle(safe, settings)
    q_act = np.asarray(safe.actual_q(), dtype=np.float64)
    sensors = backends.sensors(idx)
    unloaded = read_all(sensors)  # all sensors at once, after the settle (one timestamp)
    meter = measured_load.zero(backends)  # the force meter (if any), zeroed settled and unloaded
    backends.load_handler.apply(safe, load, name)
    try:
        settle(safe, settings)
        loaded = read_all(sensors)
        measured = measured_load.read(meter, rig.robot, load, q_act)  # (wrench, sd) under the load, or None
    finally:
        backends.load_handler.remove(safe, load, name)
    if settings.bracket:
        settle(safe, settings)
        after = read_all(sensors)
        unloaded = {nm: _bracket_mean(rig.sensors[nm], unloaded[nm], after[nm]) for nm in sensors}
    record_differential(store, rig, idx, unloaded, loaded)
    measured_load.record(store, idx, measured)
    return q_act, np.asarray(wrench_base(rig.robot, load, q_act), dtype=np.float64)


def _bracket_mean(sensor, before, after):
    """The mean of two unloaded readings (a pose tracker's rotation: the midpoint of the two rotations)."""
    from stiffbayes.mechanics.sensors import PoseTracker, differential

    if isinstance(sensor, PoseTracker):
        d = np.asarray(differential(sensor, before, after), dtype=np.float64)  # [Δs; log(R_a R_bᵀ)]
        from stiffbayes.mechanics.sensors import matrix_from_rotvec, rotvec_from_matrix

        rot = np.asarray(matrix_from_rotvec(0.5 * d[3:])) @ np.asarray(matrix_from_rotvec(before[3:]))
        return np.concatenate([0.5 * (before[:3] + after[:3]), np.asarray(rotvec_from_matrix(rot))])
    return 0.5 * (before + after)


class _Session:
    """One run (or resumed run) of a campaign over its store."""

    def __init__(self, config: CampaignConfig, store, *, backends=None, armed=False, progress=True, out=None):
        from stiffbayes.design.proposals import unexcitable_joints
        from stiffbayes.hardware.safe_robot import SafeRobot
        from stiffbayes.inference.priors import default_prior

        self.config, self.store = config, store
        self.rig, self.s = config.rig, config.settings
        self.prior = config.prior if config.prior is not None else default_prior(self.rig.robot)
        self.home = home_pose(self.rig.robot, self.rig.envelope, self.s.home)
        self.backends = backends if backends is not None else make_backends(config, self.home)
        self.unexcitable = tuple(int(j) for j in unexcitable_joints(self.rig))
        self.identifiable = tuple(j for j in range(self.rig.robot.n_joints) if j not in self.unexcitable)
        self.safe = SafeRobot(self.backends.robot, self.rig.robot, self.rig.envelope, armed=armed, is_real=self.backends.is_real,
                              on_refusal=lambda reason: None)
        self.progress, self.out = progress, out
        self.runner = BatchRunner()  # measures the members of load batches

    def run(self) -> CampaignResult:
        t0 = time.perf_counter()
        store, s, rig = self.store, self.s, self.rig
        fitter = _Fitter(rig, self.prior, s)
        proposer = _Proposer(self.config, self.home, self.backends.truth, self.prior)
        frame, _ = store.readings_table()
        exps = store.experiments()
        measured = [int(i) for i in exps.loc[exps.status == "measured", "experiment"]]
        slots = [int(c.split("#")[1]) for c in exps.loc[exps.status.isin(["measured", "refused"]), "criterion"].dropna() if "#" in str(c)]
        next_slot = max(slots) + 1 if slots else 0
        hist_n, hist = self._history()
        draws, identified = fitter.update(frame, len(measured))
        n_done = len(measured)
        if n_done:
            h, *_ = relative_halfwidths(draws, s.prob)
            if not hist_n or hist_n[-1] != n_done:
                hist_n.append(n_done), hist.append(h)
        redo = [self._redo_row(r) for r in exps.loc[exps.status == "planned"].itertuples()]
        excluded: set = set()
        n_refused = int((exps.status == "refused").sum())
        from tqdm import tqdm

        bar = tqdm(total=s.max_experiments, initial=n_done, desc=f"campaign ({s.strategy})", unit="exp", file=sys.stderr,
                   disable=not self.progress, dynamic_ncols=True)
        reason, final, margin, refused_in_a_row = None, None, 1.0, 0
        try:
            while True:
                h, *_ = relative_halfwidths(draws, s.prob)
                bar.set_postfix_str("±" + _fmt_widths(h))
                if n_done and target_reached(h * margin, self.identifiable, s.target):
                    reason = "target"
                elif n_done >= s.max_experiments:
                    reason = "max_experiments"
                if reason is not None:
                    final = fitter.final(store.readings_table()[0], s.final_method)
                    hf = final.summary(s.prob, warn=False)["rel_halfwidth"].to_numpy()
                    if reason == "target" and not target_reached(hf, self.identifiable, s.target) and n_done < s.max_experiments:
                        # the final fit is wider than the Laplace updates: measure on until the
                        # Laplace widths, scaled by the observed ratio, meet the target
                        idx = np.asarray(self.identifiable, dtype=int)
                        margin = max(margin * 1.01, float(np.max(hf[idx] / np.maximum(h[idx], 1e-300))))
                        self._say(f"final {final.method} fit misses the target (±{100 * float(np.max(hf[idx])):.1f}%); measuring on")
                        reason, final = None, None
                    else:
                        break
                if redo:
                    plan = redo.pop(0)
                else:
                    plan = proposer.propose(n_done, draws, next_slot, excluded, fixture=fitter.fixture(n_done), hd=fitter.hd(n_done))
                    if plan is None:
                        reason = "plan_exhausted"
                        final = fitter.final(store.readings_table()[0], s.final_method)
                        break
                idx = self._plan_in_store(plan)
                try:
                    q_act, wrench = (_measure if plan.batch is None else self.runner.measure)(store, self.safe, self.backends, rig, s, self.home, idx, plan)
                except SafetyError as err:
                    store.log_refusal(plan.q, str(err), experiment=idx, load=rig.loads[plan.load_index])
                    n_refused += 1
                    refused_in_a_row += 1
                    if getattr(err, "check", None) in _FATAL_CHECKS or refused_in_a_row >= _MAX_REFUSALS_IN_A_ROW:
                        raise SafetyError(f"campaign stopped after {refused_in_a_row} refused experiment(s) in a row; last: {err}") from None
                    if plan.slot is not None:
                        next_slot = plan.slot + 1
                    elif plan.pool_index is not None:
                        excluded.add(plan.pool_index)
                    self._say(f"experiment {idx} refused by the safety layer: {err}")
                    continue
                store.mark_experiment(idx, "measured", reason=plan.why, q=q_act, wrench=wrench)
                refused_in_a_row = 0
                if plan.slot is not None:
                    next_slot = plan.slot + 1
                n_done += 1
                new = store.readings_table()[0]
                draws, identified = fitter.update(new[new.experiment == idx], n_done)
                h, med, lo, hi = relative_halfwidths(draws, s.prob)
                store.record_fit(n_done, "laplace", _summary_dict(h, med, lo, hi, identified), n_experiments=n_done, checks=fitter.checks())
                hist_n.append(n_done), hist.append(h)
                bar.update(1)
        except BaseException:
            bar.close()
            raise
        bar.close()
        self.runner.finish(self.safe, self.backends)
        hf = final.summary(s.prob, warn=False)["rel_halfwidth"].to_numpy()
        reached = target_reached(hf, self.identifiable, s.target)
        blob = _netcdf_bytes(final)
        fs = final.summary(s.prob, warn=False)
        store.record_fit(n_done, final.method, {c: fs[c].tolist() for c in fs.columns}, posterior=blob, n_experiments=n_done,
                         checks=final.checks)
        store.set_status("finished")
        return CampaignResult(
            posterior=final, n_experiments=n_done, history_n=np.asarray(hist_n, dtype=int),
            history=np.asarray(hist, dtype=np.float64).reshape(len(hist), rig.robot.n_joints), stopped_reason=reason,
            reached_target=reached, identifiable=self.identifiable, unexcitable=self.unexcitable, store_path=store.path,
            strategy=s.strategy, criterion=s.criterion, target=s.target, n_refused=n_refused, wall_s=time.perf_counter() - t0,
        )

    def _say(self, msg: str) -> None:
        if self.out is not None:
            self.out(msg)

    def _history(self) -> tuple[list, list]:
        hn, hh = [], []
        for f in self.store.fits():
            if f["method"] != "laplace" or "rel_halfwidth" not in f["summary"]:
                continue
            hn.append(int(f["n_experiments"])), hh.append(np.asarray(f["summary"]["rel_halfwidth"], dtype=np.float64))
        return hn, hh

    def _redo_row(self, r) -> PlannedExperiment:
        """An interrupted experiment: mark it failed, plan it again (same pose and load)."""
        crit = str(r.criterion) if r.criterion is not None else ""
        slot = int(crit.split("#")[1]) if "#" in crit else None
        li = int(r.load_index) if r.load_index is not None and not (isinstance(r.load_index, float) and math.isnan(r.load_index)) else 0
        why = str(r.reason) if isinstance(r.reason, str) and r.reason else "as planned"
        self.store.mark_experiment(int(r.experiment), "failed", reason="interrupted before all its readings were stored; redone")
        return PlannedExperiment(np.asarray(r.q, dtype=np.float64), li, crit.split("#")[0] or self.s.strategy,
                                 None if r.score is None or (isinstance(r.score, float) and math.isnan(r.score)) else float(r.score),
                                 f"{why} (redo of interrupted experiment {int(r.experiment)})", slot)

    def _plan_in_store(self, plan: PlannedExperiment) -> int:
        crit = plan.criterion if plan.slot is None else f"{plan.criterion}#{plan.slot}"
        idx = self.store.add_experiment(plan.q, self.rig.loads[plan.load_index], load_index=plan.load_index, criterion=crit, score=plan.score,
                                       **store_keys(plan, self.store))
        self.store.mark_experiment(idx, "planned", reason=plan.why)  # why it was chosen, kept for a redo
        return idx


def _netcdf_bytes(posterior) -> bytes:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "posterior.nc"
        posterior.to_netcdf(p)
        return p.read_bytes()


def run_campaign(
    config_or_rig,
    store_path=None,
    *,
    strategy: str | None = None,
    criterion: str | None = None,
    target: float | None = None,
    max_experiments: int | None = None,
    seed: int | None = None,
    simulation: dict | None = None,
    prior=None,
    backends: Backends | None = None,
    armed: bool = False,
    progress: bool = True,
    out: Callable[[str], None] | None = None,
    **settings,
) -> CampaignResult:
    """Run a new campaign into a store (module docstring).

    Parameters
    ----------
    config_or_rig : CampaignConfig, Rig, campaign-config dict, or a campaign / rig TOML path
    store_path : the store file (default: the config's ``store``); it must not
        already hold a campaign (use :func:`resume_campaign`)
    strategy, criterion, target, max_experiments, seed, **settings : override the
        config's :class:`CampaignSettings`
    simulation : dict overriding the config's ``[simulation]`` table (``k_true``, ``seed`` ...)
    prior : stiffbayes.inference.priors.Prior overriding the config's
    backends : Backends to use instead of the ones the rig's ``[hardware]`` names
    armed : a real robot moves only when True
    progress : show the tqdm progress bar (current interval half-widths)

    Returns
    -------
    CampaignResult
    """
    from stiffbayes.campaign.store import open_campaign_store
    from stiffbayes.campaign.store_schema import StoreError

    config = as_campaign_config(config_or_rig)
    cs = config.settings.replace(strategy=strategy, criterion=criterion, target=target, max_experiments=max_experiments, seed=seed, **settings)
    sim = config.simulation if simulation is None else simulation_from_dict(simulation, config.rig.robot, "argument 'simulation'")
    config = dataclasses.replace(config, settings=cs, simulation=sim, prior=prior if prior is not None else config.prior)
    path = store_path if store_path is not None else config.store
    if path is None:
        raise ConfigurationError("run_campaign: no store path (argument 'store_path' or the config's 'store')")
    with open_campaign_store(path) as store, store.session():  # a file, or a fleet store location
        if store.has_campaign():
            raise StoreError(f"{path}: the store already holds a campaign; resume it (stiffbayes campaign resume {path}) or choose another store")
        store.create_campaign(config.rig.robot_ref, dict(config.rig.sensors), config=_store_config(config), rig=config.rig.to_dict(),
                              n_joints=config.rig.robot.n_joints)
        return _run_session(config, store, backends=backends, armed=armed, progress=progress, out=out)


def _run_session(config, store, **kw) -> CampaignResult:
    session = _Session(config, store, **kw)
    try:
        return session.run()
    except StiffbayesError:
        store.set_status("stopped")
        raise
    finally:
        try:
            session.backends.close()
        except Exception:  # noqa: BLE001 - closing must not hide the original error
            pass


def resume_campaign(store_path, *, backends: Backends | None = None, armed: bool = False, progress: bool = True,
                    out: Callable[[str], None] | None = None, max_experiments: int | None = None) -> CampaignResult:
    """Resume (or finish) the campaign of a store: refit from every measured experiment,
    redo the interrupted ones, go on until the stopping rule (module docstring).

    ``max_experiments`` may raise the stored budget.
    """
    from stiffbayes.campaign.store import open_campaign_store

    with open_campaign_store(store_path, create=False) as store, store.session():  # a file, or a fleet store location
        config = config_from_store(store)
        if max_experiments is not None:
            config = dataclasses.replace(config, settings=config.settings.replace(max_experiments=max_experiments))
        store.set_status("running")
        return _run_session(config, store, backends=backends, armed=armed, progress=progress, out=out)


def dry_run(config_or_rig, *, n: int | None = None, strategy: str | None = None, out: Callable[[str], None] = print) -> list[PlannedExperiment]:
    """Print the planned motions without moving anything (no backend, no store).

    The fixed plans (``offline``, ``thesis``) are printed in full (or their first
    ``n``); ``random`` its first ``n`` (default 5) draws; ``adaptive`` only the first
    proposal (the later ones depend on the measurements). Each line gives the
    route from the home pose (direct or via home), the load and the safety verdict.
    """
    from stiffbayes.inference.priors import default_prior

    config = as_campaign_config(config_or_rig)
    if strategy is not None:
        config = dataclasses.replace(config, settings=config.settings.replace(strategy=strategy))
    rig, s = config.rig, config.settings
    prior = config.prior if config.prior is not None else default_prior(rig.robot)
    home = home_pose(rig.robot, rig.envelope, s.home)
    truth = np.asarray(config.simulation["k_true"]) if s.strategy == "oracle" and config.simulation else None
    proposer = _Proposer(config, home, truth, prior)
    fitter = _Fitter(rig, prior, s)
    count = {"adaptive": 1, "oracle": 1, "plan": 1, "batched": 1, "random": n or 5}.get(s.strategy, n or s.max_experiments)
    plans, q_now = [], home
    speed, acc = float(rig.envelope.speed_cap), float(rig.envelope.acc_cap)
    out(f"dry run: {s.strategy} campaign on rig {rig.name!r} ({rig.robot.name}); home q = {np.round(home, 4).tolist()} rad; nothing moves")
    for i in range(count):
        plan = proposer.propose(i, fitter.prior_draws(i), i, set(), fixture=fitter.fixture(i), hd=fitter.hd(i))
        if plan is None:
            break
        plans.append(plan)
        try:
            route = plan_route(rig.robot, rig.envelope, q_now, plan.q, home, speed=speed, acc=acc, payload_kg=0.0)
            verdict = "direct" if len(route) == 1 else "via home"
            q_now = plan.q
        except SafetyError as err:
            verdict = f"REFUSED: {err}"
        out(f"  experiment {i}: moveJ to q = {np.round(plan.q, 4).tolist()} rad ({verdict}); load {rig.load_names[plan.load_index]!r}; {plan.why}")
    if s.strategy in ("adaptive", "oracle", "plan", "batched"):
        out("  (later adaptive experiments depend on the measurements and are chosen while the campaign runs)")
    return plans
