"""tuning.plots at tiny sizes: what each figure draws, read back from the figure as it is saved."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import cfc_torch as C
from tuning import plots
from tuning.checks import CheckEntry
from tuning.records import IterationRecord
from tuning.sensitivity import MetricSensitivity, ParameterSensitivity, SensitivityReport
from tuning.trajectories import record_designs, transient

mpl_collections = pytest.importorskip("matplotlib.collections")
Figure = pytest.importorskip("matplotlib.figure").Figure
to_rgba = pytest.importorskip("matplotlib.colors").to_rgba

PNG = b"\x89PNG\r\n\x1a\n"
OTHER = C.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=12.0)


class _Saved(dict):
    """{path: summary} of the figures saved; `write` False: summarised only, no file written."""

    write = True


@pytest.fixture
def saved(monkeypatch):
    """Every figure as it is saved: per axes its lines (label, x, y, colour, marker), titles, labels, bands,
    texts, ticks, bars, error bars and legend; the figure's title and legend."""
    got = _Saved()
    real = Figure.savefig

    def savefig(fig, path, *args, **kwargs):
        axes = []
        for ax in fig.axes:
            axes.append({
                "lines": [(ln.get_label(), np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float),
                           ln.get_color(), ln.get_marker()) for ln in ax.get_lines()],
                "title": ax.get_title(), "ylabel": ax.get_ylabel(), "xlabel": ax.get_xlabel(),
                "bands": sum(isinstance(c, mpl_collections.PolyCollection) for c in ax.collections),
                "texts": [t.get_text() for t in ax.texts],
                "ticks": [t.get_text() for t in ax.get_yticklabels()],
                "ylim": ax.get_ylim(),
                "bars": [(p.get_width(), p.get_facecolor()) for p in ax.patches],
                "err": [seg for c in ax.collections if isinstance(c, mpl_collections.LineCollection)
                        for seg in c.get_segments()],
                "legend": [t.get_text() for t in ax.get_legend().get_texts()] if ax.get_legend() else [],
            })
        got[str(path)] = {"axes": axes, "suptitle": fig._suptitle.get_text() if fig._suptitle else "",
                          "legend": [t.get_text() for leg in fig.legends for t in leg.get_texts()]}
        return real(fig, path, *args, **kwargs) if got.write else None

    monkeypatch.setattr(Figure, "savefig", savefig)
    return got


def _png(path) -> None:
    data = Path(path).read_bytes()
    assert data[:8] == PNG and len(data) > 5_000, path


def _line(ax: dict, label: str):
    return next(ln for ln in ax["lines"] if ln[0] == label)


@pytest.fixture(scope="module")
def paper_run():
    """Paper example 1, the paper gains and OTHER on the same noise: the arrays of plot_paper_figures."""
    ex1 = C.presets.paper_example_1()
    pop = C.Gains.stack([ex1.paper_gains, OTHER], kb_default=ex1.kb)
    with torch.no_grad():
        res = C.simulate(ex1, pop, t_final=0.3, n_paths=3, seed=7, record_every=10, compile=False)
    traj = {k: getattr(res, k).to(torch.float64).numpy().copy() for k in ("x", "theta", "r", "u", "v")}
    traj["xd"] = res.w[..., 0].to(torch.float64).numpy()
    t = res.t.numpy()
    for k in ("x", "theta", "r", "u", "v"):  # path 2 of OTHER is gone after t = 0.15 s: its band stops there
        traj[k][t > 0.15, 1, 2] = np.nan
    kc = ex1.kc.value(res.t.to(torch.float64)).numpy()
    return ex1, t, traj, kc


