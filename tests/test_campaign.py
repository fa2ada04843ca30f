"""The campaign loop (stiffbayes.campaign.loop): store contents, resume, routes, stopping rule.

Everything runs on the simulated UR5 with the exact elastostatic model; the oracles are
the store's own measurement table refitted independently, the safety layer's
check_motion, Posterior.summary and closed-form log-normal quantiles.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import stiffbayes  # noqa: F401  (float64)
from stiffbayes.campaign import loop as C
from stiffbayes.campaign.export import export_table
from stiffbayes.campaign.results import relative_halfwidths, target_reached
from stiffbayes.campaign.rig import rig_from_dict
from stiffbayes.campaign.store import CampaignStore, integrity_check
from stiffbayes.campaign.store_schema import StoreError
from stiffbayes.errors import ConfigurationError, HardwareError, SafetyError

# two sensors, so that an experiment has two reading transactions (a kill can fall between)
RIG = {
    "name": "test-rig",
    "robot": "ur5",
    "sensors": {
        "tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5},
        "gauge": {"type": "dial_gauge", "axis": [0.0, 0.0, 1.0], "offset": [0.2, 0.0, 0.1], "sigma": 2e-6},
    },
    "loads": {
        "mass": {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0]},
        "pull": {"type": "force_pull", "force": 80.0, "direction": [1.0, 0.0, 0.0], "offset": [0.0, 0.0, 0.05]},
    },
    "safety": {"table_z": 0.0, "clearance": 0.05, "box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
}
SETTINGS = dict(strategy="random", target=1e-4, max_experiments=4, seed=5, n_candidates=256, laplace_draws=400, final_method="laplace")


def _config(**settings):
    rig = rig_from_dict(RIG, where="test rig")
    s = C.CampaignSettings(**{**SETTINGS, **settings})
    sim = C.simulation_from_dict({"truth_seed": 5, "seed": 5}, rig.robot, "test")
    return C.CampaignConfig(rig=rig, settings=s, simulation=sim, source="test")


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A finished 4-experiment random campaign."""
    path = tmp_path_factory.mktemp("camp") / "c.db"
    cfg = _config()
    res = C.run_campaign(cfg, path, progress=False)
    return cfg, res, path


def test_result_and_store(done):
    cfg, res, path = done
    assert res.n_experiments == 4 and res.stopped_reason == "max_experiments" and not res.reached_target
    assert res.history.shape == (4, 6) and res.history_n.tolist() == [1, 2, 3, 4]
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.n_experiments = 5
    with pytest.raises(ValueError):
        res.history[0, 0] = 0.0
    ok, msgs = integrity_check(path)
    assert ok, msgs
    with CampaignStore(path, create=False) as st:
        assert st.campaign()["status"] == "finished"
        frame, side = st.readings_table()
        exps = st.experiments()
        reads = st.readings()
    assert (exps.status == "measured").sum() == 4
    assert len(frame) == 4 * (3 + 1)  # point tracker 3 components + dial gauge 1
    # value = loaded - unloaded, exactly as read
    np.testing.assert_array_equal(reads["value"].to_numpy(), reads["loaded"].to_numpy() - reads["unloaded"].to_numpy())
    # the stored wrench is the model wrench of the stored load at the stored (actual) pose
    from stiffbayes.mechanics.loads import load_from_dict, wrench_base

    for r in exps.itertuples():
        w = np.asarray(wrench_base(cfg.rig.robot, load_from_dict(r.load), r.q))
        np.testing.assert_allclose(r.wrench, w, rtol=0, atol=1e-12)
    # the stopping quantity equals Posterior.summary's on the same draws
    h, *_ = relative_halfwidths(res.posterior.log_k_draws(), 0.95)
    np.testing.assert_allclose(h, res.summary()["rel_halfwidth"].to_numpy(), rtol=1e-12)
    np.testing.assert_allclose(res.history[-1], h, rtol=1e-12)  # the last update is the final Laplace fit


def test_posterior_equals_independent_fit_of_exported_table(done, tmp_path):
    """The campaign's posterior is the fit of its exported measurement table (MAP to 1e-6)."""
    from stiffbayes.inference.fits import fit

    cfg, res, path = done
    table, _ = export_table(path, tmp_path / "data.csv")
    post = fit(table, method="laplace", num_chains=1, num_samples=400, progress=False)
    np.testing.assert_allclose(post.info["map_log_k"], res.posterior.info["map_log_k"], rtol=0, atol=1e-6)


