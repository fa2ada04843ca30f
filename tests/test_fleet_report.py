"""The fleet report (stiffbayes.fleet.report) and the fleet population commands, end to end."""

from __future__ import annotations

import math
import shutil
import subprocess
import tomllib

import numpy as np
import pytest

import stiffbayes  # noqa: F401
from stiffbayes.cli import main
from stiffbayes.fleet.population import PopulationPosterior, record_from_draws
from stiffbayes.fleet.report import fleet_report_html, write_fleet_report

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
K0 = np.log([1e5, 1e5, 5e4, 1e4, 1e4, 1e4])
EVIL = '<script>alert("x")</script>&'


def _records():
    rng = np.random.default_rng(0)
    recs = []
    for r in range(8):
        th = K0 + 0.15 * rng.standard_normal(6)
        rid = EVIL if r == 0 else f"ur5-{r:02d}"
        for v, t in enumerate((0.0, 1.5, 3.0)):
            m = th.copy()
            if r == 1:
                m[2] += math.log(1 - 0.15 * t / 3)  # robot 1's joint 3 wears
            recs.append(record_from_draws(rid, "ur5", t, m + 0.015 * rng.standard_normal((800, 6))))
    mu = K0 + 0.04 * rng.standard_normal((2, 300, 6))
    tau = np.abs(0.15 + 0.03 * rng.standard_normal((2, 300, 6)))
    pop = PopulationPosterior("ur5", tuple(sorted({r.robot_id for r in recs})), mu, tau, np.repeat(mu[:, :, None, :], 8, axis=2))
    return recs, pop


def test_report_html_escapes_and_has_no_script():
    recs, pop = _records()
    text = fleet_report_html(recs, pop, title="fleet <b>x</b>")
    assert "<script" not in text.lower() and EVIL not in text
    assert html_escaped(EVIL) in text and "fleet &lt;b&gt;x&lt;/b&gt;" in text
    assert text.count("data:image/png;base64,") == 2
    assert "<b>1</b> joint(s) flagged" in text and "ur5-01" in text


def html_escaped(s):
    import html

    return html.escape(s)


def test_report_renders_in_headless_chromium(tmp_path):
    from matplotlib.image import imread

    recs, pop = _records()
    path = write_fleet_report(recs, tmp_path / "fleet.html", pop)
    png = tmp_path / "shot.png"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={png}",
           "--window-size=1200,2400", path.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert png.is_file(), proc.stderr[-2000:]
    rgb = np.round(imread(png)[..., :3] * 255).astype(np.int64)
    assert rgb.shape[:2] == (2400, 1200)
    assert np.unique(rgb.reshape(-1, 3) @ np.array([65536, 256, 1])).size > 300
    # the flag's red (#d62828), the robots' blue (#3b6ea8) and the predictive band (#f4a261 at alpha 0.25 over white)
    def near(c, tol=10):
        return int(np.all(np.abs(rgb - c) <= tol, axis=-1).sum())
    assert near([214, 40, 40]) > 50
    assert near([59, 110, 168]) > 500
    band = np.round(0.25 * np.array([244, 162, 97]) + 0.75 * 255)
    assert near(band, 8) > 5000


@pytest.fixture(scope="module")
def sim_fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    with pytest.raises(SystemExit) as exc:
        main(["fleet", "simulate", "--robots", "2", "--age", "1", "--visits", "2", "--joint", "3", "--target", "0.35",
              "--max-experiments", "6", "--out", str(d / "sim"), "--seed", "4"])
    assert exc.value.code == 0
    return d


def test_fleet_commands_end_to_end(sim_fleet, capsys):
    d = sim_fleet
    man = __import__("json").loads((d / "sim" / "fleet.json").read_text())
    assert len(man["campaigns"]) == 4 and man["robots"][0]["aged_joint"] == 3 and man["robots"][1]["aged_joint"] is None
    k0, k1 = (np.asarray(c["truth"]["k_true"]) for c in man["campaigns"][:2])
    np.testing.assert_allclose(k1 / k0, [1, 1, 0.85, 1, 1, 1])
    for argv in (["fleet", "fit", "--model", "ur5", "--store", str(d / "sim"), "--out", str(d / "pop.nc"), "--chains", "2",
                  "--samples", "200", "--warmup", "200"],
                 ["fleet", "prior", "--model", "ur5", "--population", str(d / "pop.nc"), "--out", str(d / "prior.toml"), "--inflate", "2"],
                 ["fleet", "wear", "--store", str(d / "sim")],
                 ["fleet", "report", "--store", str(d / "sim"), "--population", str(d / "pop.nc"), "--out", str(d / "fleet.html")]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "population of 2 ur5 robots" in out and "fleet report ->" in out
    pop = PopulationPosterior.from_netcdf(d / "pop.nc")
    doc = tomllib.loads((d / "prior.toml").read_text())["prior"]
    np.testing.assert_allclose(doc["log_k_sd"], 2 * pop.predictive()[1])
    html = (d / "fleet.html").read_text()
    assert "<script" not in html and "ur5-s4-00" in html


def test_fleet_command_errors_are_one_line(tmp_path, capsys):
    for argv, what in ((["fleet", "fit", "--store", str(tmp_path / "nowhere"), "--out", str(tmp_path / "p.nc")], "nowhere"),
                       (["fleet", "prior", "--population", str(tmp_path / "missing.nc"), "--out", str(tmp_path / "p.toml")], "missing.nc"),
                       (["fleet", "simulate", "--robots", "0", "--out", str(tmp_path / "s")], "robots")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0], err
    assert not (tmp_path / "p.nc").exists() and not (tmp_path / "p.toml").exists()


def test_records_from_a_fleet_store_match_the_sqlite_ones(sim_fleet):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from pg_cluster import PgCluster, PgClusterError

    from stiffbayes.fleet.import_sqlite import import_sqlite
    from stiffbayes.fleet.population import load_records
    from stiffbayes.fleet.store_pg import RobotIdentity, locate

    try:
        pg = PgCluster().start()
    except PgClusterError as exc:
        pytest.fail(str(exc))
    try:
        url = pg.create_database("fleet_population")
        lite = load_records(sim_fleet / "sim", model="ur5")
        for r in lite:
            import_sqlite(Path(r.source), locate(url), robot=RobotIdentity(r.robot_id, "ur5"))
        pgr = load_records(url, model="ur5")
    finally:
        pg.stop()
    assert sorted(r.robot_id for r in pgr) == sorted(r.robot_id for r in lite)
    key = {(r.robot_id, round(float(r.log_k_mean[0]), 12)): r for r in lite}
    for r in pgr:
        twin = key[(r.robot_id, round(float(r.log_k_mean[0]), 12))]
        np.testing.assert_array_equal(r.log_k_mean, twin.log_k_mean)
        np.testing.assert_array_equal(r.prior_sd, twin.prior_sd)
        assert r.model == "ur5" and "campaign" in r.source and r.time > 2000