def test_paper_figures_draw_bands_bounds_and_the_sample_path_of_each_design(tmp_path, saved, paper_run):
    ex1, t, traj, kc = paper_run
    c_l, c_r = ex1.dead_zone.c_l, ex1.dead_zone.c_r
    folder = tmp_path / "new" / "figs"
    files = plots.plot_paper_figures(t, traj, ["paper", "tuned"], kc, folder, dead_zone=(c_l, c_r), sample=1,
                                     title="ex1\n")
    names = ["fig2_x1.png", "fig3_x2.png", "fig4_x3.png", "fig5_theta.png", "fig6_r.png", "fig7_u_v.png"]
    assert files == [str(folder / n) for n in names]
    for f in files:
        _png(f)
    figs = [saved[f] for f in files]
    assert [len(f["axes"]) for f in figs] == [2, 1, 1, 3, 3, 2]
    assert [f["suptitle"].split(":")[0] for f in figs] == [f"ex1\nFig. {k}" for k in range(2, 8)]
    assert figs[3]["suptitle"].endswith("θ̂_1, θ̂_2, θ̂_3") and figs[4]["suptitle"].endswith("r_1, r_2, r_3")
    # Fig. 2: ±kc_1 and x_d, then per design its median, its band and the sample path (the same path for both)
    top, err = figs[0]["axes"]
    np.testing.assert_allclose(_line(top, "±kc_1")[2], kc[:, 0])
    assert any(np.allclose(ln[2], -kc[:, 0]) for ln in top["lines"] if ln[0].startswith("_"))
    np.testing.assert_allclose(_line(top, "x_d")[2], traj["xd"][:, 0, 0])
    for d, name in enumerate(["paper", "tuned"]):
        np.testing.assert_allclose(_line(top, f"{name}: median, 5-95 %")[2], np.nanmedian(traj["x"][:, d, :, 0], 1))
        np.testing.assert_allclose(_line(top, f"{name}: sample path")[2], traj["x"][:, d, 1, 0])
        np.testing.assert_allclose(_line(err, f"{name}: median, 5-95 %")[2],
                                   np.nanmedian(traj["x"][:, d, :, 0] - traj["xd"][:, d], 1))
    assert top["bands"] == err["bands"] == 2 and (top["ylabel"], err["ylabel"]) == ("x_1", "e = x_1 - x_d")
    assert top["legend"][:2] == ["±kc_1", "x_d"] and err["xlabel"] == "t [s]" and top["xlabel"] == ""
    # the band of the design whose path failed is over the paths still running
    assert np.isfinite(_line(top, "tuned: median, 5-95 %")[2]).all()
    # Figs. 3-4: x_2, x_3 under their own constraints
    for i, f in ((1, figs[1]), (2, figs[2])):
        (ax,) = f["axes"]
        np.testing.assert_allclose(_line(ax, f"±kc_{i + 1}")[2], kc[:, i])
        assert ax["ylabel"] == f"x_{i + 1}" and ax["bands"] == 2
    # Figs. 5-6: one panel per channel
    assert [a["ylabel"] for a in figs[3]["axes"]] == ["θ̂_1", "θ̂_2", "θ̂_3"]
    assert [a["ylabel"] for a in figs[4]["axes"]] == ["r_1", "r_2", "r_3"]
    np.testing.assert_allclose(_line(figs[4]["axes"][2], "paper: median, 5-95 %")[2],
                               np.nanmedian(traj["r"][:, 0, :, 2], 1))
    # Fig. 7: the dead zone's thresholds on v, none on u
    ax_v, ax_u = figs[5]["axes"]
    flat = sorted(float(ln[2][0]) for ln in ax_v["lines"] if ln[0].startswith("_") and np.ptp(ln[2]) == 0)
    assert flat == [c_l, c_r]
    assert not any(ln[0].startswith("_") and np.ptp(ln[2]) == 0 for ln in ax_u["lines"])
    assert (ax_v["ylabel"], ax_u["ylabel"]) == ("v", "u = D(v)")


def test_paper_figures_of_a_two_state_design_without_dead_zone(tmp_path, saved, paper_run):
    _, t, traj, kc = paper_run
    two = {k: (v[..., :2] if v.ndim == 4 else v)[:, :1] for k, v in traj.items()}
    saved.write = False
    files = plots.plot_paper_figures(t, two, ["paper"], kc[:, :2], tmp_path)
    assert [Path(f).name for f in files] == ["fig2_x1.png", "fig3_x2.png", "fig4_theta.png", "fig5_r.png",
                                                    "fig6_u_v.png"]
    ax_v = saved[files[-1]]["axes"][0]
    assert not any(ln[0].startswith("_") for ln in ax_v["lines"])  # no thresholds without a dead zone
    assert saved[files[0]]["suptitle"].startswith("Fig. 2:")
    assert len(saved[files[2]]["axes"]) == 2


def _record(it: int, cost: float, barrier: float, check: CheckEntry | None = None) -> dict:
    row = {"iteration": it, "seed": it, "cost": cost, "tracking_late": cost / 2, "effort": 0.0, "barrier": barrier,
           "violation_fraction": 0.1 * it, "grad_norm": 10.0 / it, "wall_s": 0.1}
    return {**row, **(check.record() if check is not None else {})}


