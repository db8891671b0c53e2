"""Tuners on the same budget: the gradient tuner against random search, CMA-ES and TPE.

    # docs/tuners.md's measurement:
    python benchmarks/tuners.py --tune c,zeta,kb --iterations 20 --paths 128 --tune-horizon 5 --check-paths 500 --lr 0.25
    # cfc-tune's default settings (about 10x that budget):
    python benchmarks/tuners.py --out /tmp/tuners.json --figure /tmp/tuners.png
    # a quick look:
    python benchmarks/tuners.py --methods gradient,random --seeds 0 --verify-paths 3000 --out /tmp/t.json --figure /tmp/t.png
    # redraw the figure from the results file:
    python benchmarks/tuners.py --replot

Every method tunes the same design space (--tune, a GainSpace) from the same start, on the
same minibatch noise, with the same cost, the same check rule (tuning.checks.check_entries)
and the same selection (tuning.checks.better), within the same budget of simulated
path-steps (tuning.baselines). The budget is the gradient tuner's planned spend with the given
settings (minibatch forwards, central-difference probes, checks), unless --budget says
otherwise (then the tuner gets as many iterations as fit). Every method's final design for
every seed then runs on the same held-out noise in one population (tuning.verify.verify_population,
default: the project's held-out rule, 12,000 paths of 30 s in float64, 95 % Clopper-Pearson bound <= 1e-3).

Writes a JSON file (per method and seed: design, path-steps spent, wall time, best-checked
cost against budget, held-out report; the summary and the targets), a cost-versus-budget PNG
(median and min-max over seeds) and prints the markdown tables (also stored in the JSON).
Compilation is done before the clocks start (every shape the runs use, for every barrier onset
the tuner's margin can step to) and reported apart. The default --out and --figure are the
shipped measurement's files (benchmarks/results/tuners_example1_kb.json,
docs/figures/tuners_example1_kb.png). cma and optuna: pip install -e ".[bench]".
See docs/tuners.md for the protocol and the measured tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shlex
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))  # this checkout's cfc_torch and tuning, even beside an installed copy

import cfc_torch
from cfc_torch import ScenarioWarning
from tuning.baselines import (
    BASELINES,
    MARGINS,
    BaselineError,
    BaselineSettings,
    Evaluator,
    MethodRun,
    TunerBudget,
    make_search,
    run_baseline,
    run_tuner,
)
from tuning.cost import CostWeights, cost
from tuning.io import read_json, write_json
from tuning.settings import TunerSettings, minibatch_horizon
from tuning.params import (KB_EDGE_FRACTION, GainSpace, ParamError, barrier_base, barrier_limits, gentle_start,
                           parse_box, parse_tune)
from tuning.run import gains_payload, versions
from tuning.verify import VerificationSettings, verify_population

METHODS = ("gradient", *BASELINES)


class BenchError(ValueError):
    """Bad command-line input (exit 2)."""


# ---------------------------------------------------------------------------- set-up
@dataclasses.dataclass(frozen=True, kw_only=True)
class Setup:
    """Everything the runs share."""

    scenario: cfc_torch.Scenario
    space: GainSpace
    settings: TunerSettings
    weights: CostWeights
    verification: VerificationSettings
    baseline: BaselineSettings
    budget: int
    plan: TunerBudget
    seeds: tuple[int, ...]
    methods: tuple[str, ...]
    start_name: str


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="benchmarks/tuners.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper-example-1", choices=sorted(cfc_torch.presets.PRESETS))
    p.add_argument("--tune", default=None, help="design space, comma-separated (default: c,a,gamma,sigma,zeta)")
    p.add_argument("--start", default="gentle", choices=("gentle", "paper"),
                   help="start of every method (default gentle: every c_i = c_min + 0.1, what cfc-tune's "
                        "--start auto picks on example 1)")
    p.add_argument("--seeds", default="0,1,2", help="run seeds, comma-separated (default 0,1,2)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    g = p.add_argument_group("the gradient tuner (its planned spend is the default budget)")
    g.add_argument("--iterations", type=int, default=40)
    g.add_argument("--lr", type=float, default=None, help="the tuner's learning rate (default: TunerSettings')")
    g.add_argument("--paths", type=int, default=256, help="minibatch paths (default 256)")
    g.add_argument("--tune-horizon", type=float, default=10.0, help="minibatch horizon in s (default 10)")
    g.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="minibatch precision")
    g.add_argument("--check-paths", type=int, default=3000, help="paths of the check batch (default 3000)")
    g.add_argument("--check-every", type=int, default=5, help="check every N iterations / generations (default 5)")
    g.add_argument("--patience", type=int, default=20, help="the tuner's early stop (0: never; default 20)")
    g.add_argument("--check-tail-level", type=float, default=None,
                   help="the check rule's largest estimated violation probability, for every method "
                        "(default: TunerSettings', 1e-4)")
    g.add_argument("--frontier-checks", type=int, default=0,
                   help="the tuner's bisection checks after its loop, counted in its budget (default 0)")
    g.add_argument("--box", action="append", metavar="NAME=LO,HI",
                   help="search box of a gain minus its floor for every method, e.g. --box kb=0.1,4; repeatable")
    g.add_argument("--budget", type=int, default=None,
                   help="path-steps per method and seed (default: the tuner's planned spend)")
    b = p.add_argument_group("baselines")
    b.add_argument("--popsize", type=int, default=None, help="candidates per generation (default 4 + 3 ln dim)")
    b.add_argument("--paths-each", type=int, default=None,
                   help="minibatch paths per candidate (default: a generation costs a tuner iteration)")
    b.add_argument("--sigma0", type=float, default=1.0, help="CMA-ES's initial step in log-gain units (default 1)")
    b.add_argument("--baseline-margins", choices=MARGINS, default="fixed",
                   help="fixed: the cost as given; adaptive: failed checks tighten it as the tuner's do")
    v = p.add_argument_group("held-out verification")
    v.add_argument("--verify-paths", type=int, default=12000, help="held-out paths (default 12000)")
    v.add_argument("--verify-batch", type=int, default=1000, help="paths per simulate call (default 1000)")
    v.add_argument("--verify-seed", type=int, default=0, help="run seed whose verify-role noise is used (default 0)")
    v.add_argument("--horizon", type=float, default=None, help="horizon of checks and verification (default 30 s)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="simulate's compiled path, as cfc-tune uses it (default on)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--out", type=Path, default=HERE / "results" / "tuners_example1_kb.json")
    p.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "tuners_example1_kb.png")
    p.add_argument("--markdown", type=Path, default=None, help="also write the markdown tables here")
    p.add_argument("--replot", action="store_true", help="only draw --figure from the existing --out file")
    return p


def _ints(text: str, flag: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError as exc:
        raise BenchError(f"{flag} {text!r}: give comma-separated integers, e.g. 0,1,2") from exc
    if not vals or any(v < 0 for v in vals) or len(set(vals)) != len(vals):
        raise BenchError(f"{flag} {text!r}: give distinct integers >= 0, e.g. 0,1,2")
    return vals


def _methods(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in METHODS]
    if not names or bad or len(set(names)) != len(names):
        raise BenchError(f"--methods {text!r}: give distinct names from {','.join(METHODS)}")
    for name, module in (("cma", "cma"), ("tpe", "optuna")):
        if name in names:
            try:
                __import__(module)
            except ImportError as exc:
                raise BenchError(f"--methods {name} needs the {module!r} package: pip install -e \".[bench]\" "
                                 f"(or drop {name} from --methods)") from exc
    return names


def build(args: argparse.Namespace) -> Setup:
    """The shared set-up from the flags; raises BenchError (or a library ValueError) on bad input."""
    if args.threads < 1:
        raise BenchError(f"--threads {args.threads}: give an int >= 1")
    scenario = cfc_torch.presets.PRESETS[args.preset]()
    if args.horizon is not None:
        if not args.horizon > 0:
            raise BenchError(f"--horizon {args.horizon}: give seconds > 0")
        scenario = dataclasses.replace(scenario, t_final=args.horizon)
    tune = parse_tune(args.tune)
    start = scenario.paper_gains
    if args.start == "gentle":
        start = gentle_start(start, scenario.n)
    space = GainSpace(start=start, n=scenario.n, tune=tune, box=parse_box(args.box or []),
                      kb_base=barrier_base(scenario, start),
                      kb_limit=barrier_limits(scenario.n, scenario.dt, KB_EDGE_FRACTION), kb_horizon=scenario.t_final)
    patience = None if args.patience == 0 else args.patience
    given = {} if args.lr is None else {"lr": args.lr}
    if args.check_tail_level is not None:
        given["check_tail_level"] = args.check_tail_level
    settings = TunerSettings(iterations=args.iterations, paths=args.paths, horizon=args.tune_horizon, **given,
                             frontier_checks=args.frontier_checks,
                             dtype=args.dtype, check_paths=args.check_paths, check_every=args.check_every,
                             patience=patience, compile=args.compile)
    verification = VerificationSettings(paths=args.verify_paths, batch=min(args.verify_batch, args.verify_paths),
                                        seed=args.verify_seed, t_final=scenario.t_final, dt=scenario.dt,
                                        compile=args.compile)
    plan = TunerBudget.of(scenario, space, settings, verification)
    if args.budget is None:
        budget = plan.planned(settings.iterations)
    else:
        budget = args.budget
        fit = plan.iterations_within(budget)
        if fit < 1:
            raise BenchError(f"--budget {budget}: one tuner iteration with its checks takes {plan.planned(1)} "
                             "path-steps; raise --budget or lower --paths/--check-paths")
        settings = dataclasses.replace(settings, iterations=fit)
    baseline = BaselineSettings.matching(space, settings, popsize=args.popsize, paths=args.paths_each,
                                         sigma0=args.sigma0, margins=args.baseline_margins)
    least = 2 * plan.check + baseline.popsize * baseline.paths * round(minibatch_horizon(scenario, settings)[0]
                                                                       / scenario.dt)
    if budget < least:
        raise BenchError(f"--budget {budget}: a baseline needs {least} path-steps (the start's check, one generation "
                         "and its check); raise --budget or lower --popsize/--paths-each/--check-paths")
    return Setup(scenario=scenario, space=space, settings=settings, weights=CostWeights(), verification=verification,
                 baseline=baseline, budget=budget, plan=plan, seeds=_ints(args.seeds, "--seeds"),
                 methods=_methods(args.methods), start_name=args.start)


# ---------------------------------------------------------------------------- compilation
def margin_onsets(settings: TunerSettings, weights: CostWeights) -> list[float]:
    """Every barrier onset q0 the tuner's failed checks can step to, computed as tune does."""
    out, q0 = [weights.barrier_onset], weights.barrier_onset
    while settings.margin_step > 0:
        q0 = max(settings.margin_floor, q0 - settings.margin_step)
        if q0 in out:
            break
        out.append(q0)
    return out


