"""tuning.io and tuning.report: atomic writes, JSON-safe payloads, checkpoints, the table."""

import json
import math

import pytest
import torch

from tuning.io import atomic_write_text, jsonable, load_checkpoint, read_json, save_checkpoint, write_csv, write_json
from tuning.report import comparison_table, gains_table
from tuning.verify import VerificationReport


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "f.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert [q.name for q in p.parent.iterdir()] == ["f.txt"]


def test_interrupted_write_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "f.json"
    write_json(p, {"a": 1})

    def boom(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr("tuning.io.os.replace", boom)
    with pytest.raises(KeyboardInterrupt):
        write_json(p, {"a": 2})
    assert read_json(p) == {"a": 1}
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]


def test_jsonable_and_csv(tmp_path):
    data = {"t": torch.tensor([1.0, 2.0]), "inf": math.inf, "dtype": torch.float32, "tup": (1, 2)}
    out = jsonable(data)
    assert out == {"t": [1.0, 2.0], "inf": "inf", "dtype": "float32", "tup": [1, 2]}
    json.dumps(out, allow_nan=False)
    write_csv(tmp_path / "h.csv", [{"a": 1, "b": None}, {"a": 2, "c": 3.5}])
    assert (tmp_path / "h.csv").read_text().splitlines() == ["a,b,c", "1,,", "2,,3.5"]


def test_checkpoint_round_trip(tmp_path):
    state = {"theta": torch.arange(3.0), "history": [{"cost": 1.0}], "best": None, "name": "x"}
    save_checkpoint(tmp_path / "c.pt", state)
    back = load_checkpoint(tmp_path / "c.pt")
    assert torch.equal(back["theta"], state["theta"]) and back["history"] == state["history"]


def _report(k, n, verified):
    return VerificationReport(
        verified=verified, paths=n, violations=k, failed=0, violation_fraction=k / n, upper=0.5, level=1e-3,
        confidence=0.95, confidence_effective=0.95, looks=1, reason="r",
        metrics={"rms_e": 0.2, "rms_e_late": 0.1, "max_abs_e": 0.5, "rms_u": 30.0, "failed_fraction": 0.0},
        bridge_expected_extra=None, seeds=[500_000, 500_001], batch=10, t_final=30.0, dt=1e-3, dtype="float64",
        role="verify")


def test_comparison_table():
    text = comparison_table({"paper": _report(19, 20, False), "tuned": _report(0, 20, True)})
    lines = text.splitlines()
    assert "paper" in lines[0] and "tuned" in lines[0]
    assert any(line.startswith("violating paths") and "19/20" in line and "0/20" in line for line in lines)
    assert any(line.startswith("verified") and line.rstrip().endswith("yes") for line in lines)
    assert "seeds 500000..500001" in lines[-1]
    g = gains_table({"tuned": {"c": [1.0, 2.0], "a": [1, 1], "gamma": [1, 1], "sigma": [1, 1], "zeta": 3.0,
                               "zeta_m": None}})
    assert "default" in g and "[1, 2]" in g
