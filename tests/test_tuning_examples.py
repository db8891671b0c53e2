"""The examples run at tiny sizes (as CI runs them)."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_custom_plant_example(capsys):
    mod = _load("custom_plant")
    assert mod.main(["--iterations", "2", "--paths", "4", "--horizon", "0.2", "--verify-paths", "8"]) == 0
    out = capsys.readouterr().out
    assert "reproduces the library one: True" in out and "rms_e_late" in out


def test_compare_gains_example(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    mod = _load("compare_gains")
    tuned = tmp_path / "tuned.json"
    safe = {"c": [2.0] * 3, "a": [2.0] * 3, "gamma": [1.0] * 3, "sigma": [0.1] * 3, "zeta": 20.0}
    tuned.write_text(json.dumps({"gains": safe, "command": "test", "history": [
        {"iteration": 1, "cost": 1.0, "violation_fraction": 0.5, "grad_norm": 2.0},
        {"iteration": 2, "cost": 0.5, "violation_fraction": 0.1, "grad_norm": 1.0, "check_passed": True,
         "check_violations": 0, "check_paths": 8, "check_score": 0.4, "check_rms_e_late": 0.3, "check_peak": 0.8}]}))
    rc = mod.main(["--tuned", str(tuned), "--paths", "4", "--horizon", "0.2", "--plot-paths", "1",
                   "--out", str(tmp_path / "fig")])
    assert rc == 0
    assert (tmp_path / "fig" / "trajectories.png").stat().st_size > 1000
    assert (tmp_path / "fig" / "history.png").stat().st_size > 1000
    assert "tuned" in capsys.readouterr().out
    assert mod.main(["--tuned", str(tmp_path / "missing.json")]) == 2


@pytest.mark.slow
def test_frontier_example(tmp_path, capsys):
    mod = _load("frontier")
    out = tmp_path / "rows.json"
    assert mod.main(["--c1", "1.6,5.7", "--zeta", "20", "--kb2", "1", "--paths", "120", "--batch", "60",
                     "--horizon", "3", "--no-compile", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [(r["c1"], r["zeta"], r["kb2_scale"]) for r in rows] == [(1.6, 20.0, 1.0), (5.7, 20.0, 1.0)]
    # the paper's c = 5.7 breaks kc_3 within 3 s on many paths; c_1 = 1.6 on none of these
    assert rows[1]["violations"] > rows[0]["violations"] == 0
    assert rows[0]["tail_probability"] is not None and "rms_e_late" in capsys.readouterr().out


def test_shipped_gain_files_load():
    import cfc_torch

    paper = cfc_torch.Gains.from_json((ROOT / "examples" / "results" / "paper_gains_example_1.json").read_text())
    assert paper.c.tolist() == [5.7] * 3 and float(paper.zeta) == 20.0
    for name in ("paper_example_1_tuned.json", "paper_example_2_amended_tuned.json", "paper_example_1_levant_tuned.json",
                 "paper_example_1_first_order_tuned.json", "paper_example_1_implicit_tuned.json"):
        path = ROOT / "examples" / "results" / name
        data = json.loads(path.read_text())
        assert {"scenario", "gains", "verification", "history", "command", "seeds", "versions"} <= set(data)
        assert data["command"].startswith("cfc-tune ")
        cfc_torch.Gains.from_json(path.read_text())
        # The shipped claim is internally consistent: its bound is the Clopper-Pearson bound of its
        # count, "verified" says bound <= level, and the held-out seeds are outside the tuning range.
        v = data["verification"]
        assert v["upper"] == pytest.approx(
            cfc_torch.clopper_pearson_upper(v["violations"], v["paths"], v["confidence_effective"]), rel=1e-12)
        assert data["verified"] == v["verified"] == (v["upper"] <= v["level"] and not v["warnings"])
        lo, hi = data["seeds"]["tune"]
        assert v["role"] == "verify" and all(not lo <= s < hi for s in v["seeds"])


def test_rare_excursion_example(capsys):
    mod = _load("rare_excursion")
    assert mod.main(["--horizon", "0.3", "--c1", "1.6,5.7", "--c2", "1.6", "--zeta", "20"]) == 0
    out = capsys.readouterr().out
    assert "noise seed 100002, path 707 of 1000" in out and "of 2 gain sets violate" in out
    with pytest.raises(SystemExit):
        mod.main(["--path", "1000"])
