"""cfc-sensitivity: intervals, autodiff against central differences, the CLI's output and its errors."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import cfc_torch as ct
from tuning import sensitivity as S

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "results" / "paper_gains_example_1.json"


@pytest.mark.parametrize("nu", [1, 2, 7, 30])
@pytest.mark.parametrize("p", [0.975, 0.9, 0.6, 0.05])
def test_student_t_quantile_matches_scipy(nu, p):
    stats = pytest.importorskip("scipy.stats")
    assert S.student_t_quantile(p, nu) == pytest.approx(stats.t.ppf(p, nu), rel=1e-6, abs=1e-9)


def test_jackknife_of_a_mean_is_the_batch_means_t_interval(gen):
    # For a mean over equal groups the jackknife variance is exactly s^2 / G of the group means.
    G, m = 6, 5
    x = torch.randn(G, m, generator=gen, dtype=torch.float64) + 3.0
    groups = torch.stack([x.sum(1), torch.full((G,), float(m), dtype=torch.float64)], dim=1)
    est, lo, hi = S.jackknife(groups, lambda v: v[:1] / v[1], 0.95)
    means = x.mean(1)
    half = S.student_t_quantile(0.975, G - 1) * float(means.std(unbiased=True)) / math.sqrt(G)
    assert float(est) == pytest.approx(float(x.mean()), rel=1e-12)
    assert float(hi - est) == pytest.approx(half, rel=1e-9) and float(est - lo) == pytest.approx(half, rel=1e-9)


def test_parameters_list_zeta_m_only_when_the_gains_fix_it(ex1):
    tied = S.parameters(ex1.paper_gains, 3)
    assert [p.label for p in tied] == ["c_1", "c_2", "c_3", "a_1", "a_2", "a_3", "gamma_1", "gamma_2", "gamma_3",
                                       "sigma_1", "sigma_2", "sigma_3", "zeta"]
    fixed = S.parameters(dataclasses.replace(ex1.paper_gains, zeta_m=torch.tensor(150.0, dtype=torch.float64)), 3)
    assert fixed[-1].label == "zeta_m" and fixed[-1].value == 150.0
    scalar = ct.Gains(c=2.0, a=[1.0, 2.0, 3.0], gamma=1.0, sigma=0.1, zeta=20.0)
    assert [p.value for p in S.parameters(scalar, 3) if p.field == "c"] == [2.0, 2.0, 2.0]


def test_autodiff_and_central_difference_agree_on_a_smooth_loop(ex1):
    # The first-order filter has no sign() switching: every pathwise gradient must match the
    # central difference on the same noise (the remaining kinks, dead zone and running maxima,
    # are crossed by no path between p e^-h and p e^h at this step).
    sc = dataclasses.replace(ex1, command_filter=ct.FirstOrderFilter(tau=0.05))
    settings = S.SensitivitySettings(paths=4, groups=2, t_final=0.3, fd_step=1e-4, seed=3)
    rep = S.sensitivity(sc, ex1.paper_gains, settings)
    checked = 0
    for label, row in rep["sensitivity"].items():
        for name in S.METRICS:
            ad, fd = row[f"{name}_autodiff"], row[f"{name}_fd"]
            scale = max(abs(row_[f"{name}_fd"]) for row_ in rep["sensitivity"].values())
            assert ad == pytest.approx(fd, rel=1e-3, abs=1e-6 * scale), (label, name, ad, fd)
            checked += abs(fd) > 1e-3 * scale
    assert checked >= 6  # c_1..c_3 move all three metrics: the comparison is not between zeros
    assert rep["sensitivity"]["zeta"]["rms_e_late"] == 0.0  # the first-order filter ignores ζ


def _run_cli(tmp_path, *extra):
    out = tmp_path / "sens.json"
    rc = S.main([str(PAPER), "--preset", "paper-example-1", "--paths", "4", "--groups", "2", "--horizon", "0.2",
                 "--no-compile", "--no-progress", "--json", str(out), *extra])
    return rc, out


def test_cli_table_matches_its_json_and_the_plot_is_written(tmp_path, capsys):
    rc, out = _run_cli(tmp_path, "--plot", str(tmp_path / "sens.png"))
    assert rc == 0
    text = capsys.readouterr().out
    rep = json.loads(out.read_text())
    rows = rep["sensitivity"]
    ex1 = ct.presets.paper_example_1()
    assert list(rows) == [p.label for p in S.parameters(ex1.paper_gains, 3, S.barrier_base(ex1, ex1.paper_gains))]
    assert list(rows)[-3:] == ["kb_1", "kb_2", "kb_3"]  # the printed bounds are design parameters too
    assert rep["paths"] == 4 and rep["groups"] == 2 and rep["group_sizes"] == [2, 2] and len(set(rep["seeds"])) == 2
    for label, row in rows.items():
        switching = label in ("zeta", "zeta_m")
        assert row["estimate_from"] == ("central difference" if switching else "autodiff")
        for name in S.METRICS:
            assert row[name] == row[f"{name}_fd" if switching else f"{name}_autodiff"]
            lo, hi = row[f"{name}_ci"]
            assert lo <= row[name] <= hi
        # the printed row carries the JSON's numbers
        line = next(ln for ln in text.splitlines() if ln.startswith(label + ("*" if switching else " ")))
        assert f"{row['rms_e_late']:+.3e}" in line and f"{row['risk']:+.3e}" in line
        # "!" marks exactly the metrics whose two intervals do not overlap
        assert line.count("!") == sum(row[f"{name}_agree"] is False for name in S.METRICS)
    assert rows["c_1"]["rms_e_late"] < 0  # a larger c_1 tracks tighter
    m = rep["metrics"]["rms_e_late"]
    assert m["ci"][0] <= m["value"] <= m["ci"][1] and f"rms_e_late {m['value']:.4g}" in text
    png = (tmp_path / "sens.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


@pytest.mark.parametrize("args, fragment", [
    (["missing.json", "--preset", "paper-example-1"], "no such gains file"),
    ([str(PAPER), "--preset", "paper-example-1", "--paths", "1"], "paths = 1"),
    ([str(PAPER), "--preset", "paper-example-1", "--paths", "4", "--groups", "5"], "groups = 5"),
    ([str(PAPER), "--preset", "paper-example-1", "--fd-step", "0"], "fd_step = 0"),
    ([str(PAPER), "--preset", "paper-example-1", "--horizon", "0.2005"], "whole number of steps"),
    ([str(PAPER)], "no scenario"),
])
def test_bad_input_exits_2_before_any_simulation(tmp_path, capsys, monkeypatch, args, fragment):
    def boom(*a, **k):
        raise AssertionError("simulate ran on bad input")

    monkeypatch.setattr(ct, "simulate", boom)
    monkeypatch.chdir(tmp_path)
    assert S.main([*args, "--json", str(tmp_path / "x.json"), "--no-compile"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and fragment in err


def test_wrong_channel_count_and_bad_preset(tmp_path, capsys):
    two = tmp_path / "two.json"
    two.write_text(json.dumps({"c": [3.0, 3.0], "a": 2.0, "gamma": 1.0, "sigma": 0.1, "zeta": 20.0}))
    assert S.main([str(two), "--preset", "paper-example-1", "--json", str(tmp_path / "x.json")]) == 2
    assert "n = 3" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        S.main([str(PAPER), "--preset", "nope", "--json", str(tmp_path / "x.json")])
    assert exc.value.code == 2


def test_module_entry_point_exits_2_with_a_message(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "tuning.sensitivity", str(tmp_path / "none.json"), "--preset",
                           "paper-example-1", "--json", str(tmp_path / "x.json")], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=120, check=False)
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "none.json" in proc.stderr
    assert not (tmp_path / "x.json").exists()


@pytest.mark.slow
def test_c1_sensitivity_over_30_s_matches_the_central_difference(tmp_path):
    # The target: d rms_e_late / d log c_1 at the paper gains (example 1, 30 s) within
    # 15 % of a central difference. Over short horizons the filter's start-up switching biases
    # autodiff (0.2 s: 20 % off); over 30 s it agrees to about 1 % (64 paths: the fused adjoint).
    sc = ct.presets.paper_example_1()
    rep = S.sensitivity(sc, sc.paper_gains, S.SensitivitySettings(paths=64, groups=4, compile=True, seed=7))
    c1 = rep["sensitivity"]["c_1"]
    assert c1["rms_e_late"] == pytest.approx(c1["rms_e_late_fd"], rel=0.05)
    assert c1["rms_e_late_agree"] is True


def test_agreement_flag_needs_overlap_and_a_resolvable_difference():
    res = S._resolution(torch.tensor(0.1), 0.05)  # 2e-12
    assert S._agree((1.0, [0.9, 1.1]), (1.05, [1.0, 1.2]), res) is True
    assert S._agree((1.0, [0.9, 1.1]), (1.3, [1.2, 1.4]), res) is False
    # an effect below round-off: the central difference reads exactly 0, autodiff 1e-17
    assert S._agree((1e-17, [0.9e-17, 1.1e-17]), (0.0, [0.0, 0.0]), res) is None
    # but autodiff above the resolution against a zero difference is a disagreement
    assert S._agree((1e-6, [0.9e-6, 1.1e-6]), (0.0, [0.0, 0.0]), res) is False
    assert S._agree((None, [None, None]), (0.0, [0.0, 0.0]), res) is None


def test_docs_show_the_shipped_reports():
    page = (ROOT / "docs" / "sensitivity.md").read_text()
    for name in ("paper", "tuned"):
        rep = json.loads((ROOT / "docs" / "figures" / f"sensitivity_{name}.json").read_text())
        assert rep["t_final"] == 30.0 and rep["paths"] == 256 and rep["command"] in " ".join(
            ln.strip().rstrip("\\").strip() for ln in page.splitlines())
        assert S.format_table(rep).splitlines()[2] in page  # the c_1 row as printed
        c1 = rep["sensitivity"]["c_1"]
        # the target on the shipped run: autodiff within 15 % of the central difference
        assert abs(c1["rms_e_late"] - c1["rms_e_late_fd"]) <= 0.15 * abs(c1["rms_e_late_fd"])
        assert (ROOT / "docs" / "figures" / f"sensitivity_{name}.png").stat().st_size > 20_000


def test_the_designs_own_barrier_bounds_are_simulated_and_are_parameters(ex1):
    """A design that carries kb runs with its bounds (not the scenario's), and kb_i's log-scale is a
    parameter whose pathwise gradient matches the central difference."""
    from tuning.seeds import seed_for

    kb = ct.BarrierBounds.from_signal(ex1.kb).scaled(torch.tensor([1.0, 1.3, 1.0], dtype=torch.float64))
    design = ex1.paper_gains.with_kb(kb)
    sc = dataclasses.replace(ex1, command_filter=ct.FirstOrderFilter(tau=0.05))  # no sign() switching
    settings = S.SensitivitySettings(paths=4, groups=2, t_final=0.3, fd_step=1e-4, seed=3)
    rep = S.sensitivity(sc, design, settings)
    rows = rep["sensitivity"]
    assert [rows[f"kb_{i}"]["value"] for i in (1, 2, 3)] == pytest.approx(kb.offset.tolist())
    u2 = sum(float(ct.simulate(sc, design, t_final=0.3, n_paths=2, seed=seed_for(3, "verify", g),
                               record_every=None).int_u2.sum()) for g in range(2))
    assert rep["metrics"]["rms_u"]["value"] == pytest.approx((u2 / (4 * 0.3)) ** 0.5, rel=1e-12)
    for i in (1, 2, 3):
        row = rows[f"kb_{i}"]
        assert row["rms_u_autodiff"] == pytest.approx(row["rms_u_fd"], rel=1e-3, abs=1e-9)
    assert abs(rows["kb_2"]["rms_u"]) > 1e-4  # kb_2 enters K_2 and moves the control
