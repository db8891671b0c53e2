"""ControllerOptions(compensation=False) and examples/filter_comparison.py at tiny sizes."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch

import cfc_torch as ct
from tuning.seeds import seed_for

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("example_filter_comparison", ROOT / "examples" / "filter_comparison.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _zero_r(sc: ct.Scenario, **options) -> ct.Scenario:
    return dataclasses.replace(sc, initial=dataclasses.replace(sc.initial, r=torch.zeros(sc.n, dtype=torch.float64)),
                               options=dataclasses.replace(sc.options, **options))


def test_without_compensation_r_stays_zero_and_the_control_changes(ex1):
    on, off = _zero_r(ex1), _zero_r(ex1, compensation=False)
    kw = {"t_final": 0.3, "n_paths": 3, "seed": 11, "record_every": 1}
    res_on, res_off = (ct.simulate(sc, ex1.paper_gains, **kw) for sc in (on, off))
    assert bool((res_off.r == 0).all())
    assert float(res_on.r.abs().max()) > 1e-3  # with compensation r leaves 0 at once (ṙ = w - α + ... != 0)
    # ξ = z = x - w exactly when r ≡ 0 (w[..., 0] is x_d)
    assert torch.equal(res_off.xi, res_off.x - res_off.w)
    assert float((res_on.u - res_off.u).abs().max()) > 1e-2
    assert float((res_on.x - res_off.x).abs().max()) > 1e-4


def test_no_compensation_needs_r0_zero_and_a_bool(ex1):
    with pytest.raises(ct.ScenarioError, match=r"initial.r = \[0.1, 0.1, 0.1\].*compensation = False"):
        dataclasses.replace(ex1, options=ct.ControllerOptions(compensation=False))
    with pytest.raises(ct.ScenarioError, match="compensation = 'no'"):
        ct.ControllerOptions(compensation="no")


def test_variants(ex1):
    mod = _load()
    fo = mod.variant_scenario(ex1, "first-order", 0.03)
    assert isinstance(fo.command_filter, ct.FirstOrderFilter) and fo.command_filter.tau == 0.03
    assert fo.options.compensation is False and fo.initial.r.tolist() == [0.0] * 3
    assert isinstance(mod.variant_scenario(ex1, "implicit", 0.03).command_filter, ct.ImplicitLevantFilter)
    lev = mod.variant_scenario(ex1, "levant", 0.03)
    assert lev.options.compensation is True and lev.initial.r.tolist() == [0.1] * 3
    foc = mod.variant_scenario(ex1, "first-order-comp", 0.03)
    assert isinstance(foc.command_filter, ct.FirstOrderFilter) and foc.options.compensation is True
    lnc = mod.variant_scenario(ex1, "levant-no-comp", 0.03)
    assert isinstance(lnc.command_filter, ct.LevantFilter) and lnc.options.compensation is False
    assert lnc.initial.r.tolist() == [0.0] * 3


@pytest.mark.slow
def test_example_tables_match_direct_simulation(tmp_path, capsys, ex1):
    pytest.importorskip("matplotlib")
    mod = _load()
    out = tmp_path / "cmp"
    rc = mod.main(["--paths", "6", "--batch", "3", "--horizon", "0.2", "--variants", "first-order,implicit",
                   "--variant-gains", "none", "--no-compile", "--plot", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "comparison.json").read_text())
    md = (out / "comparison.md").read_text()
    assert md in capsys.readouterr().out
    rows = {(r["design"], r["variant"]): r for r in data["rows"]}
    variants = ["levant", "first-order", "implicit"]  # levant runs always, as the reference
    assert list(data["variants"]) == variants
    assert set(rows) == {(d, v) for d in ("paper", "tuned") for v in variants}
    assert data["seeds"] == [seed_for(0, "verify", mod.SEED_INDEX + j) for j in range(2)]
    # The paper-gains rows recomputed from two plain simulate calls on the same seeds.
    for variant in variants:
        sc = mod.variant_scenario(dataclasses.replace(ex1, t_final=0.2), variant, 0.02)
        parts = [ct.simulate(sc, ex1.paper_gains, n_paths=3, seed=s, record_every=None) for s in data["seeds"]]
        late = torch.cat([p.int_e2_late for p in parts])
        ok = ~torch.cat([p.failed for p in parts])
        viol = int(sum(int(p.violated.sum()) for p in parts))
        row = rows[("paper", variant)]
        assert row["rms_e_late"][0] == pytest.approx(math.sqrt(float(late[ok].mean()) / parts[0].late_duration),
                                                     rel=1e-9)
        assert row["violations"] == viol and row["paths"] == 6
        assert row["violation_upper"] == pytest.approx(ct.clopper_pearson_upper(viol, 6))
        assert row["max_abs_e"] == pytest.approx(float(torch.cat([p.max_abs_e for p in parts]).max()))
        assert row["state_violations"] == (torch.cat([p.peak_x for p in parts]) >= 1).sum(0).tolist()
        assert row["barrier_crossings"] == (torch.cat([p.peak_xi for p in parts]) >= 1).sum(0).tolist()
        lo, hi = row["rms_e_late"][1:]
        assert lo < row["rms_e_late"][0] < hi
    # The markdown shows the JSON's numbers.
    for r in data["rows"]:
        late = r["rms_e_late"][0]  # "n/a" (or NaN) where every path of the row failed
        shown = "n/a" if isinstance(late, str) or math.isnan(late) else f"{late:.4g}"
        line = next(ln for ln in md.splitlines() if ln.startswith(f"| {r['description']} |") and shown in ln
                    and f"{r['violations']} / {r['paths']}" in ln)
        assert f"{r['violations']} / {r['paths']}" in line and f"{r['violation_upper']:.3g}" in line
        assert f"| {' / '.join(map(str, r['state_violations']))} |" in line
    ref = rows[("paper", "levant")]["rms_e_late_diff_vs_levant"]
    assert ref == [0.0, 0.0, 0.0]  # the paper's design against itself, path by path
    png = (out / "comparison_e.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_gains_tuned_for_each_variant_run_on_their_variant(tmp_path, ex1):
    mod = _load()
    own = ex1.paper_gains.to_dict()
    own["c"] = [2.5, 1.7, 1.9]
    own_file = tmp_path / "own.json"
    own_file.write_text(json.dumps(own))
    out = tmp_path / "cmp"
    rc = mod.main(["--paths", "4", "--batch", "4", "--horizon", "0.2", "--variants", "first-order,implicit",
                   "--variant-gains", f"first-order={own_file}", "--no-compile", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "comparison.json").read_text())
    rows = {(r["design"], r["variant"]): r for r in data["rows"]}
    # the own design runs on the variants that have one, and levant's own is the --gains design
    assert {v for d, v in rows if d == mod.OWN} == {"levant", "first-order"}
    assert data["designs"]["first-order"][mod.OWN]["c"] == [2.5, 1.7, 1.9]
    for key in ("rms_e_late", "violations", "max_abs_e", "rms_u"):
        assert rows[(mod.OWN, "levant")][key] == rows[("tuned", "levant")][key]
    sc = mod.variant_scenario(dataclasses.replace(ex1, t_final=0.2), "first-order", 0.02)
    res = ct.simulate(sc, ct.Gains.from_dict(own), n_paths=4, seed=data["seeds"][0], record_every=None)
    assert rows[(mod.OWN, "first-order")]["rms_e_late"][0] == pytest.approx(
        math.sqrt(float(res.int_e2_late.mean()) / res.late_duration), rel=1e-9)
    assert rows[(mod.OWN, "first-order")]["rms_e_late"][0] != rows[("tuned", "first-order")]["rms_e_late"][0]
    assert "**gains tuned for each variant**" in (out / "comparison.md").read_text()


@pytest.mark.parametrize("args, fragment", [
    (["--variant-gains", "levantine=x.json"], "--variant-gains levantine=x.json: give VARIANT=FILE"),
    (["--variant-gains", "implicit=missing.json"], "missing.json does not exist"),
    (["--tau", "0"], "--tau 0"),
    (["--gains", "missing.json"], "missing.json does not exist"),
    (["--paths", "1"], "--paths 1"),
    (["--variants", "levant,second-order"], "unknown ['second-order']"),
])
def test_example_bad_input(tmp_path, capsys, monkeypatch, args, fragment):
    mod = _load()
    monkeypatch.chdir(tmp_path)
    assert mod.main([*args, "--no-compile", "--out", str(tmp_path / "o")]) == 2
    assert fragment in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_error_bands_skip_failed_paths(tmp_path):
    pytest.importorskip("matplotlib")
    import numpy as np

    from tuning.plots import plot_comparison_errors

    t = np.linspace(0.0, 1.0, 50)
    e = np.tile(np.sin(t)[:, None], (1, 4))
    gone = e.copy()
    gone[25:] = np.nan  # every path failed half-way: the band stops there, without a warning
    gone[:25, 1] = 5.0
    plot_comparison_errors(t, {"panel": {"ok": e, "failed": gone}}, tmp_path / "e.png", sample=1)
    assert (tmp_path / "e.png").stat().st_size > 10_000