def test_export_cli_writes_the_measurement_table(done, tmp_path, capsys):
    from stiffbayes.cli import main
    from stiffbayes.data.table import read_table

    cfg, res, path = done
    with pytest.raises(SystemExit) as exc:
        main(["campaign", "export", str(path), "--out", str(tmp_path / "data.csv")])
    assert exc.value.code in (0, None)
    ds = read_table(tmp_path / "data.csv")
    with CampaignStore(path, create=False) as st:
        frame, _ = st.readings_table()
    np.testing.assert_array_equal(ds.frame["value"].to_numpy(), frame["value"].to_numpy())
    assert ds.meta.robot_ref == "ur5" and set(ds.meta.sensors) == {"tracker", "gauge"}


def test_every_measured_pose_was_a_safe_route(done):
    from stiffbayes.hardware.safety import check_motion, pose_ok

    cfg, res, path = done
    rig = cfg.rig
    home = C.home_pose(rig.robot, rig.envelope)
    with CampaignStore(path, create=False) as st:
        q = np.stack(st.experiments()["q"].to_numpy())
    assert np.all(np.asarray(pose_ok(rig.robot, rig.envelope, q)[0]))
    for qi in q:  # each pose is reachable straight from home (the pool's guarantee)
        check_motion(rig.robot, rig.envelope, home, qi, 0.5, 1.0, 0.0)


def test_second_session_on_a_store_is_refused(done, capsys):
    """While one process runs a session on a store, a resume elsewhere is refused before
    it touches the store (it would command the robot from two processes)."""
    from test_store import _holder

    from stiffbayes.cli import main

    cfg, res, path = done
    with CampaignStore(path, create=False) as st:
        before = (st.campaign()["status"], st.campaign()["updated"], len(st.readings()))
    proc = _holder(path)
    try:
        with pytest.raises(StoreError, match=rf"another campaign session \(pid {proc.pid}\)"):
            C.resume_campaign(path, progress=False)
        with pytest.raises(SystemExit) as exc:
            main(["campaign", "resume", str(path)])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"pid {proc.pid}" in err[0]
        with pytest.raises(StoreError, match="another campaign session"):
            C.run_campaign(cfg, path, progress=False)
    finally:
        proc.kill()
        proc.wait()
    with CampaignStore(path, create=False) as st:
        assert (st.campaign()["status"], st.campaign()["updated"], len(st.readings())) == before


def test_wire_potentiometer_range_bounds_every_measured_pose(tmp_path):
    """A rig whose wire declares its measuring range: the campaign never measures (or
    passes through, check_motion's job, tests/test_safety.py) a pose outside it."""
    import stiffbayes as sb

    anchor, offset, (lo, hi) = WIRE["anchor"], WIRE["offset"], WIRE["range"]  # home (UR_HOME) is at 1.06 m
    rig_doc = {**RIG, "sensors": {**RIG["sensors"], "wire": WIRE}}
    rig = rig_from_dict(rig_doc, where="wire rig")
    assert rig.envelope.wire_names == ("wire",)
    cfg = dataclasses.replace(_config(max_experiments=3), rig=rig)
    res = C.run_campaign(cfg, tmp_path / "w.db", progress=False)
    with CampaignStore(tmp_path / "w.db", create=False) as st:
        exps = st.experiments()
        measured = np.stack(exps[exps.status == "measured"].q.to_list())
        assert C.config_from_store(st).rig.envelope.wires == rig.envelope.wires  # the range is kept with the rig
    assert res.n_experiments == 3 and measured.shape == (3, 6)
    t = np.asarray(sb.fk(rig.robot, measured))
    d = np.linalg.norm(t[:, :3, :3] @ np.asarray(offset) + t[:, :3, 3] - np.asarray(anchor), axis=1)
    assert np.all((d >= lo) & (d <= hi)), d
    # the pool the campaign draws from obeys it too, and it does bite: many random poses fail it
    pool = C.candidate_pool(rig.robot, rig.envelope, C.home_pose(rig.robot, rig.envelope), 64, seed=1)
    tp = np.asarray(sb.fk(rig.robot, pool))
    dp = np.linalg.norm(tp[:, :3, :3] @ np.asarray(offset) + tp[:, :3, 3] - np.asarray(anchor), axis=1)
    assert np.all((dp >= lo) & (dp <= hi))
    free = C.candidate_pool(rig.robot, rig.envelope.replace(wires=(), wire_names=()), C.home_pose(rig.robot, rig.envelope), 64, seed=1)
    tf = np.asarray(sb.fk(rig.robot, free))
    df = np.linalg.norm(tf[:, :3, :3] @ np.asarray(offset) + tf[:, :3, 3] - np.asarray(anchor), axis=1)
    assert np.mean((df < lo) | (df > hi)) > 0.2


