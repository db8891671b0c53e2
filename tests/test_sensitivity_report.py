"""The sensitivity report's records: their JSON (keys, order, values) and reading it back."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

import cfc_torch as ct
from tuning import sensitivity as S

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [ROOT / "docs" / "figures" / f"sensitivity_{name}.json" for name in ("paper", "tuned")]
TOP = ["scenario", "gains", "paths", "groups", "group_sizes", "seeds", "t_final", "dt", "fd_step", "risk_tau",
       "confidence", "failed_paths", "engine", "wall_s", "definitions", "metrics", "sensitivity"]


@pytest.fixture(scope="module")
def report() -> S.SensitivityReport:
    """Example 1 with the first-order filter, 4 paths of 0.1 s in 2 groups."""
    ex1 = ct.presets.paper_example_1()
    sc = dataclasses.replace(ex1, command_filter=ct.FirstOrderFilter(tau=0.05))
    return S.sensitivity(sc, ex1.paper_gains, S.SensitivitySettings(paths=4, groups=2, t_final=0.1, seed=3))


def _row_keys(names: list[str]) -> list[str]:
    return ["value", "estimate_from", *(f"{m}{suffix}" for m in names
                                        for suffix in ("", "_ci", "_autodiff", "_autodiff_ci", "_fd", "_fd_ci",
                                                       "_agree"))]


def test_to_dict_has_the_report_keys_in_order(report):
    d = report.to_dict()
    assert list(d) == TOP
    assert d["gains"] == report.gains.to_dict() and d["definitions"] == S.DEFINITIONS
    assert d["group_sizes"] == [2, 2] and isinstance(d["seeds"], list) and len(d["seeds"]) == 2
    assert list(d["metrics"]) == list(S.METRICS)
    for m in d["metrics"].values():
        assert list(m) == ["value", "ci"] and isinstance(m["ci"], list) and len(m["ci"]) == 2
    assert list(d["sensitivity"]) == list(report.sensitivity) and list(d["sensitivity"])[-3:] == ["kb_1", "kb_2", "kb_3"]
    for label, row in d["sensitivity"].items():
        assert list(row) == _row_keys(list(S.METRICS)), label
        typed = report.sensitivity[label]
        assert row["estimate_from"] == ("central difference" if label in S.SWITCHING else "autodiff")
        for name in S.METRICS:
            cell = typed.metrics[name]
            assert row[name] == cell.estimate == (cell.fd if label in S.SWITCHING else cell.autodiff)
            assert row[f"{name}_ci"] == list(cell.ci) and row[f"{name}_agree"] is cell.agree


def test_the_command_fields_come_last_and_only_when_set(report):
    assert not {"gains_file", "command", "warnings"} & set(report.to_dict())
    ran = dataclasses.replace(report, gains_file="g.json", command="cfc-sensitivity g.json", warnings=())
    d = ran.to_dict()
    assert list(d) == [*TOP, "gains_file", "command", "warnings"]
    assert d["gains_file"] == "g.json" and d["command"] == "cfc-sensitivity g.json" and d["warnings"] == []


def test_json_reads_back_to_the_same_report(report):
    ran = dataclasses.replace(report, gains_file="g.json", command="cfc-sensitivity g.json", warnings=("a note",))
    text = json.dumps(ran.to_dict(), indent=2)
    back = S.SensitivityReport.from_dict(json.loads(text))
    assert json.dumps(back.to_dict(), indent=2) == text
    assert back.warnings == ("a note",) and back.seeds == ran.seeds and back.metrics == ran.metrics
    assert back.sensitivity == ran.sensitivity
    assert torch.equal(back.gains.c, ran.gains.c.to(back.gains.c.dtype))
    assert S.format_table(back) == S.format_table(ran)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_reports_read_back_byte_for_byte(path):
    # The shipped reports hold three of the metrics: a report reads back with the metrics it has.
    data = json.loads(path.read_text())
    rep = S.SensitivityReport.from_dict(data)
    assert json.dumps(rep.to_dict(), indent=2) == json.dumps(data, indent=2)
    assert list(rep.metrics) == [m for m in S.METRICS if m in data["metrics"]]
    assert all(list(row.metrics) == list(rep.metrics) for row in rep.sensitivity.values())
