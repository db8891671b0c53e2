"""docs/reproducing.md's frontier table is the shipped frontier run (examples/results/frontier_example_1.json)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _doc_rows(header: str = "| c_1 | kb_2 scale | violating / 2,000 |") -> list[list[str]]:
    text = (ROOT / "docs" / "reproducing.md").read_text(encoding="utf-8")
    head = text.index(header)
    rows = []
    for line in text[head:].splitlines()[2:]:
        line = line.strip()
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_frontier_table_rows_are_the_shipped_runs():
    runs = json.loads((ROOT / "examples" / "results" / "frontier_example_1.json").read_text())
    by_design = {(r["c1"], r["kb2_scale"]): r for r in runs}
    rows = _doc_rows()
    assert len(rows) >= 8
    for c1, kb2, viol, upper, est, late in rows:
        r = by_design[(float(c1), float(kb2))]
        assert int(viol) == r["violations"] and r["paths"] == 2000
        assert float(upper) == pytest.approx(r["upper"], rel=0.05)
        assert float(est) == pytest.approx(r["tail_probability"], rel=0.05)
        assert float(late) == pytest.approx(r["rms_e_late"], abs=6e-4)
    assert re.search(r"python examples/frontier\.py", (ROOT / "docs" / "reproducing.md").read_text())


def test_kb1_slice_table_rows_are_the_shipped_run():
    runs = json.loads((ROOT / "examples" / "results" / "frontier_example_1_kb1.json").read_text())
    by_design = {(r["c1"], r["kb1_scale"]): r for r in runs}
    rows = _doc_rows("| c_1 | kb_1 scale | violating / 2,000 |")
    assert len(rows) == len(runs) == 16
    for c1, kb1, viol, upper, est, late in rows:
        r = by_design[(float(c1), float(kb1))]
        assert r["kb2_scale"] == 1.8 and r["paths"] == 2000 and int(viol) == r["violations"]
        assert float(upper) == pytest.approx(r["upper"], rel=0.05)
        assert float(est) == pytest.approx(r["tail_probability"], rel=0.05)
        assert float(late) == pytest.approx(r["rms_e_late"], abs=6e-4)


def test_example_2_with_kb_table_is_the_shipped_run():
    data = json.loads((ROOT / "examples" / "results" / "paper_example_2_amended_kb.json").read_text())
    text = (ROOT / "docs" / "reproducing.md").read_text(encoding="utf-8")
    head = text.index("| 3,000 held-out paths, 30 s | paper | start (gentle) | random search's pick | tuned")
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.strip().strip("|").split("|")[1:]]
            for r in text[head:].splitlines()[2:5]}
    reps = [data["comparison"][k]["verification"] for k in ("paper", "start", "random search", "tuned")]
    assert [int(c.split()[0].replace(",", "")) for c in rows["violating paths"]] == [r["violations"] for r in reps]
    assert [float(c) for c in rows["95 % upper bound"]] == pytest.approx([r["upper"] for r in reps], abs=5e-4)
    assert not data["verified"] and data["selected"] in text[head:head + 200]
    assert data["command"].startswith("cfc-tune --config tuning/configs/paper_example_2_amended.toml --tune "
                                      "c,a,gamma,sigma,zeta,kb --random-search 100 --out runs/ex2-kb")


def test_refined_design_is_the_one_its_verifications_ran_and_the_doc_quotes():
    import torch

    from tuning.job import load_gains_file

    data = json.loads((ROOT / "examples" / "results" / "paper_example_1_refined.json").read_text())
    gains = load_gains_file(ROOT / "examples" / "results" / "paper_example_1_refined.json", 3).gains
    assert float(gains.c[0]) == 2.2 and float(gains.kb.offset[0]) == pytest.approx(0.7 * 1.2525210900168298)
    peak_kb2 = float(gains.kb.offset[1] + gains.kb.amplitude[1].sum())
    assert peak_kb2 < 8.801117367933934  # under the sampled loop's cap of the tuner (kb_edge 0.75)
    text = re.sub(r"\s+", " ", (ROOT / "docs" / "reproducing.md").read_text(encoding="utf-8"))
    seeds = []
    for rep in data["verifications"]:
        assert rep["verified"] and rep["paths"] == 12000 and rep["t_final"] == 30.0 and rep["dtype"] == "float64"
        assert rep["command"].startswith("cfc-verify examples/results/paper_example_1_refined.json --preset "
                                         "paper-example-1 --paths 12000 --seed ")
        seeds.append(int(rep["command"].rsplit(" ", 1)[1]))
        bound = f"{rep['upper']:.1e}".replace("e-0", "e-")
        assert (f"{rep['violations']} violating (bound {bound}, run seed {seeds[-1]})" in text
                or f"{rep['violations']} ({bound}, seed {seeds[-1]})" in text)
        assert f"rms_e_late {rep['metrics']['rms_e_late']:.4f} on two independent" in text
    assert len(set(seeds)) == 2 and 0 not in seeds  # held out from the tuner's run seed
    assert torch.isfinite(gains.c).all()