def test_interrupted_experiment_is_redone_never_half_used(tmp_path):
    """The state a kill between two reading transactions leaves: redone, its reading unused."""
    path = tmp_path / "k.db"
    C.run_campaign(_config(max_experiments=2), path, progress=False)
    with CampaignStore(path) as st:
        before = st.readings()
        frame_before, _ = st.readings_table()
        e = st.experiments().iloc[0]
        st.set_status("running")
        # a planned experiment with one of its two sensors read: the kill point
        i = st.add_experiment(e.q, e.load, load_index=int(e.load_index), criterion="random")
        st.record_reading(i, "tracker", np.zeros(3), np.full(3, 1e-3), sigma=2e-5)
        j = st.add_experiment(e.q, e.load, load_index=int(e.load_index), criterion="random")  # killed before any reading
    res = C.resume_campaign(path, progress=False, max_experiments=4)
    assert res.n_experiments == 4
    with CampaignStore(path, create=False) as st:
        exps = st.experiments().set_index("experiment")
        frame, _ = st.readings_table()
        after = st.readings()
    assert exps.loc[i, "status"] == "failed" and exps.loc[j, "status"] == "failed"
    assert "interrupted" in exps.loc[i, "reason"]
    redo = exps[(exps.status == "measured") & (exps.index > j)]
    assert len(redo) == 2  # both redone with their pose and load
    for r in redo.itertuples():
        np.testing.assert_array_equal(r.q, e.q)  # the simulated robot reaches the pose exactly (q_noise = 0)
    assert i not in set(frame["experiment"]) and j not in set(frame["experiment"])
    # every completed reading survived unchanged
    merged = before.merge(after, on="id", suffixes=("", "_after"))
    assert len(merged) == len(before)
    np.testing.assert_array_equal(merged["value"], merged["value_after"])
    assert set(frame_before["experiment"]) <= set(frame["experiment"])
    assert len(frame) == 4 * 4
    assert integrity_check(path)[0]


def test_resume_of_a_finished_campaign_only_refits(tmp_path, capsys):
    path = tmp_path / "f.db"
    first = C.run_campaign(_config(max_experiments=2), path, progress=False)
    again = C.resume_campaign(path, progress=True)
    err = capsys.readouterr().err
    assert "campaign (random)" in err and "±" in err  # the progress bar, with the interval widths
    assert again.n_experiments == 2
    np.testing.assert_allclose(again.posterior.info["map_log_k"], first.posterior.info["map_log_k"], atol=1e-6)
    with pytest.raises(stiffbayes.errors.DataError, match="already holds a campaign"):
        C.run_campaign(_config(), path, progress=False)


WIRE = {"type": "wire_potentiometer", "anchor": [0.5, 0.3, 0.0], "offset": [0.2, 0.0, 0.1], "sigma": 1e-5, "range": [0.6, 1.15]}


@pytest.mark.parametrize("wire", [False, True])
def test_reachable_from_is_sound_against_check_motion(wire):
    """Every path the batched filter accepts passes the safety layer's own path check
    (also with a ranged wire potentiometer on the rig)."""
    from stiffbayes.hardware.safety import check_motion, pose_ok

    rig = rig_from_dict({**RIG, "sensors": {**RIG["sensors"], "wire": WIRE}} if wire else RIG, where="test rig")
    robot, env = rig.robot, rig.envelope
    assert len(env.wires) == int(wire)
    home = C.home_pose(robot, env)
    rng = np.random.default_rng(0)
    q = rng.uniform(home - math.pi, home + math.pi, (512, 6))
    q = q[np.asarray(pose_ok(robot, env, q)[0])][:40]
    ok = C.reachable_from(robot, env, home, q)
    assert 0 < ok.sum() < len(q)  # both outcomes occur
    for qi in q[ok]:
        check_motion(robot, env, home, qi, 0.5, 1.0, 0.0)
    refused = 0
    for qi in q[~ok]:
        try:
            check_motion(robot, env, home, qi, 0.5, 1.0, 0.0)
        except SafetyError:
            refused += 1
    assert refused >= 0.5 * (~ok).sum()  # the filter is conservative, not arbitrary


def test_plan_route_direct_via_home_or_refused():
    rig = rig_from_dict(RIG, where="test rig")
    robot, env = rig.robot, rig.envelope
    home = C.home_pose(robot, env)
    pool = C.candidate_pool(robot, env, home, 64, seed=1)
    kw = dict(speed=0.5, acc=1.0, payload_kg=0.0)
    assert len(C.plan_route(robot, env, home, pool[0], home, **kw)) == 1
    routes = [len(C.plan_route(robot, env, a, b, home, **kw)) for a, b in zip(pool[:20], pool[20:40])]
    assert set(routes) <= {1, 2}
    bad = np.zeros(6)  # q = 0: the arm stretched horizontally at table height
    with pytest.raises(SafetyError):
        C.plan_route(robot, env, home, bad, home, **kw)