def warm_up(setup: Setup) -> float:
    """Compile every (population, paths, dtype, onset) shape the runs use, on two steps; seconds."""
    if not setup.settings.compile:
        return 0.0
    sc, space, s, w, vs = setup.scenario, setup.space, setup.settings, setup.weights, setup.verification
    t0 = time.perf_counter()
    two = 2 * sc.dt
    mb_dtype = torch.float32 if s.dtype == "float32" else torch.float64
    v_dtype = torch.float64 if vs.dtype == "float64" else torch.float32
    theta = space.to_theta()
    fd = sum(sl.stop - sl.start for name, sl in space.layout() if name in s.zeroth_order)

    def run(count: int | None, paths: int, dtype: torch.dtype, q0: float | None = None, grad: bool = False):
        # q0 None: simulate's default onset, which the checks and the verification use.
        th = theta.clone().requires_grad_(grad)
        gains = space.to_gains(th if count is None else th.expand(count, -1))
        onset = {} if q0 is None else {"barrier_onset": q0}
        with torch.set_grad_enabled(grad), warnings.catch_warnings():
            warnings.simplefilter("ignore", ScenarioWarning)
            res = cfc_torch.simulate(sc, gains, t_final=two, n_paths=paths, seed=0, dtype=dtype, record_every=None,
                                     compile=True, **onset)
            if grad:
                cost(res, w if q0 is None else dataclasses.replace(w, barrier_onset=q0)).total.backward()

    if "gradient" in setup.methods:
        for q0 in margin_onsets(s, w):
            run(None, s.paths, mb_dtype, q0, grad=True)
            if fd:
                run(2 * fd, s.paths, mb_dtype, q0)
    if any(m in BASELINES for m in setup.methods):
        onsets = margin_onsets(s, w) if setup.baseline.margins == "adaptive" else [w.barrier_onset]
        for q0 in onsets:
            run(setup.baseline.popsize, setup.baseline.paths, mb_dtype, q0)
    check_batch = min(s.check_paths, vs.batch)
    for paths in {check_batch, s.check_paths % check_batch} - {0}:
        run(None, paths, v_dtype)
    designs = len(setup.seeds) * len(setup.methods) + 1
    for paths in {vs.batch, vs.paths % vs.batch} - {0}:
        run(designs, paths, v_dtype)
    return time.perf_counter() - t0


