"""tuning.baselines and benchmarks/tuners.py: every tuner on one budget of simulated path-steps.

Tiny horizons, few paths, compile off. The path-steps are counted by wrapping cfc_torch.simulate
(every module calls it through the package attribute), so "what a method reports" is compared
with "what it simulated".
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import sys
from pathlib import Path

import pytest
import torch

import cfc_torch
from tuning.baselines import (
    BaselineError,
    BaselineSettings,
    Evaluator,
    TunerBudget,
    log_excess,
    log_excess_box,
    make_search,
    run_baseline,
    run_tuner,
    theta_from_log_excess,
)
from tuning.cost import CostWeights
from tuning.checks import CheckEntry, better
from tuning.settings import TunerSettings
from tuning.params import GainSpace, gentle_start
from tuning.verify import VerificationSettings

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import tuners as bench

CHECK_FIELDS = {f.name for f in dataclasses.fields(CheckEntry)}

TINY = TunerSettings(iterations=3, paths=4, horizon=0.02, check_every=2, check_paths=6, seed=1, compile=False,
                     patience=None)
TINY_V = VerificationSettings(t_final=0.05, batch=6, compile=False)
BENCH_FLAGS = ["--no-compile", "--iterations", "3", "--paths", "4", "--tune-horizon", "0.02", "--check-paths", "6",
               "--check-every", "2", "--horizon", "0.05", "--verify-paths", "10", "--verify-batch", "5",
               "--tune", "c,zeta"]


@pytest.fixture
def space(ex1) -> GainSpace:
    return GainSpace(start=gentle_start(ex1.paper_gains, 3), n=3, tune="c,zeta")


@pytest.fixture
def simulated(monkeypatch) -> list[int]:
    """Path-steps of every cfc_torch.simulate call (candidates x paths x steps), in order."""
    calls: list[int] = []
    real = cfc_torch.simulate

    def counting(*args, **kwargs):
        res = real(*args, **kwargs)
        calls.append(res.violated.numel() * res.steps)
        return res

    monkeypatch.setattr(cfc_torch, "simulate", counting)
    return calls


def _need(method: str) -> None:
    if method == "cma":
        pytest.importorskip("cma")
    if method == "tpe":
        pytest.importorskip("optuna")


# ---------------------------------------------------------------------------- coordinates
def test_log_excess_is_log_of_gain_minus_floor(space, gen):
    theta = space.sample(5, gen)
    y = log_excess(space, theta)
    g = space.to_gains(theta)
    assert torch.allclose(torch.exp(y[:, :3]), g.c.to(torch.float64) - 1.5, rtol=1e-10)
    assert torch.allclose(torch.exp(y[:, 3]), g.zeta.to(torch.float64), rtol=1e-10)
    lo, hi = log_excess_box(space)
    assert bool(((y > lo) & (y < hi)).all())
    assert torch.allclose(theta_from_log_excess(space, y), theta, rtol=1e-8, atol=1e-8)


def test_log_excess_outside_the_box_maps_to_finite_gains_at_its_ends(space):
    lo, hi = log_excess_box(space)
    theta = theta_from_log_excess(space, torch.stack([lo - 5.0, hi + 5.0]))
    assert bool(torch.isfinite(theta).all())
    g = space.to_gains(theta)
    c_lo, c_hi = space.bounds("c")
    assert float(g.c[0].min()) == pytest.approx(c_lo, rel=1e-4) and float(g.c[1].max()) == pytest.approx(c_hi, rel=1e-4)


# ---------------------------------------------------------------------------- budget accounting
@pytest.mark.parametrize("early_stop", [False, True])
def test_tuner_reports_the_path_steps_it_simulated(ex1, space, simulated, early_stop):
    kw = {"iterations": 5}
    if early_stop:  # fixed noise and no step: the smoothed cost stalls, the tuner stops after iteration 2
        kw.update(patience=1, noise="fixed", lr=1e-9, check_every=3)
    s = TunerSettings(**{**TINY.to_dict(), **kw})
    plan = TunerBudget.of(ex1, space, s, TINY_V)
    run = run_tuner(ex1, space, settings=s, weights=CostWeights(), verification=TINY_V)
    assert run.spent == sum(simulated)
    assert run.spent <= plan.planned(s.iterations) == run.budget
    if early_stop:  # between checks: the last iterate's own check after the loop is counted too
        assert run.generations == 2 and len(run.checks) == 2
        assert run.spent == plan.planned(2) < plan.planned(5)
    else:
        assert run.generations == 5 and run.spent == plan.planned(5) and len(run.checks) == 1 + 3
    assert run.checks[-1]["source"] == f"iteration {run.generations}"
    # The curve ends at the spend, one point per check, and its last score is the selected design's.
    assert run.curve[-1][0] == run.spent and len(run.curve) == len(run.checks)
    chosen = next(c for c in run.checks if c["source"] == run.source)
    assert run.curve[-1][1] == (chosen["score"] if run.passed_check else None)


@pytest.mark.slow
def test_tuner_budget_counts_the_frontier_checks(ex1, simulated):
    # The start passes and one huge step fails (as in test_tuning_optimise): two bisection checks
    # follow the loop, and the spend, the checks and the curve include them.
    safe = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
    space = GainSpace(start=safe, n=3, tune="c")
    s = TunerSettings(iterations=1, paths=4, horizon=1.0, check_every=1, check_paths=8, lr=3.0, zeroth_order=(),
                      grad_clip=None, frontier_checks=2, patience=None, compile=False)
    # exact precision: the budget counts a check at its nominal size, without the float64 re-runs
    # of screened paths (the failing iterate's paths would be re-run)
    vs = VerificationSettings(t_final=1.0, batch=8, compile=False, precision="exact")
    plan = TunerBudget.of(ex1, space, s, vs)
    run = run_tuner(ex1, space, settings=s, weights=CostWeights(), verification=vs)
    assert [c["source"].split(":")[0] for c in run.checks] == ["start", "iteration 1", "frontier check 1",
                                                               "frontier check 2"]
    assert run.source in [c["source"] for c in run.checks]  # the selected design is one of the checks
    assert run.spent == sum(simulated) == plan.planned(1) == plan.check + plan.iteration + 3 * plan.check
    assert len(run.curve) == 4 and run.curve[-1][0] == run.spent


def test_budget_gives_the_tuner_the_iterations_that_fit(ex1, space):
    plan = TunerBudget.of(ex1, space, TINY, TINY_V)
    assert plan.minibatch == 4 * 20 and plan.probes == 2 * 4 * 20 and plan.check == 6 * 50
    assert plan.iterations_within(plan.planned(8) - 1) == 7
    assert plan.iterations_within(plan.planned(8)) == 8
    assert plan.planned(4) == plan.check + 4 * plan.iteration + 2 * plan.check  # checks after iterations 2 and 4
    assert plan.planned(5) == plan.check + 5 * plan.iteration + 3 * plan.check  # and the last one
    with pytest.raises(BaselineError, match="iterations_within"):
        run_tuner(ex1, space, settings=TINY, weights=CostWeights(), verification=TINY_V, budget=plan.planned(2))


@pytest.mark.parametrize("method", ["random", "cma", "tpe"])
def test_baseline_reports_the_path_steps_it_simulated_and_stays_within_budget(ex1, space, simulated, method):
    _need(method)
    base = BaselineSettings(popsize=5, paths=3, check_every=2)
    budget = TunerBudget.of(ex1, space, TINY, TINY_V).planned(TINY.iterations)
    ev = Evaluator(ex1, space, settings=TINY, weights=CostWeights(), verification=TINY_V)
    search = make_search(method, space, start=space.to_theta(), settings=base, seed=TINY.seed)
    run = run_baseline(search, ev, start=space.to_theta(), budget=budget, settings=base)
    assert run.spent == sum(simulated) == ev.spent
    assert run.spent <= budget
    unchecked = run.evaluations - (len(run.checks) - 1)
    assert unchecked == 0 or run.spent + ev.check_cost > budget  # it stopped because nothing more fit
    assert run.generations >= 1 and run.evaluations == 5 * run.generations
    assert [c["spent"] for c in run.checks] == [b for b, _ in run.curve]
    # The selection is the tuner's rule over its checks.
    best = None
    for c in run.checks:
        entry = CheckEntry.from_dict({k: v for k, v in c.items() if k in CHECK_FIELDS})
        if better(entry, None if best is None else best[0]):
            best = (entry, c)
    assert run.source == best[1]["source"] and run.passed_check == best[0].passed


@pytest.mark.parametrize("margins", ["fixed", "adaptive"])
def test_adaptive_margins_tighten_the_cost_after_each_failed_check(ex1, space, monkeypatch, margins):
    from tuning import baselines

    def failing(scenario, cands, **kw):  # every check fails, with the fields `better` reads
        return [CheckEntry(violations=1, paths=6, score=1.0, passed=False, rms_e_late=0.1, peak=1.1,
                           tail=None, first_violation_s=0.01) for _ in cands]

    onsets: list[float] = []
    real = cfc_torch.simulate

    def recording(*args, **kwargs):
        onsets.append(kwargs["barrier_onset"])
        return real(*args, **kwargs)

    monkeypatch.setattr(baselines, "check_entries", failing)
    monkeypatch.setattr(cfc_torch, "simulate", recording)
    base = BaselineSettings(popsize=2, paths=2, check_every=1, margins=margins)
    ev = Evaluator(ex1, space, settings=TINY, weights=CostWeights(), verification=TINY_V)
    run = run_baseline(make_search("random", space, start=space.to_theta(), settings=base, seed=0), ev,
                       start=space.to_theta(), budget=ev.check_cost * 6 + 5 * ev.minibatch_cost(2, 2), settings=base)
    steps = [c["barrier_onset"] for c in run.checks]
    if margins == "fixed":
        assert set(steps) == {0.8} and set(onsets) == {0.8}
    else:  # the tuner's ladder: q0 down 0.05 per failed check of a candidate (not the start's), weights doubled
        assert len(steps) == 6
        assert steps == pytest.approx([0.8, 0.8, 0.75, 0.7, 0.65, 0.6])
        assert [c["penalty_scale"] for c in run.checks] == [1.0, 1.0, 2.0, 4.0, 8.0, 16.0]
        assert onsets == pytest.approx(steps[1:])  # generation g's cost is the one its check reports
        assert run.evaluations == 2 * (len(run.checks) - 1)  # the pool is dropped: one check per generation


def test_baseline_refuses_a_budget_without_room_for_one_generation(ex1, space):
    base = BaselineSettings(popsize=5, paths=3, check_every=2)
    ev = Evaluator(ex1, space, settings=TINY, weights=CostWeights(), verification=TINY_V)
    with pytest.raises(BaselineError, match="budget = 10 path-steps"):
        run_baseline(make_search("random", space, start=space.to_theta(), settings=base, seed=0), ev,
                     start=space.to_theta(), budget=10, settings=base)


def test_generations_cost_what_a_tuner_iteration_costs(space):
    s = TunerSettings(paths=256)  # ζ by central differences: 3 x 256 paths per iteration
    base = BaselineSettings.matching(space, s)
    assert base.popsize == 4 + int(3 * math.log(4)) == 8
    assert base.paths == 96 and base.check_every == s.check_every


@pytest.mark.parametrize("bad", [{"popsize": 0}, {"paths": 2.5}, {"check_every": -1}, {"sigma0": 0.0},
                                 {"margins": "loose"}])
def test_baseline_settings_name_the_bad_field(bad):
    kw = {"popsize": 4, "paths": 2, "check_every": 1, **bad}
    with pytest.raises(BaselineError, match=f"BaselineSettings.{next(iter(bad))}"):
        BaselineSettings(**kw)


# ---------------------------------------------------------------------------- the searches
def test_cma_starts_at_the_start_in_log_excess(space):
    pytest.importorskip("cma")
    search = make_search("cma", space, start=space.to_theta(), settings=BaselineSettings(popsize=6, paths=1,
                                                                                         check_every=1), seed=3)
    assert torch.allclose(torch.as_tensor(search.es.mean), log_excess(space, space.to_theta()), atol=1e-12)
    theta = search.ask(6)
    assert theta.shape == (6, space.dim) and bool(torch.isfinite(theta).all())
    with pytest.raises(BaselineError, match="population is 6"):
        search.ask(5)


def test_tpe_is_told_feasibility_and_starts_with_the_start(space):
    pytest.importorskip("optuna")
    search = make_search("tpe", space, start=space.to_theta(), settings=BaselineSettings(popsize=3, paths=1,
                                                                                         check_every=1), seed=3)
    theta = search.ask(3)
    assert torch.allclose(theta[0], space.to_theta(), atol=1e-8)
    search.tell(theta, torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.0, 0.25, 0.0]))
    trials = search.study.trials
    assert [t.value for t in trials] == [1.0, 2.0, 3.0]
    told = [t.constraints.get("violation") if hasattr(t, "constraints") and t.constraints else
            t.user_attrs["violation"] for t in trials]
    assert told == [0.0, 0.25, 0.0]


# ---------------------------------------------------------------------------- the benchmark
def _run_bench(tmp_path: Path, *extra: str) -> tuple[dict, str]:
    out, fig, md = tmp_path / "r.json", tmp_path / "f.png", tmp_path / "t.md"
    code = bench.main([*BENCH_FLAGS, *extra, "--out", str(out), "--figure", str(fig), "--markdown", str(md)])
    assert code == 0
    assert fig.stat().st_size > 1000
    return json.loads(out.read_text()), md.read_text()


def _rows(table: str, first_header: str) -> list[list[str]]:
    lines = table.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header} "))
    rows = []
    for line in lines[at + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def _check_benchmark(data: dict, table: str, methods: list[str], seeds: list[int]) -> None:
    runs = data["runs"]
    assert [(r["method"], r["seed"]) for r in runs] == [(m, s) for s in seeds for m in methods]
    # Every design on the same held-out noise: the same verify-role seeds, paths and horizon.
    reports = [r["verification"] for r in runs] + [data["reference"]["start"]]
    assert len({(tuple(r["seeds"]), r["paths"], r["t_final"], r["role"]) for r in reports}) == 1
    assert reports[0]["role"] == "verify" and reports[0]["paths"] == 10
    budget = data["budget"]["path_steps"]
    for r in runs:
        assert r["spent"] <= budget and r["budget"] == budget and r["curve"][-1][0] == r["spent"]
    # JSON and markdown agree: the table is the JSON's, and its figures are the runs'.
    assert table.strip() == data["table"] == bench.markdown(data)
    summary_rows = {row[0]: row for row in _rows(table, "method | verified")}
    for m in methods:
        mine = [r for r in runs if r["method"] == m]
        late = statistics.median(r["verification"]["metrics"]["rms_e_late"] for r in mine)
        assert summary_rows[m][1] == str(sum(r["verification"]["verified"] for r in mine))
        assert summary_rows[m][2] == f"{late:.3f}"
        assert summary_rows[m][6] == f"{statistics.median(r['spent'] for r in mine) / 1e6:.3g}"
    seed_rows = _rows(table, "method | seed")
    assert len(seed_rows) == len(runs)
    for row, r in zip(seed_rows, runs, strict=True):
        assert row[:2] == [r["method"], str(r["seed"])]
        assert row[2] == f"{r['verification']['metrics']['rms_e_late']:.3f}"
        assert row[3] == str(r["verification"]["violations"])


@pytest.mark.slow
def test_benchmark_runs_gradient_and_random_on_one_budget(tmp_path, simulated):
    data, table = _run_bench(tmp_path, "--methods", "gradient,random", "--seeds", "0,1")
    _check_benchmark(data, table, ["gradient", "random"], [0, 1])
    # Everything simulated is accounted for: the runs' spend plus the one held-out population.
    v = data["verification_settings"]
    held_out = (len(data["runs"]) + 1) * v["paths"] * round(v["t_final"] / v["dt"])
    assert sum(simulated) == sum(r["spent"] for r in data["runs"]) + held_out
    # The figure can be redrawn from the file alone.
    again = tmp_path / "again.png"
    assert bench.main(["--replot", "--out", str(tmp_path / "r.json"), "--figure", str(again)]) == 0
    assert again.stat().st_size > 1000
    assert bench.main(["--replot", "--out", str(tmp_path / "none.json"), "--figure", str(again)]) == 2


def test_benchmark_runs_all_four_methods(tmp_path):
    pytest.importorskip("cma")
    pytest.importorskip("optuna")
    data, table = _run_bench(tmp_path, "--seeds", "0", "--popsize", "4")
    _check_benchmark(data, table, ["gradient", "random", "cma", "tpe"], [0])
    assert set(data["targets"]["beats_median"]) == {"random", "cma", "tpe"}
    reach = data["targets"]["reach_cma"]
    assert reach["cma_spent_median"] == data["runs"][2]["spent"]


def test_benchmark_budget_flag_sets_the_tuners_iterations(tmp_path):
    args = bench._parser().parse_args([*BENCH_FLAGS, "--budget", "5000", "--methods", "gradient,random"])
    setup = bench.build(args)
    assert setup.budget == 5000
    assert setup.plan.planned(setup.settings.iterations) <= 5000 < setup.plan.planned(setup.settings.iterations + 1)


def test_benchmark_takes_the_main_jobs_box_check_level_and_frontier_checks():
    args = bench._parser().parse_args([*BENCH_FLAGS, "--tune", "c,kb", "--box", "kb=0.1,4", "--check-tail-level",
                                       "2e-4", "--frontier-checks", "2", "--methods", "gradient,random"])
    setup = bench.build(args)
    assert setup.space.box["kb"] == (0.1, 4.0) and setup.settings.check_tail_level == 2e-4
    assert setup.settings.frontier_checks == 2 and setup.plan.frontier == 2
    assert setup.budget == setup.plan.planned(3) == setup.plan.check * (1 + 2 + 2) + 3 * setup.plan.iteration


@pytest.mark.parametrize("flags, field", [
    (["--box", "kb=0"], "--box kb=0"),
    (["--methods", "gradient,simplex"], "--methods"),
    (["--seeds", "0,x"], "--seeds"),
    (["--seeds", "1,1"], "--seeds"),
    (["--budget", "10"], "--budget 10"),
    (["--paths-each", "0"], "BaselineSettings.paths"),
    (["--tune", "c,kc"], "unknown gain"),
])
def test_benchmark_bad_input_exits_2_naming_the_flag(tmp_path, capsys, flags, field):
    code = bench.main([*BENCH_FLAGS, *flags, "--out", str(tmp_path / "r.json"), "--figure", str(tmp_path / "f.png")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and field in err
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("name", ["tuners_example1_kb", "tuners_example1_full", "tuners_example1_main"])
def test_docs_table_is_the_shipped_measurement(name):
    """docs/tuners.md shows the table and the command of each shipped result, the table is the one
    the file's data gives, and its summary is the median of its runs."""
    data = json.loads((ROOT / "benchmarks" / "results" / f"{name}.json").read_text())
    docs = (ROOT / "docs" / "tuners.md").read_text()
    assert data["table"] in docs
    assert data["table"] == bench.markdown(data)
    assert data["command"] in docs
    for m, s in data["summary"].items():
        late = [r["verification"]["metrics"]["rms_e_late"] for r in data["runs"] if r["method"] == m]
        assert s["rms_e_late_median"] == pytest.approx(statistics.median(late))
        assert all(r["spent"] <= data["budget"]["path_steps"] for r in data["runs"] if r["method"] == m)
    assert data["verification_settings"]["paths"] == 12_000 and data["verification_settings"]["dtype"] == "float64"
    assert (ROOT / "docs" / "figures" / f"{name}.png").stat().st_size > 10_000


@pytest.mark.parametrize("method, module", [("cma", "cma"), ("tpe", "optuna")])
def test_a_missing_optional_package_is_named_with_the_fix(tmp_path, capsys, monkeypatch, space, method, module):
    monkeypatch.setitem(sys.modules, module, None)  # import raises ImportError, as when not installed
    code = bench.main([*BENCH_FLAGS, "--methods", f"gradient,{method}", "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert code == 2 and f"needs the {module!r} package" in err and 'pip install -e ".[bench]"' in err
    with pytest.raises(BaselineError, match=r"optional extra: pip install -e"):
        make_search(method, space, start=space.to_theta(), settings=BaselineSettings(popsize=2, paths=1,
                                                                                     check_every=1), seed=0)
