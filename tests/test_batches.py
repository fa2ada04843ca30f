"""Load batches: the proposal (design/batches.py), the campaign runs them (campaign/batch_plan.py),
the store records them, the simulated clock times them, and a kill / resume loses nothing."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from stiffbayes.campaign.config import CampaignConfig, CampaignSettings, demo_config
from stiffbayes.campaign.routes import candidate_pool, home_pose
from stiffbayes.design.batches import _fisher_update, propose_batch
from stiffbayes.design.cost import batch_time
from stiffbayes.hardware.safety import check_motion, pose_ok


@pytest.fixture(scope="module")
def demo():
    rig = demo_config(0).rig
    home = home_pose(rig.robot, rig.envelope, None)
    pool = candidate_pool(rig.robot, rig.envelope, home, 256, seed=5)
    rng = np.random.default_rng(0)
    draws = rng.normal(np.log(rig.robot.nominal_stiffness), 0.5, (400, 6))
    return rig, home, pool, draws


def test_fisher_update_is_the_linear_gaussian_update_of_criterion_a(demo):
    """With (nearly) one linearisation point the batch's conditioning step removes exactly
    the variance criterion A predicts (its Woodbury form, an independent computation)."""
    from stiffbayes.design.criteria import criterion_a, design_matrices

    rig, home, pool, _ = demo
    rng = np.random.default_rng(1)
    mu = np.log(np.asarray(rig.robot.nominal_stiffness))
    d = mu + 1e-9 * rng.standard_normal((8, 6))
    cov = np.diag(rng.uniform(0.05, 0.4, 6) ** 2)
    h = design_matrices(rig.robot, rig.sensors, pool[:4], list(rig.loads))
    a = criterion_a(d, rig.robot, rig.sensors, pool[:4], list(rig.loads), cov=cov)
    for c in range(4):
        for li in range(rig.n_loads):
            new = _fisher_update(cov, h[c, li], np.exp(-d))
            assert np.trace(cov) - np.trace(new) == pytest.approx(a[c, li], rel=1e-6)


@pytest.mark.parametrize("rule", ["plan", "greedy"])
def test_every_batch_pose_is_safe_every_leg_passes_and_the_time_is_the_cost_model(demo, rule):
    rig, home, pool, draws = demo
    env = rig.envelope
    excluded = [3, 7, 11]
    b = propose_batch(draws, rig, pool, q_start=home, batch_size=6, n_draws=32, seed=2, excluded=excluded, rule=rule)
    assert 1 <= b.size <= 6 and len(set(b.pool_index.tolist())) == b.size
    assert not set(b.pool_index.tolist()) & set(excluded)
    np.testing.assert_array_equal(b.q, pool[b.pool_index])
    ok, _ = pose_ok(rig.robot, env, b.q)
    assert np.all(np.asarray(ok))  # the property of issue 5, for every pose of the batch
    assert not b.unsafe_legs
    pts = [home] + list(b.q)
    payload = float(rig.loads[b.load_index].payload_kg)
    for q0, q1 in zip(pts[:-1], pts[1:]):  # out unloaded, back (the same segments) loaded
        for kg in (0.0, payload):
            check_motion(rig.robot, env, q0, q1, env.speed_cap, env.acc_cap, kg)
    assert b.time_s == pytest.approx(float(batch_time(rig.cost, home, b.q, b.load_index)), rel=1e-12)
    assert b.rate == pytest.approx(b.info.sum() / b.time_s) and int(np.argmax(b.rates)) == b.load_index  # the best load's batch


def _settings(**kw):
    base = dict(strategy="batched", batch_size=3, target=1e-4, max_experiments=6, seed=3, n_candidates=256, laplace_draws=400, refine=False,
                final_method="laplace")
    return CampaignSettings(**(base | kw))


def test_batched_campaign_records_batches_hangs_each_load_once_and_clocks_it(tmp_path):
    from stiffbayes.campaign.backends import make_backends
    from stiffbayes.campaign.loop import run_campaign
    from stiffbayes.campaign.sim_clock import clocked
    from stiffbayes.campaign.store import CampaignStore

    base = demo_config(3)
    cfg = CampaignConfig(rig=base.rig, settings=_settings(), simulation=base.simulation, source="test")
    home = home_pose(cfg.rig.robot, cfg.rig.envelope, None)
    backends = clocked(make_backends(cfg, home), cfg.rig)
    applied = []
    inner = backends.load_handler

    class Counting:
        def apply(self, robot, load, name):
            applied.append(name)
            inner.apply(robot, load, name)

        def remove(self, robot, load, name):
            inner.remove(robot, load, name)

    import dataclasses

    backends = dataclasses.replace(backends, load_handler=Counting())
    res = run_campaign(cfg, tmp_path / "b.db", backends=backends, progress=False)
    assert res.n_experiments == 6
    with CampaignStore(tmp_path / "b.db", create=False) as st:
        exps = st.experiments()
    m = exps[exps.status == "measured"]
    assert m["batch"].notna().all() and set(m["batch"]) == {0, 1}
    for bid, g in m.groupby("batch"):
        assert g["load_index"].nunique() == 1  # one load per batch
        assert sorted(g["batch_order"]) == list(range(len(g)))
        assert all("load batch of" in r and "information" in r and "s predicted" in r for r in g["reason"])
    assert len(applied) == 2  # the operator hangs a mass once per batch, not once per experiment
    ok, _ = pose_ok(cfg.rig.robot, cfg.rig.envelope, np.stack(m["q"].to_list()))
    assert np.all(np.asarray(ok))
    clock = backends.robot
    assert len(clock.loaded_at_s) == 6 and np.all(np.diff(clock.loaded_at_s) > 0)
    assert clock.state == clock.cost.unloaded_index  # the last load came off
    # two load changes per batch (60 s each by default) instead of two per experiment
    assert 4 * 60.0 < clock.clock_s < 6 * (2 * 60.0)


CONFIG = """
store = "kill.db"
[campaign]
strategy = "batched"
batch_size = 4
target = 0.0001
max_experiments = 6
dwell_s = 0.3
seed = 11
n_candidates = 256
laplace_draws = 400
final_method = "laplace"
[simulation]
truth_seed = 11
seed = 11
[rig]
name = "kill-batches"
robot = "ur5"
[rig.sensors.tracker]
type = "point_tracker"
offset = [0.20, 0.0, 0.10]
sigma = 2e-5
[rig.loads.mass_x]
type = "hanging_mass"
mass = 2.5
offset = [0.45, 0.0, 0.0]
[rig.loads.pull_y]
type = "force_pull"
force = 80.0
direction = [0.0, 1.0, 0.0]
offset = [0.0, 0.0, 0.05]
payload = 0.3
[rig.safety]
box_lo = [-1.0, -1.0, 0.0]
box_hi = [1.0, 1.0, 1.1]
sigma_min = 0.05
"""


@pytest.mark.slow  # two CLI subprocesses (each compiles unless the cache is warm)
def test_sigkill_inside_a_batch_then_resume_loses_nothing(tmp_path, tmp_path_factory):
    from test_campaign_kill import _kill_after, _measured_readings, cache_env, cli_command

    import pandas as pd

    from stiffbayes.campaign.store import CampaignStore, integrity_check

    cfg = tmp_path / "campaign.toml"
    cfg.write_text(CONFIG)
    store = tmp_path / "kill.db"
    env = cache_env(tmp_path_factory)
    proc = subprocess.Popen(cli_command() + ["campaign", "run", "--config", str(cfg), "--no-progress"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the 3rd experiment row appears once the 2nd of the first batch is measured: killed in the batch's loaded pass
    assert _kill_after(proc, store, 3, 0.2), "the campaign ended before it could be killed"
    ok, msgs = integrity_check(store)
    assert ok, msgs
    snap = _measured_readings(store)
    with CampaignStore(store, create=False) as st:
        before = st.experiments()
    assert len(snap) > 0 and before.loc[before.status == "measured", "batch"].eq(0).all()
    out = subprocess.run(cli_command() + ["campaign", "resume", str(store), "--no-progress"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    final = _measured_readings(store)
    assert set(snap.index) <= set(final.index)
    pd.testing.assert_frame_equal(snap, final.loc[snap.index])  # every completed reading survived, unchanged
    with CampaignStore(store, create=False) as st:
        exps = st.experiments()
        frame, _ = st.readings_table()
        camp = st.campaign()
    assert camp["status"] == "finished" and (exps.status == "measured").sum() == 6
    failed = exps[exps.status == "failed"]
    assert all("interrupted" in r for r in failed.reason)
    assert not set(frame.experiment) & set(failed.experiment)  # no reading of an interrupted experiment is used
    m = exps[exps.status == "measured"]
    for bid, g in m.dropna(subset=["batch"]).groupby("batch"):
        assert g["load_index"].nunique() == 1 and g["batch_order"].is_unique
    assert m["batch"].dropna().max() >= 1  # the rest of the interrupted batch was replanned as a new batch