def compiled_frames() -> int:
    """Frames torch.compile has compiled in this process (0 without dynamo): a run that compiles
    inside its clock shows up as a rise, recorded next to its wall time."""
    try:
        from torch._dynamo.utils import counters
    except ImportError:
        return 0
    return int(counters["frames"]["ok"])


# ---------------------------------------------------------------------------- runs
def run_method(setup: Setup, method: str, seed: int) -> MethodRun:
    s = dataclasses.replace(setup.settings, seed=seed)
    if method == "gradient":
        return run_tuner(setup.scenario, setup.space, settings=s, weights=setup.weights,
                         verification=setup.verification, budget=setup.budget)
    ev = Evaluator(setup.scenario, setup.space, settings=s, weights=setup.weights, verification=setup.verification)
    start = setup.space.to_theta()
    search = make_search(method, setup.space, start=start, settings=setup.baseline, seed=seed)
    return run_baseline(search, ev, start=start, budget=setup.budget, settings=setup.baseline)


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else math.inf


def step_value(curve: list[list], budget: float) -> float:
    """The best passing check score after `budget` path-steps (inf before the first passing check)."""
    best = math.inf
    for spent, score in curve:
        if spent > budget:
            break
        best = math.inf if score is None else float(score)
    return best


def median_curve(curves: list[list[list]]) -> list[tuple[int, float, float, float]]:
    """[(budget, median, min, max)] over the runs' step curves, at every budget where one changes."""
    grid = sorted({int(spent) for curve in curves for spent, _ in curve})
    out = []
    for b in grid:
        vals = [step_value(c, b) for c in curves]
        out.append((b, _median(vals), min(vals), max(vals)))
    return out


