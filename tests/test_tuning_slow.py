"""Full-horizon checks (minutes each): run with `pytest -m slow`."""

import json
from pathlib import Path

import pytest

import cfc_torch
from tuning import cli
from tuning.verify import VerificationSettings, verify

ROOT = Path(__file__).resolve().parents[1]
TUNED = ROOT / "examples" / "results" / "paper_example_1_tuned.json"


@pytest.mark.slow
def test_paper_gains_violate_on_most_full_horizon_paths(ex1):
    """SPEC §7: with the paper's gains |x_3| exceeds kc_3 on ~98% of 30 s paths."""
    rep = verify(ex1, ex1.paper_gains, VerificationSettings(paths=200, batch=200, seed=11))
    assert rep.violation_fraction > 0.9 and not rep.verified
    assert rep.metrics["peak_x"][2] > 1.0 > max(rep.metrics["peak_x"][:2])
    assert 0.09 < rep.metrics["rms_e_late"] < 0.13


@pytest.mark.slow
def test_shipped_tuned_gains_reverify_on_fresh_noise(tmp_path, capsys):
    """The shipped claim (violation probability <= 1e-3) against noise it never saw (another --seed).

    Not "verified again", which would be a coin flip by design (a 95 % bound passes with some
    probability only): the observed fraction on as many fresh paths must lie below the level,
    which fails with negligible probability if the claim holds (the shipped gains showed 5 in
    12,000) and with near certainty if the true probability were several times the level.
    """
    data = json.loads(TUNED.read_text())
    assert data["verified"] and data["verification"]["t_final"] == 30.0
    n = data["verification"]["paths"]
    out = tmp_path / "fresh.json"
    cli.verify_main([str(TUNED), "--preset", "paper-example-1", "--paths", str(n),
                     "--seed", str(data["seeds"]["seed"] + 1), "--no-progress", "--json", str(out)])
    reports = json.loads(out.read_text())["reports"]
    rep = reports["gains"]
    assert rep["paths"] == n and rep["seeds"] != data["verification"]["seeds"]
    assert rep["violations"] / n <= data["verification"]["level"]


@pytest.mark.slow
def test_short_cli_tune_of_the_amended_example_2(tmp_path):
    cfg = ROOT / "tuning" / "configs" / "paper_example_2_amended.toml"
    rc = cli.tune_main(["--config", str(cfg), "--out", str(tmp_path / "ex2"), "--iterations", "3", "--paths", "16",
                        "--horizon", "1", "--check-every", "1", "--check-paths", "32", "--verify-paths", "64",
                        "--no-progress", "--no-compile"])
    assert rc == 3
    data = json.loads((tmp_path / "ex2" / "gains.json").read_text())
    assert data["scenario"]["feasibility"] == []
    assert cfc_torch.presets.paper_example_2().feasibility()