def test_relative_halfwidth_closed_form_and_rule():
    """For log k ~ N(mu, s^2): h = (e^{z s} - e^{-z s}) / 2 with z = 1.95996."""
    s = 0.05
    draws = np.random.default_rng(1).normal(np.log([1e4, 1e5]), s, (200_000, 2))
    h, med, lo, hi = relative_halfwidths(draws, 0.95)
    z = 1.959963984540054
    np.testing.assert_allclose(h, math.sinh(z * s), rtol=5e-3)
    np.testing.assert_allclose(med, [1e4, 1e5], rtol=1e-3)
    assert target_reached([0.05, 0.5], (0,), 0.1) and not target_reached([0.05, 0.5], (0, 1), 0.1)
    assert target_reached([0.5, 0.5], (), 0.1)


class _Prompt:
    def __init__(self, answers):
        self.answers, self.asked = list(answers), []

    def __call__(self, msg):
        self.asked.append(msg)
        if not self.answers:
            raise EOFError
        return self.answers.pop(0)


class _Robot:
    def __init__(self):
        self.calls = []

    def apply_load(self, load):
        self.calls.append("apply")

    def remove_load(self):
        self.calls.append("remove")


def test_operator_load_handler():
    p, r = _Prompt(["", ""]), _Robot()
    h = C.OperatorLoadHandler(prompt=p, out=lambda s: None)
    h.apply(r, object(), "mass")
    h.remove(r, object(), "mass")
    assert r.calls == ["apply", "remove"] and "Hang load 'mass'" in p.asked[0] and "Remove" in p.asked[1]
    with pytest.raises(HardwareError, match="aborted"):
        C.OperatorLoadHandler(prompt=_Prompt(["a"])).apply(r, object(), "mass")
    with pytest.raises(HardwareError, match="no answer"):
        C.OperatorLoadHandler(prompt=_Prompt([])).apply(r, object(), "mass")
    assert r.calls == ["apply", "remove"]  # nothing applied without the operator's confirmation


def test_real_robot_does_not_move_unless_armed(tmp_path):
    from stiffbayes.hardware.sim import SimulatedRobot, SimulatedSensor

    cfg = _config()
    rig = cfg.rig
    sim = SimulatedRobot(rig.robot, cfg.simulation["k_true"], q_start=C.home_pose(rig.robot, rig.envelope))
    b = C.Backends(robot=sim, sensors=lambda i: {n: SimulatedSensor(sim, s) for n, s in rig.sensors.items()},
                   load_handler=C.AutomaticLoadHandler(), is_real=True)
    with pytest.raises(SafetyError, match="not armed"):
        C.run_campaign(cfg, tmp_path / "r.db", backends=b, armed=False, progress=False)
    assert sim.n_moves == 0
    with CampaignStore(tmp_path / "r.db", create=False) as st:
        assert st.campaign()["status"] == "stopped"
        assert len(st.refusals()) == 1 and (st.experiments().status == "refused").all()


def test_config_errors_name_file_and_key(tmp_path, capsys):
    from stiffbayes.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('store = "x.db"\n[campaign]\nstrategy = "adaptive"\nbudget = 3\n[rig]\nrobot = "ur5"\n')
    with pytest.raises(ConfigurationError, match=r"bad\.toml \[campaign\]: unknown key 'budget'"):
        C.load_campaign_config(bad)
    with pytest.raises(SystemExit) as exc:
        main(["campaign", "run", "--config", str(bad)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key 'budget'" in err[0]
    with pytest.raises(ConfigurationError, match="strategy"):
        C.CampaignSettings(strategy="greedy")
    # a real-robot rig whose sensor has no serial device is refused before anything connects
    hw = {**RIG, "hardware": {"robot": "ur", "host": "127.0.0.1"}}
    cfg = C.CampaignConfig(rig=rig_from_dict(hw, where="ur rig"), settings=C.CampaignSettings(**SETTINGS))
    with pytest.raises(ConfigurationError, match=r"ur rig \[hardware\]: rig sensor 'tracker' has no serial device"):
        C.make_backends(cfg, np.zeros(6))
    # an unknown robot kind is refused where the rig is read
    with pytest.raises(ConfigurationError, match=r"kuka rig \[hardware\]: key 'robot' must be one of"):
        rig_from_dict({**RIG, "hardware": {"robot": "kuka", "host": "127.0.0.1"}}, where="kuka rig")


def test_dry_run_prints_fixed_plans_without_a_store(tmp_path, capsys):
    lines = []
    cfg = dataclasses.replace(_config(), store=tmp_path / "never.db")
    plans = C.dry_run(cfg, n=3, strategy="thesis", out=lines.append)
    assert len(plans) == 3 and len(lines) == 4 and "nothing moves" in lines[0]
    assert all("thesis protocol" in ln for ln in lines[1:])
    assert not (tmp_path / "never.db").exists()