def summarise(runs: list[dict[str, Any]], methods: tuple[str, ...]) -> dict[str, Any]:
    """Per method, over seeds: held-out rms_e_late (median, min, max; 'verified' median with
    an unverified design counted as inf), verified count, violations, budget spent, wall time."""
    out = {}
    for m in methods:
        rs = [r for r in runs if r["method"] == m]
        late = [r["verification"]["metrics"]["rms_e_late"] for r in rs]
        late = [math.inf if v is None else float(v) for v in late]
        ver_late = [v if r["verification"]["verified"] else math.inf for v, r in zip(late, rs, strict=True)]
        finals = [step_value(r["curve"], math.inf) for r in rs]
        out[m] = {
            "seeds": [r["seed"] for r in rs],
            "rms_e_late": late,
            "rms_e_late_median": _median(late), "rms_e_late_min": min(late), "rms_e_late_max": max(late),
            "verified_rms_e_late_median": _median(ver_late),
            "verified": sum(bool(r["verification"]["verified"]) for r in rs),
            "violations": [r["verification"]["violations"] for r in rs],
            "violations_median": _median([r["verification"]["violations"] for r in rs]),
            "paths": rs[0]["verification"]["paths"],
            "final_check_score_median": _median(finals),
            "spent_median": _median([r["spent"] for r in rs]),
            "budget": rs[0]["budget"],
            "wall_s_median": _median([r["wall_s"] for r in rs]),
            "curve": median_curve([r["curve"] for r in rs]),
        }
    return out


