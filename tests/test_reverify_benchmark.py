"""benchmarks/reverify.py: independent re-verifications of the shipped designs, summarised."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import reverify  # noqa: E402


def _report(violations: int, paths: int = 12000, verified: bool | None = None) -> dict:
    """A cfc-verify --json report of one gains set, as cfc-verify writes it."""
    ok = violations <= 6 if verified is None else verified
    return {"scenario": "paper-example-1", "reports": {"gains": {"verified": ok, "paths": paths,
                                                                "violations": violations}}}


def test_summary_counts_passes_and_pools_the_paths():
    path = ROOT / "examples" / "results" / "paper_example_1_tuned.json"
    reports = [_report(0), _report(2), _report(7), _report(1)]
    s = reverify.summary("paper structure", path, reports)
    shipped = json.loads(path.read_text())["verification"]
    assert s["repeats"] == 4 and s["passed"] == 3
    assert s["violations"] == [0, 2, 7, 1] and s["violations_total"] == 10 and s["paths_total"] == 48000
    assert s["shipped_violations"] == shipped["violations"]
    assert s["predicted_pass_probability"] == shipped["rerun_pass_probability"]


def test_report_only_reads_what_is_there_and_writes_the_summary(tmp_path, capsys):
    out = tmp_path / "rv"
    folder = out / "integral-action"
    folder.mkdir(parents=True)
    for seed, k in ((101, 0), (102, 1)):
        (folder / f"seed-{seed}.json").write_text(json.dumps(_report(k)))
    assert reverify.main(["--out", str(out), "--designs", "integral action", "--report-only", "--repeats", "3"]) == 0
    summary = json.loads((out / "results.json").read_text())
    (row,) = summary["designs"]
    assert row["design"] == "integral action" and row["repeats"] == 2 and row["passed"] == 2
    assert "2/2 re-verifications pass" in capsys.readouterr().out


def test_an_unknown_design_is_refused_before_any_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        reverify.main(["--out", str(tmp_path), "--designs", "observer"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--designs 'observer'" in err and "integral action" in err
    assert not any(tmp_path.iterdir())
