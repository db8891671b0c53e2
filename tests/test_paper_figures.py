"""examples/paper_figures.py at tiny sizes: six real images and the numbers behind them."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

import cfc_torch as ct

ROOT = Path(__file__).resolve().parents[1]
NAMES = ["fig2_x1.png", "fig3_x2.png", "fig4_x3.png", "fig5_theta.png", "fig6_r.png", "fig7_u_v.png"]


def _load():
    spec = importlib.util.spec_from_file_location("example_paper_figures", ROOT / "examples" / "paper_figures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_figures_are_six_real_images_and_the_metrics_match_simulate(tmp_path, capsys, ex1):
    pytest.importorskip("matplotlib")
    import matplotlib.image as mpimg
    import numpy as np

    mod = _load()
    out = tmp_path / "figs"
    rc = mod.main(["--paths", "4", "--horizon", "0.3", "--record-every", "10", "--no-compile", "--out", str(out)])
    assert rc == 0
    assert sorted(p.name for p in out.glob("*.png")) == sorted(NAMES)
    for name in NAMES:
        img = mpimg.imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
        rgb = (img[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
        assert len(np.unique(rgb, axis=0)) > 50, name  # curves, bands and text, not a blank canvas
        assert (rgb < 128).all(axis=1).mean() > 0.002, name  # dark pixels: axes, labels, the bounds
    meta = json.loads((out / "figures.json").read_text())
    assert meta["figures"] == NAMES and meta["paths"] == 4 and list(meta["metrics"]) == ["paper", "tuned"]
    # Same noise: the paper design's numbers are those of one plain simulate on the batch's seed.
    res = ct.simulate(ex1, ex1.paper_gains, t_final=0.3, n_paths=4, seed=meta["seeds"][0], record_every=None)
    m = res.metrics()
    assert meta["metrics"]["paper"]["rms_e_late"] == pytest.approx(m["rms_e_late"], rel=1e-9)
    assert meta["metrics"]["paper"]["violations"] == m["violations"]
    text = capsys.readouterr().out
    assert f"rms_e_late {m['rms_e_late']:.4g}" in text


def test_record_shapes_and_bands_come_from_the_same_noise(ex1):
    import dataclasses

    mod = _load()
    sc = dataclasses.replace(ex1, t_final=0.1)
    t, traj, metrics, seeds = mod.record(sc, [ex1.paper_gains, ex1.paper_gains], paths=5, batch=2, seed=0,
                                         record_every=10, compile=False)
    assert t.shape == (11,) and len(seeds) == 3 and len(set(seeds)) == 3
    assert traj["x"].shape == (11, 2, 5, 3) and traj["u"].shape == (11, 2, 5) and traj["xd"].shape == (11, 2, 5)
    # identical gains on common noise give identical trajectories, path by path
    assert (traj["x"][:, 0] == traj["x"][:, 1]).all() and metrics[0] == metrics[1]
    assert math.isclose(float(traj["xd"][-1, 0, 0]), 0.4 * math.sin(0.1), rel_tol=1e-6)


@pytest.mark.parametrize("args, fragment", [
    (["--gains", "missing.json"], "missing.json does not exist"),
    (["--paths", "3", "--sample", "3"], "--sample 3"),
    (["--record-every", "0"], "--record-every 0"),
])
def test_bad_input(tmp_path, capsys, monkeypatch, args, fragment):
    mod = _load()
    monkeypatch.chdir(tmp_path)
    assert mod.main([*args, "--no-compile", "--out", str(tmp_path / "o")]) == 2
    assert fragment in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_docs_show_the_shipped_figures_and_tables():
    import re

    docs = ROOT / "docs"
    page = (docs / "paper_comparison.md").read_text()
    shown = re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", page)
    assert set(NAMES) <= {Path(p).name for p in shown}
    for rel in shown:
        data = (docs / rel).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, rel
    # the tables on the page are the ones the comparison wrote, and its numbers are the JSON's
    assert (docs / "figures" / "comparison.md").read_text().strip() in page
    meta = json.loads((docs / "figures" / "figures.json").read_text())
    assert meta["paths"] == 1000 and meta["t_final"] == 30.0 and meta["figures"] == NAMES
    m = meta["metrics"]
    assert (f"paper gains violate on {m['paper']['violations']} of 1,000" in page
            and f"(rms_e_late {m['paper']['rms_e_late']:.3f})" in page)