def targets(summary: dict[str, Any], runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The two targets of the comparison, measured: (1) the gradient tuner's median verified rms_e_late
    beats each baseline's; (2) its median cost-versus-budget curve reaches CMA-ES's median final
    best-checked cost within a third of CMA-ES's median spend (and the same per seed)."""
    out: dict[str, Any] = {}
    if "gradient" not in summary:
        return out
    g = summary["gradient"]["verified_rms_e_late_median"]
    out["beats_median"] = {m: bool(g < v["verified_rms_e_late_median"]) for m, v in summary.items() if m != "gradient"}
    if "cma" in summary:
        final = summary["cma"]["final_check_score_median"]
        reach = next((b for b, med, _, _ in summary["gradient"]["curve"] if med <= final), None)
        spent = summary["cma"]["spent_median"]
        per_seed = {}
        for r in (r for r in runs if r["method"] == "cma"):
            grad = next(x for x in runs if x["method"] == "gradient" and x["seed"] == r["seed"])
            f = step_value(r["curve"], math.inf)
            at = next((b for b, _ in grad["curve"] if step_value(grad["curve"], b) <= f), None)
            per_seed[str(r["seed"])] = {"cma_final": f, "cma_spent": r["spent"], "gradient_reaches_at": at,
                                        "fraction": None if at is None else at / r["spent"]}
        out["reach_cma"] = {"cma_final_median": final, "cma_spent_median": spent, "gradient_reaches_at": reach,
                            "fraction": None if reach is None else reach / spent,
                            "met": bool(reach is not None and reach <= spent / 3), "per_seed": per_seed}
    return out


# ---------------------------------------------------------------------------- outputs
def _f(v: float | None, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}f}"


def _mps(v: float) -> str:
    """Path-steps in millions, 3 significant digits."""
    return f"{v / 1e6:.3g}"


