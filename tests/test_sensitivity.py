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
from tuning.cli import sensitivity as sens_cli
from tuning.cli.parsers import sensitivity_parser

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


SMOOTH = S.SensitivitySettings(paths=4, groups=2, t_final=0.3, fd_step=1e-4, seed=3)


@pytest.fixture(scope="module")
def smooth_report():
    """Example 1 with the first-order filter (no sign() switching), 4 paths of 0.3 s in 2 groups."""
    ex1 = ct.presets.paper_example_1()
    sc = dataclasses.replace(ex1, command_filter=ct.FirstOrderFilter(tau=0.05))
    return sc, S.sensitivity(sc, ex1.paper_gains, SMOOTH)


@pytest.fixture(scope="module")
def short_report():
    """The same loop and settings over 0.1 s (the pooling below needs no long horizon)."""
    ex1 = ct.presets.paper_example_1()
    sc = dataclasses.replace(ex1, command_filter=ct.FirstOrderFilter(tau=0.05))
    return sc, S.sensitivity(sc, ex1.paper_gains, dataclasses.replace(SMOOTH, t_final=0.1))


@pytest.mark.slow
def test_autodiff_and_central_difference_agree_on_a_smooth_loop(smooth_report):
    # The first-order filter has no sign() switching: every pathwise gradient must match the
    # central difference on the same noise (the remaining kinks, dead zone and running maxima,
    # are crossed by no path between p e^-h and p e^h at this step).
    _, rep = smooth_report
    checked = dict.fromkeys(S.METRICS, 0)
    for label, row in rep.sensitivity.items():
        for name in S.METRICS:
            ad, fd = row.metrics[name].autodiff, row.metrics[name].fd
            scale = max(abs(row_.metrics[name].fd) for row_ in rep.sensitivity.values())
            assert ad == pytest.approx(fd, rel=1e-3, abs=1e-6 * scale), (label, name, ad, fd)
            checked[name] += abs(fd) > 1e-3 * scale
    # c_1..c_3 move every metric, the bias and the spread of e included: the comparison is not between zeros
    assert min(checked.values()) >= 2, checked
    assert rep.sensitivity["zeta"].metrics["rms_e_late"].estimate == 0.0  # the first-order filter ignores ζ


def test_pooled_bias_and_spread_are_result_metrics_on_the_same_noise(short_report):
    # Group g runs on seed_for(seed, "verify", g): Result.metrics of those runs, pooled over the
    # (equal-sized, all tracked) groups, gives the report's mean_e_late and sd_e_late.
    from tuning.seeds import seed_for

    sc, rep = short_report
    assert rep.failed_paths == 0 and rep.group_sizes == (2, 2)
    per = [ct.simulate(sc, sc.paper_gains, t_final=0.1, n_paths=2, seed=seed_for(3, "verify", g), record_every=None,
                       dtype=torch.float64).metrics() for g in range(2)]
    mean = sum(m["mean_e_late"] for m in per) / 2
    ms = sum(m["rms_e_late"] ** 2 for m in per) / 2
    got = rep.metrics
    assert got["mean_e_late"].value == pytest.approx(mean, rel=1e-10)
    assert got["sd_e_late"].value == pytest.approx(math.sqrt(ms - mean**2), rel=1e-10)
    assert got["rms_e_late"].value ** 2 == pytest.approx(got["mean_e_late"].value ** 2
                                                        + got["sd_e_late"].value ** 2, rel=1e-12)
    for m in per:  # each group's spread is Result.metrics' own sd_e_late
        assert m["sd_e_late"] == pytest.approx(math.sqrt(m["rms_e_late"] ** 2 - m["mean_e_late"] ** 2), rel=1e-12)
    for name in ("mean_e_late", "sd_e_late"):
        lo, hi = got[name].ci
        assert lo <= got[name].value <= hi and name in rep.definitions


def _run_cli(tmp_path, *extra):
    out = tmp_path / "sens.json"
    rc = sens_cli.main([str(PAPER), "--preset", "paper-example-1", "--paths", "4", "--groups", "2", "--horizon", "0.2",
                 "--no-compile", "--no-progress", "--json", str(out), *extra])
    return rc, out