def test_history_draws_the_terms_it_has_with_gaps_where_a_term_is_zero(tmp_path, saved):
    passed = CheckEntry(passed=True, violations=0, paths=8, score=0.25, rms_e_late=0.5, peak=0.7)
    failed = CheckEntry(passed=False, violations=3, paths=8, score=0.1, rms_e_late=0.3, peak=1.2)
    rows = [_record(1, 4.0, 0.5), _record(2, 2.0, 0.0), _record(3, 1.0, 0.2, passed), _record(4, 0.5, 0.1, failed)]
    history = [IterationRecord.from_dict(rows[0]), *rows[1:]]  # records and their dict forms alike
    out = tmp_path / "history.png"
    plots.plot_history(history, out)
    _png(out)
    cost, viol, grad = saved[str(out)]["axes"]
    # effort is zero throughout and risk, peak, ... are missing: not drawn
    assert cost["legend"] == ["cost", "tracking_late", "barrier", "check passed (score)"]
    np.testing.assert_allclose(_line(cost, "cost")[2], [4.0, 2.0, 1.0, 0.5])
    np.testing.assert_array_equal(np.isnan(_line(cost, "barrier")[2]), [False, True, False, False])
    star = _line(cost, "check passed (score)")  # only the passing check, at its score
    assert (list(star[1]), list(star[2]), star[4]) == ([3.0], [0.25], "*")
    np.testing.assert_allclose(viol["lines"][0][2], [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(grad["lines"][0][2], [10.0, 5.0, 10 / 3, 2.5])
    assert grad["xlabel"] == "iteration" and cost["ylabel"] == "minibatch cost [-]"


def test_history_value_that_a_log_axis_cannot_draw_is_a_gap():
    assert [plots._positive(v) for v in (2, "3.5")] == [2.0, 3.5]
    assert all(math.isnan(plots._positive(v)) for v in (0, -1.0, None, "x", math.inf, math.nan))


def _sens_row(est_from: str, **metrics) -> ParameterSensitivity:
    cells = {name: MetricSensitivity(estimate=e, ci=(lo, hi), autodiff=e, autodiff_ci=(lo, hi), fd=None,
                                     fd_ci=(None, None), agree=None) for name, (e, lo, hi) in metrics.items()}
    return ParameterSensitivity(value=1.0, estimate_from=est_from, metrics=cells)


def _sens_report(rows: dict[str, ParameterSensitivity]) -> SensitivityReport:
    return SensitivityReport(scenario="ex1", gains=C.presets.paper_example_1().paper_gains, paths=4, groups=2,
                             group_sizes=(2, 2), seeds=(1, 2), t_final=0.2, dt=0.001, fd_step=0.05, risk_tau=0.1,
                             confidence=0.95, failed_paths=0, engine="eager", wall_s=0.0, definitions={},
                             metrics={}, sensitivity=rows)


def test_sensitivity_bars_carry_their_intervals_and_mark_central_differences(tmp_path, saved):
    report = _sens_report({
        "c_1": _sens_row("autodiff", rms_e_late=(-0.5, -0.7, -0.2), rms_u=(0.3, 0.1, 0.4), risk=(0.0, -0.1, 0.1),
                         sd_e_late=(0.1, 0.0, 0.2)),
        "zeta": _sens_row("central difference", rms_e_late=(0.2, 0.1, 0.5), rms_u=(1.5, None, 2.0),
                          risk=(0.01, 0.0, 0.02)),
        "kb_1": _sens_row("autodiff", rms_e_late=(0.05, 0.0, 0.1), rms_u=(-0.2, -0.4, None), risk=(0.3, 0.35, 0.4)),
    })
    out = tmp_path / "sens.png"
    plots.plot_sensitivity(report, out)
    _png(out)
    fig = saved[str(out)]
    # sd_e_late is in one row only, mean_e_late in none: three panels, in METRICS order
    assert [a["title"] for a in fig["axes"]] == ["d rms_e_late / d log p", "d rms_u / d log p", "d risk / d log p"]
    first, rms_u, risk = fig["axes"]
    assert first["ticks"] == ["c_1", "zeta *", "kb_1"] and first["ylim"][0] > first["ylim"][1]  # top row first
    assert [w for w, _ in first["bars"]] == [-0.5, 0.2, 0.05]
    assert [c for _, c in first["bars"]] == [to_rgba("C0"), to_rgba("C1"), to_rgba("C0")]  # C1: central difference
    # error bars from lo to hi; a missing bound draws no arm on its side; an interval not around its
    # estimate (risk of kb_1: [0.35, 0.4] above 0.3) draws no arm below
    ends = lambda ax: [(round(s[0][0], 9), round(s[1][0], 9)) for s in ax["err"]]  # noqa: E731
    assert ends(first) == [(-0.7, -0.2), (0.1, 0.5), (0.0, 0.1)]
    assert ends(rms_u) == [(0.1, 0.4), (1.5, 2.0), (-0.4, -0.2)]
    assert ends(risk) == [(-0.1, 0.1), (0.0, 0.02), (0.3, 0.4)]
    assert first["texts"] == ["-0.5", "0.2", "0.05"] and rms_u["texts"] == ["0.3", "1.5", "-0.2"]
    assert fig["suptitle"].startswith("ex1: 4 paths of 0.2 s (* central difference")


def test_simulate_designs_runs_each_structure_on_the_same_noise():
    ex1 = C.presets.paper_example_1()
    variant = C.Design(gains=dataclasses.replace(ex1.paper_gains, k_I=4.0), variant=C.IntegralAction(limit=3.0))
    kw = {"t_final": 0.05, "n_paths": 2, "seed": 3, "record_every": 5}
    first, x = plots.simulate_designs(ex1, [ex1.paper_gains, variant, OTHER], **kw)
    assert x.dtype == torch.float64 and x.shape == (first.t.shape[0], 3, 2, 3)
    assert first.x.shape[1] == 2  # the first structure's population: the paper gains and OTHER
    with torch.no_grad():
        alone = C.simulate(ex1, OTHER, **kw)
        integral = C.simulate(variant.scenario(ex1), variant.gains, **kw)
    torch.testing.assert_close(x[:, 2], alone.x.to(torch.float64), rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(x[:, 1], integral.x.to(torch.float64), rtol=1e-6, atol=1e-9)
    assert not torch.equal(x[:, 0], x[:, 1])


def test_trajectories_mark_violations_and_the_settling_time(tmp_path, saved):
    ex1 = C.presets.paper_example_1()
    run = record_designs(ex1, {"paper": ex1.paper_gains, "tuned": OTHER}, paths=3, seed=5, t_final=0.1,
                         record_every=10)
    x, alive = run.x.copy(), run.alive.copy()
    x[:, 1, :, 0] = run.xd  # "tuned" tracks exactly: |e| = 0 throughout, settled from the first row
    x[4, 0, 1, 1] = 1.5 * run.kc[4, 1]  # one excursion of x_2 beyond kc_2 on a path of "paper"
    alive[8:, 0, 2] = False  # a path of "paper" fails at row 8: not drawn after
    run = dataclasses.replace(run, x=x, alive=alive)
    out = tmp_path / "traj.png"
    saved.write = False  # tests/test_plots.py writes this figure
    plots.plot_trajectories(ex1, None, out, recorded=run, returned="tuned")
    fig = saved[str(out)]
    axes = fig["axes"]  # (n + 2) rows of two, row-major
    assert len(axes) == 2 * (ex1.n + 2)
    marks = [ln for a in axes for ln in a["lines"] if ln[4] == "x"]
    assert len(marks) == 1 and marks[0][0] == "|x_i| >= kc_i" and marks[0][3] == "r"
    assert (list(marks[0][1]), list(marks[0][2])) == ([run.t[4]], [x[4, 0, 1, 1]])
    assert axes[2]["ylabel"] == "x_2 [-]"
    ax_e = axes[2 * ex1.n]
    vertical = [ln for ln in ax_e["lines"] if len(ln[1]) == 2 and ln[1][0] == ln[1][1]]
    st = [transient(run, d) for d in range(2)]
    assert st[1].e_settling_s == run.t[0]
    assert sorted(ln[1][0] for ln in vertical) == sorted(s.e_settling_s for s in st if s.e_settling_s is not None)
    assert "tuned (returned)" in fig["legend"] and "paper" in fig["legend"]
    assert fig["legend"].count("|x_i| >= kc_i") == 1
    assert fig["suptitle"].startswith(f"{ex1.name}: 3 paths per design on the same noise (seed 5)")