def markdown(data: dict[str, Any]) -> str:
    """The summary table and the per-seed table, from the JSON data alone."""
    summ, vs = data["summary"], data["verification_settings"]
    lines: list[str] = []
    head = (f"| method | verified (of {len(data['seeds'])}) | held-out rms_e_late, median | min – max | "
            f"violating / {vs['paths']:,}, median | best check score, median | budget spent, 10⁶ path-steps, "
            "median | wall s, median |")
    lines += [head, "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m, s in summ.items():
        lines.append(f"| {m} | {s['verified']} | {_f(s['rms_e_late_median'])} | {_f(s['rms_e_late_min'])} – "
                     f"{_f(s['rms_e_late_max'])} | {s['violations_median']:g} | {_f(s['final_check_score_median'], 4)} "
                     f"| {_mps(s['spent_median'])} | {s['wall_s_median']:.0f} |")
    ref = data["reference"]["start"]
    lines.append(f"| start ({data['space']['start_name']}, reference) | {int(ref['verified'])} of 1 | "
                 f"{_f(ref['metrics']['rms_e_late'])} | | {ref['violations']} | | | |")
    head = ("| method | seed | held-out rms_e_late | violating | verified | best check score | selected | "
            "checks | spent, 10⁶ path-steps | wall s |")
    lines += ["", head, "|---|---:|---:|---:|---|---:|---|---:|---:|---:|"]
    for r in data["runs"]:
        rep = r["verification"]
        lines.append(f"| {r['method']} | {r['seed']} | {_f(rep['metrics']['rms_e_late'])} | {rep['violations']} | "
                     f"{'yes' if rep['verified'] else 'no'} | {_f(step_value(r['curve'], math.inf), 4)} | "
                     f"{r['source']} | {len(r['curve'])} | {_mps(r['spent'])} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def plot(data: dict[str, Any], path: Path) -> None:
    """Best passing check score against path-steps spent: median over seeds, min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    styles = [("-", 2.6), ("--", 2.0), ("-.", 1.6), (":", 1.4)]  # equal curves stay visible on top of each other
    for k, (m, s) in enumerate(data["summary"].items()):
        pts = [(b / 1e6, med, lo, hi) for b, med, lo, hi in s["curve"]]
        xs = [p[0] for p in pts]
        med = [p[1] if math.isfinite(p[1]) else math.nan for p in pts]
        lo = [p[2] if math.isfinite(p[2]) else math.nan for p in pts]
        hi = [p[3] if math.isfinite(p[3]) else math.nan for p in pts]
        style, width = styles[k % len(styles)]
        (line,) = ax.step(xs, med, where="post", label=f"{m} (median)", linestyle=style, linewidth=width)
        ax.fill_between(xs, lo, hi, step="post", alpha=0.2, color=line.get_color(), linewidth=0)
    ax.set_xlabel("budget spent (10⁶ simulated path-steps)")
    ax.set_ylabel("best passing check score\n(tracking + effort, lower is better)")
    ax.set_title(f"{data['scenario']}: {len(data['seeds'])} seeds, band = min–max over seeds", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_json(run: MethodRun, space: GainSpace) -> dict[str, Any]:
    return {"method": run.method, "seed": run.seed, "design": gains_payload(run.gains), "theta": run.theta,
            "design_entries": space.describe(run.theta), "passed_check": run.passed_check, "source": run.source,
            "spent": run.spent, "budget": run.budget, "wall_s": run.wall_s,
            "curve": [[int(b), s] for b, s in run.curve], "checks": run.checks,
            "generations": run.generations, "evaluations": run.evaluations}


def benchmark(setup: Setup, *, log=print) -> dict[str, Any]:
    """Warm up, run every method on every seed, verify every design on the same held-out noise."""
    t_all = time.perf_counter()
    compile_s = warm_up(setup)
    log(f"compiled in {compile_s:.0f} s")
    runs, compiles = [], []
    for seed in setup.seeds:
        for method in setup.methods:
            before = compiled_frames()
            run = run_method(setup, method, seed)
            compiles.append(compiled_frames() - before)
            log(f"seed {seed} {method}: {run.spent / 1e6:.1f} of {setup.budget / 1e6:.1f} M path-steps, "
                f"{run.wall_s:.0f} s, {run.source}, best check score {step_value(run.curve, math.inf):.4g}"
                + (f" ({compiles[-1]} frames compiled inside the clock)" if compiles[-1] else ""))
            runs.append(run)
    designs = [r.gains for r in runs] + [setup.space.start]
    t_v = time.perf_counter()
    before = compiled_frames()
    reports = verify_population(setup.scenario, designs, setup.verification)
    verify_s = time.perf_counter() - t_v
    log(f"verified {len(designs)} designs on {setup.verification.paths} held-out paths in {verify_s:.0f} s")
    rows = []
    for run, rep, n in zip(runs, reports[:-1], compiles, strict=True):
        rows.append({**run_json(run, setup.space), "compiled_frames": n, "verification": rep.to_dict()})
    s = setup.settings
    data: dict[str, Any] = {
        "scenario": setup.scenario.name,
        "seeds": list(setup.seeds),
        "methods": list(setup.methods),
        "space": {"tune": list(setup.space.tune), "labels": setup.space.labels(), "dim": setup.space.dim,
                  "box": {k: list(v) for k, v in setup.space.box.items()}, "c_min": setup.space.c_min,
                  "start_name": setup.start_name, "start": gains_payload(setup.space.start)},
        "budget": {"path_steps": setup.budget, "tuner_planned": setup.plan.planned(s.iterations),
                   "tuner_iteration": setup.plan.iteration, "tuner_minibatch": setup.plan.minibatch,
                   "tuner_probes": setup.plan.probes, "check": setup.plan.check,
                   "baseline_generation": setup.baseline.popsize * setup.baseline.paths
                   * round(minibatch_horizon(setup.scenario, s)[0] / setup.scenario.dt)},
        "tuner_settings": s.to_dict(),
        "baseline_settings": dataclasses.asdict(setup.baseline),
        "weights": setup.weights.to_dict(),
        "verification_settings": dataclasses.asdict(setup.verification),
        "runs": rows,
        "reference": {"start": reports[-1].to_dict()},
        "compile_s": compile_s,
        "verify_s": verify_s,
        "verify_compiled_frames": compiled_frames() - before,
    }
    data["summary"] = summarise(rows, setup.methods)
    data["targets"] = targets(data["summary"], rows)
    data["wall_s"] = time.perf_counter() - t_all
    data["table"] = markdown(data)
    return data


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    if args.replot:
        if not args.out.is_file():
            print(f"error: --replot: {args.out} does not exist; run the benchmark first", file=sys.stderr)
            return 2
        plot(read_json(args.out), args.figure)
        print(f"wrote {args.figure}")
        return 0
    try:
        setup = build(args)
        for path in (args.out, args.figure, args.markdown):
            if path is not None and path.exists() and path.is_dir():
                raise BenchError(f"{path} is a folder; give a file path")
    except (BenchError, BaselineError, ParamError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    if setup.settings.compile:
        from torch import _dynamo  # more shapes than dynamo's default 8 specialisations (as cfc-tune does)

        for name in ("recompile_limit", "cache_size_limit"):
            if hasattr(_dynamo.config, name):
                setattr(_dynamo.config, name, max(64, getattr(_dynamo.config, name)))
    if "tpe" in setup.methods:
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    s = setup.settings
    log(f"{setup.scenario.name}: tuning {','.join(setup.space.tune)} ({setup.space.dim} entries) from the "
        f"{setup.start_name} start; budget {setup.budget:,} path-steps per method and seed (tuner: {s.iterations} "
        f"iterations x {s.paths} paths of {minibatch_horizon(setup.scenario, s)[0]:g} s, checks {s.check_paths} "
        f"paths of {setup.scenario.t_final:g} s every {s.check_every}; baselines: {setup.baseline.popsize} x "
        f"{setup.baseline.paths} paths per generation); seeds {list(setup.seeds)}; held-out "
        f"{setup.verification.paths} paths")
    data = benchmark(setup, log=log)
    data["command"] = shlex.join(["python", "benchmarks/tuners.py", *argv])
    data["argv"] = argv
    data["versions"] = versions()
    write_json(args.out, data)
    plot(read_json(args.out), args.figure)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(data["table"] + "\n", encoding="utf-8")
    print(data["table"])
    print()
    for m, ok in data["targets"].get("beats_median", {}).items():
        print(f"target: gradient's median verified rms_e_late beats {m}'s: {'yes' if ok else 'no'}")
    reach = data["targets"].get("reach_cma")
    if reach:
        frac = "never" if reach["fraction"] is None else f"at {reach['fraction']:.2f} of CMA-ES's spend"
        print(f"target: gradient reaches CMA-ES's final check score within 1/3 of its budget: "
              f"{'yes' if reach['met'] else 'no'} ({frac})")
    print(f"wrote {args.out}, {args.figure}; wall {data['wall_s']:.0f} s (compile {data['compile_s']:.0f} s, "
          f"verification {data['verify_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
