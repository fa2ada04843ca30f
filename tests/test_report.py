"""The HTML report (stiffbayes.campaign.report): self-contained, complete, and it renders.

The rendering check opens the file in headless Chromium (no network: the file must
carry everything) and asks the screenshot for the figures' colours.
"""

from __future__ import annotations

import base64
import re
import shutil
import subprocess

import numpy as np
import pytest

import stiffbayes  # noqa: F401
from stiffbayes.campaign import loop as C
from stiffbayes.campaign.report import report_html, write_report
from stiffbayes.campaign.rig import rig_from_dict

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
SECTIONS = ("Stiffness per joint", "Posterior of each joint", "Interval half-width against the number of experiments",
            "Chosen poses and loads", "Dexterity map with the measured poses", "Diagnostics", "Does the model fit the data?",
            "Measurement table")


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    rig = rig_from_dict({
        "robot": "ur5",
        "sensors": {"tracker": {"type": "point_tracker", "offset": [0.2, 0.0, 0.1], "sigma": 2e-5}},
        "loads": {"mass": {"type": "hanging_mass", "mass": 2.5, "offset": [0.45, 0.0, 0.0]},
                  "pull": {"type": "force_pull", "force": 80.0, "direction": [1.0, 0.0, 0.0], "offset": [0.0, 0.0, 0.05]}},
        "safety": {"box_lo": [-1.0, -1.0, 0.0], "box_hi": [1.0, 1.0, 1.1], "sigma_min": 0.05},
    }, where="report rig")
    cfg = C.CampaignConfig(rig=rig, settings=C.CampaignSettings(strategy="random", target=1e-4, max_experiments=3, seed=2, n_candidates=256,
                                                              laplace_draws=400, final_method="laplace"),
                           simulation=C.simulation_from_dict({"truth_seed": 2, "seed": 2}, rig.robot, "sim"))
    d = tmp_path_factory.mktemp("report")
    res = C.run_campaign(cfg, d / "store.db", progress=False)
    res.posterior.to_netcdf(d / "post.nc")
    return res, d


def test_report_is_self_contained_and_complete(campaign, tmp_path):
    res, d = campaign
    out = write_report(d / "store.db", tmp_path / "r.html")
    text = out.read_text()
    for s in SECTIONS:
        assert s in text, s
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//|file:)""", text)  # nothing outside the file
    imgs = re.findall(r"data:image/png;base64,([A-Za-z0-9+/=]+)", text)
    assert len(imgs) == 5  # posteriors, history, poses, dexterity, residuals
    assert all(base64.b64decode(b)[:8] == b"\x89PNG\r\n\x1a\n" for b in imgs)
    summ = res.summary()
    for r in summ.itertuples():
        assert f"±{100 * r.rel_halfwidth:.1f}%" in text
    assert text.count("<tr") >= 1 + 6 + 3 + 3 * 3  # summary, experiments and the 9 readings
    # the store's posterior is the campaign's final fit
    assert f"{summ['median'].iloc[0]:.4g}" in text


def test_report_cli_from_posterior_and_store(campaign, tmp_path, capsys):
    from stiffbayes.cli import main

    res, d = campaign
    with pytest.raises(SystemExit) as exc:
        main(["report", str(d / "post.nc"), "--store", str(d / "store.db"), "--out", str(tmp_path / "r.html")])
    assert exc.value.code in (0, None)
    assert "Chosen poses and loads" in (tmp_path / "r.html").read_text()
    # a posterior alone gives the summary, the posteriors and the diagnostics
    alone = report_html(d / "post.nc")
    assert "Posterior of each joint" in alone and "Chosen poses" not in alone
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["report", str(tmp_path / "missing.nc"), "--out", str(tmp_path / "x.html")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.nc" in err[0] and "not found" in err[0]


def test_report_renders_in_headless_chromium(campaign, tmp_path):
    from matplotlib.image import imread

    res, d = campaign
    html_path = write_report(d / "store.db", tmp_path / "render.html", truth=None)
    png = tmp_path / "shot.png"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={png}",
           "--window-size=1200,1600", html_path.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert png.is_file(), proc.stderr[-2000:]
    img = imread(png)[..., :3]
    assert img.shape[:2] == (1600, 1200)
    rgb = np.round(img * 255).astype(np.int64)
    colours = np.unique(rgb.reshape(-1, 3) @ np.array([65536, 256, 1]))
    assert colours.size > 300  # text alone gives a few grey levels; the figures bring many colours
    assert rgb.std() > 20
    # the posterior histograms (#7aa6d6) and their interval band (#f4a261 at alpha 0.25 over white) are visible
    hist_blue = np.all(np.abs(rgb - [122, 166, 214]) <= 12, axis=-1)
    assert hist_blue.sum() > 2000
    lower = rgb[800:]  # the lower half of the first screen holds figures, not only text
    assert np.unique(lower.reshape(-1, 3) @ np.array([65536, 256, 1])).size > 100