@pytest.mark.slow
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
        # the printed row carries the JSON's numbers: each estimate and the half-width of its interval
        line = next(ln for ln in text.splitlines() if ln.startswith(label + ("*" if switching else " ")))
        cells = line.split()[2:]
        assert len(cells) == len(S.METRICS)
        for name, cell in zip(S.METRICS, cells, strict=True):
            lo, hi = row[f"{name}_ci"]
            assert cell.rstrip("!") == f"{S._sci(row[name], 3, sign=True)}±{S._sci((hi - lo) / 2, 1)}"
            # "!" marks exactly the metrics whose two intervals do not overlap
            assert cell.endswith("!") == (row[f"{name}_agree"] is False)
        assert float(cells[0].split("±")[0]) == pytest.approx(row["rms_e_late"], rel=5e-3)
    assert rows["c_1"]["rms_e_late"] < 0  # a larger c_1 tracks tighter
    assert max(len(ln) for ln in text.splitlines()) <= 100
    for name in S.METRICS:
        m = rep["metrics"][name]
        printed = next(ln for ln in text.splitlines() if ln.startswith(f"  {name} "))
        assert m["ci"][0] <= m["value"] <= m["ci"][1]
        assert float(printed.split()[1]) == pytest.approx(m["value"], rel=1e-3)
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
    assert sens_cli.main([*args, "--json", str(tmp_path / "x.json"), "--no-compile"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and fragment in err


def test_wrong_channel_count_and_bad_preset(tmp_path, capsys):
    two = tmp_path / "two.json"
    two.write_text(json.dumps({"c": [3.0, 3.0], "a": 2.0, "gamma": 1.0, "sigma": 0.1, "zeta": 20.0}))
    assert sens_cli.main([str(two), "--preset", "paper-example-1", "--json", str(tmp_path / "x.json")]) == 2
    assert "n = 3" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        sens_cli.main([str(PAPER), "--preset", "nope", "--json", str(tmp_path / "x.json")])
    assert exc.value.code == 2


def test_module_entry_point_exits_2_with_a_message(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "tuning.cli.sensitivity", str(tmp_path / "none.json"), "--preset",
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
    c1 = rep.sensitivity["c_1"].metrics["rms_e_late"]
    assert c1.estimate == pytest.approx(c1.fd, rel=0.05)
    assert c1.agree is True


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
        table = S.format_table(S.SensitivityReport.from_dict(rep))
        assert table.splitlines()[2] in page  # the c_1 row as printed
        assert max(len(ln) for ln in table.splitlines()) <= 100
        c1 = rep["sensitivity"]["c_1"]
        # the target on the shipped run: autodiff within 15 % of the central difference
        assert abs(c1["rms_e_late"] - c1["rms_e_late_fd"]) <= 0.15 * abs(c1["rms_e_late_fd"])
        assert (ROOT / "docs" / "figures" / f"sensitivity_{name}.png").stat().st_size > 20_000


@pytest.mark.slow
def test_the_designs_own_barrier_bounds_are_simulated_and_are_parameters(ex1):
    """A design that carries kb runs with its bounds (not the scenario's), and kb_i's log-scale is a
    parameter whose pathwise gradient matches the central difference."""
    from tuning.seeds import seed_for

    kb = ct.BarrierBounds.from_signal(ex1.kb).scaled(torch.tensor([1.0, 1.3, 1.0], dtype=torch.float64))
    design = ex1.paper_gains.with_kb(kb)
    sc = dataclasses.replace(ex1, command_filter=ct.FirstOrderFilter(tau=0.05))  # no sign() switching
    settings = S.SensitivitySettings(paths=4, groups=2, t_final=0.3, fd_step=1e-4, seed=3)
    rep = S.sensitivity(sc, design, settings)
    rows = rep.sensitivity
    assert [rows[f"kb_{i}"].value for i in (1, 2, 3)] == pytest.approx(kb.offset.tolist())
    u2 = sum(float(ct.simulate(sc, design, t_final=0.3, n_paths=2, seed=seed_for(3, "verify", g),
                               record_every=None).int_u2.sum()) for g in range(2))
    assert rep.metrics["rms_u"].value == pytest.approx((u2 / (4 * 0.3)) ** 0.5, rel=1e-12)
    for i in (1, 2, 3):
        cell = rows[f"kb_{i}"].metrics["rms_u"]
        assert cell.autodiff == pytest.approx(cell.fd, rel=1e-3, abs=1e-9)
    assert abs(rows["kb_2"].metrics["rms_u"].estimate) > 1e-4  # kb_2 enters K_2 and moves the control


def test_parameters_list_the_variant_fields_the_gains_carry():
    g = ct.Gains(c=[3.0, 3.0], a=2.0, gamma=1.0, sigma=0.1, zeta=20.0, k_I=2.0, Gamma=[5.0, 6.0], ell=4.0)
    params = S.parameters(g, 2)
    assert [p.label for p in params][-5:] == ["k_I", "Gamma_1", "Gamma_2", "ell_1", "ell_2"]
    assert [p.value for p in params][-5:] == [2.0, 5.0, 6.0, 4.0, 4.0]
    base = S._log_base(g, 2)
    pop = S._population(S._shifted(base, params, 0.1))
    j = [p.label for p in params].index("Gamma_2")
    assert pop.k_I.shape == (2 * len(params),) and pop.Gamma.shape == pop.ell.shape == (2 * len(params), 2)
    assert pop.Gamma[2 * j].tolist() == pytest.approx([5.0, 6.0 * math.exp(0.1)])
    assert pop.Gamma[2 * j + 1].tolist() == pytest.approx([5.0, 6.0 * math.exp(-0.1)])
    assert [p.label for p in S.parameters(ct.Gains(c=3.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0), 2)][-1] == "zeta"


def _integral_action_case(tmp_path, controller=True):
    """A TOML scenario (example 1, first-order filter: no sign() switching) and a gains file with k_I."""
    cfg = tmp_path / "smooth.toml"
    cfg.write_text('[scenario]\npreset = "paper-example-1"\nfilter = "first-order"\nfilter_tau = 0.05\n')
    gains = {"c": [5.7, 5.7, 5.7], "a": 2.0, "gamma": 1.0, "sigma": 0.1, "zeta": 20.0, "k_I": 2.0}
    if controller:
        gains["controller"] = ct.IntegralAction().to_dict()
    path = tmp_path / "gains.json"
    path.write_text(json.dumps({"gains": gains}))
    return cfg, path


@pytest.mark.slow
def test_integral_action_gains_run_in_their_structure_with_a_k_I_row(tmp_path, capsys):
    cfg, gains = _integral_action_case(tmp_path)
    out = tmp_path / "sens.json"
    assert sens_cli.main([str(gains), "--config", str(cfg), "--paths", "4", "--groups", "2", "--horizon", "0.3",
                   "--fd-step", "1e-4", "--no-compile", "--no-progress", "--json", str(out)]) == 0
    assert "(integral-action)" in capsys.readouterr().err
    rows = json.loads(out.read_text())["sensitivity"]
    assert list(rows)[-4:] == ["kb_1", "kb_2", "kb_3", "k_I"] and rows["k_I"]["value"] == 2.0
    k_i = rows["k_I"]
    for name in S.METRICS:
        scale = max(abs(r[f"{name}_fd"]) for r in rows.values())
        assert k_i[f"{name}_autodiff"] == pytest.approx(k_i[f"{name}_fd"], rel=1e-3, abs=1e-6 * scale), name
    assert abs(k_i["rms_e_late_fd"]) > 1e-3 * abs(rows["c_1"]["rms_e_late_fd"])  # the integral moves tracking


def test_variant_fields_without_their_structure_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(ct, "simulate", _no_simulation)
    cfg, gains = _integral_action_case(tmp_path, controller=False)
    assert sens_cli.main([str(gains), "--config", str(cfg), "--no-compile"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the gains set k_I") and "paper's structure" in err and "gains.controller" in err


def _no_simulation(*a, **k):
    raise AssertionError("simulate ran on bad input")


def _custom_plant(tmp_path, kb_offset="[-0.5, 2.0]"):
    """examples/custom_plant.toml with kb_i's offsets replaced (default: kb_1(t) <= 0 throughout), and gains."""
    text = (ROOT / "examples" / "custom_plant.toml").read_text()
    text = text.replace('"custom_plant.py:', f'"{ROOT / "examples" / "custom_plant.py"}:')
    assert "offset = [1.0, 2.0]" in text
    cfg = tmp_path / "custom.toml"
    cfg.write_text(text.replace("offset = [1.0, 2.0]", f"offset = {kb_offset}"))
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"c": [3.0, 3.0], "a": 2.0, "gamma": 1.0, "sigma": 0.1, "zeta": 20.0}))
    return cfg, gains


def test_allow_infeasible_runs_a_negative_barrier_offset_and_json_is_optional(tmp_path, capsys, monkeypatch):
    cfg, gains = _custom_plant(tmp_path)
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.iterdir())
    rc = sens_cli.main([str(gains), "--config", str(cfg), "--paths", "2", "--groups", "2", "--horizon", "0.05",
                 "--no-compile", "--no-progress", "--allow-infeasible"])
    out, err = capsys.readouterr()
    assert rc == 0 and "note: kb_1(t) reaches -0.5 <= 0" in err and "--allow-infeasible" in err
    assert out.startswith("param ") and "kb_1" in out and "wrote" not in out  # the table, and no file
    assert sorted(tmp_path.iterdir()) == before


def test_negative_barrier_offset_without_the_flag_exits_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(ct, "simulate", _no_simulation)
    cfg, gains = _custom_plant(tmp_path)
    assert sens_cli.main([str(gains), "--config", str(cfg), "--no-compile"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: scenario 'custom-pendulum' is infeasible") and "kb_1(t) reaches -0.6 <= 0" in err
    assert "--allow-infeasible" in err
    # the design's own bounds likewise, on a feasible scenario
    cfg, gains = _custom_plant(tmp_path, kb_offset="[1.0, 2.0]")
    design = json.loads(gains.read_text()) | {"kb": {"offset": [1.0, -0.2], "amplitude": [0.1, 0.0],
                                                     "omega": [1.0, 0.0]}}
    gains.write_text(json.dumps(design))
    assert sens_cli.main([str(gains), "--config", str(cfg), "--no-compile"]) == 2
    err = capsys.readouterr().err
    assert "the gains' kb_2(t) reaches -0.2 <= 0" in err and "--allow-infeasible" in err


def _unwritable_folders(tmp_path) -> list[Path]:
    """Folders in which no file can be made: /proc (even for root) and a read-only folder (not for root)."""
    out = [Path("/proc")] if Path("/proc/self").is_dir() else []
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        ro = tmp_path / "read-only"
        ro.mkdir(mode=0o500)
        out.append(ro)
    if not out:
        pytest.skip("no unwritable folder on this system")
    return out


@pytest.mark.parametrize("flag", ["--json", "--plot"])
def test_unwritable_outputs_exit_2_before_any_simulation(tmp_path, capsys, monkeypatch, flag):
    monkeypatch.setattr(ct, "simulate", _no_simulation)
    good = tmp_path / "sens.json"
    for folder in _unwritable_folders(tmp_path):
        target = folder / ("sens.json" if flag == "--json" else "sens.png")
        other = ["--plot", str(tmp_path / "sens.png")] if flag == "--json" else ["--json", str(good)]
        argv = [str(PAPER), "--preset", "paper-example-1", flag, str(target), *other, "--no-compile"]
        assert sens_cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {flag} {target}: cannot write in {folder}") and "writable folder" in err
    assert sens_cli.main([str(PAPER), "--preset", "paper-example-1", flag, str(tmp_path), "--no-compile"]) == 2
    assert f"{flag} {tmp_path}: an existing folder; give a file name" in capsys.readouterr().err
    assert not good.exists() and not (tmp_path / "sens.png").exists()


@pytest.mark.parametrize("threads", ["0", "-2"])
def test_threads_below_1_exit_2(tmp_path, capsys, monkeypatch, threads):
    monkeypatch.setattr(ct, "simulate", _no_simulation)
    assert sens_cli.main([str(PAPER), "--preset", "paper-example-1", "--threads", threads, "--no-compile"]) == 2
    assert capsys.readouterr().err.startswith(f"error: --threads {threads}: give an integer >= 1")


def test_help_is_literal_complete_and_lists_exit_codes():
    import argparse

    parser = sensitivity_parser()
    text = parser.format_help()
    assert "95 % intervals" in text and "%%" not in text
    assert "SPEC" not in text and "NUMERICS" not in text
    assert all(action.help for action in parser._actions), [a.dest for a in parser._actions if not a.help]
    assert "0 done, 2 bad input" in text and "130 interrupted" in text
    json_flag = next(a for a in parser._actions if "--json" in a.option_strings)
    assert not json_flag.required and isinstance(json_flag, argparse._StoreAction)
