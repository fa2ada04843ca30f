"""`stiffbayes demo` reaches its target (every joint ±10 % at 95 %) within its 40 experiments.

Runs the real command in a subprocess (as `make demo` does) and checks what it wrote:
the store, the NUTS posterior and the report, against the hidden truth of the demo.
Its wall time is measured by experiments/design_benchmark.py's note and the report,
not asserted here.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from stiffbayes.campaign.loop import demo_config
from stiffbayes.campaign.store import CampaignStore, integrity_check
from stiffbayes.inference.posterior import Posterior


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("stiffbayes")
    return [str(script)] if script.exists() else [sys.executable, "-m", "stiffbayes"]


def test_demo_reaches_target(tmp_path, tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "jax-compilation-cache"
    cache.mkdir(exist_ok=True)
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    out = tmp_path / "demo-out"
    proc = subprocess.run(_cli() + ["demo", "--seed", "0", "--out", str(out), "--no-progress"], env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "target ±10% reached" in proc.stdout
    assert "median [Nm/rad]" in proc.stdout  # the summary table is printed
    for name in ("store.db", "posterior.nc", "report.html"):
        assert (out / name).is_file(), name
    post = Posterior.from_netcdf(out / "posterior.nc")
    assert post.method == "nuts"
    s = post.summary(0.95, warn=False)
    assert s["identified"].all()
    assert (s["rel_halfwidth"] <= 0.10).all(), s
    assert (s["r_hat"] < 1.01).all()
    truth = np.asarray(demo_config(0).simulation["k_true"])
    # the truth lies well inside the posterior: |log(median / truth)| < 2 half-widths (~4 sd)
    assert np.all(np.abs(np.log(s["median"].to_numpy() / truth)) < 2 * s["rel_halfwidth"].to_numpy())
    ok, msgs = integrity_check(out / "store.db")
    assert ok, msgs
    with CampaignStore(out / "store.db", create=False) as st:
        assert st.campaign()["status"] == "finished"
        n = int((st.experiments().status == "measured").sum())
    assert 6 <= n <= 40
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 4


def test_demo_realistic_runs_a_short_campaign(tmp_path, tmp_path_factory):
    """``demo --realistic``: the same campaign on the realistic simulator (issue 12), 2 experiments."""
    cache = tmp_path_factory.getbasetemp() / "jax-compilation-cache"
    cache.mkdir(exist_ok=True)
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    out = tmp_path / "demo-out"
    proc = subprocess.run(_cli() + ["demo", "--seed", "1", "--out", str(out), "--no-progress", "--realistic", "--max-experiments", "2"],
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "realistic simulator: drift_per_s, fixture, harmonic_drive, hysteresis, links" in proc.stdout
    assert "2 experiments, stopped: max_experiments" in proc.stdout
    with CampaignStore(out / "store.db", create=False) as st:
        sim = st.campaign()["config"]["simulation"]
    assert set(sim["effects"]) >= {"harmonic_drive", "hysteresis", "links", "fixture"}
    np.testing.assert_allclose(sim["effects"]["harmonic_drive"]["k2"], demo_config(1).simulation["k_true"])
