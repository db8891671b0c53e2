"""Gradient-free tuners on the gradient tuner's budget: one evaluation layer, three searches.

Every method sees the same design space (a GainSpace), the same minibatch noise (seeds of the
"tune" role, generation g on `seed_for(seed, "tune", g)` like the tuner's iteration g), the same
cost (tuning.cost.cost), the same check rule (tuning.checks.check_entries on the run's check
batch) and the same selection (tuning.checks.better). What differs is how candidates are
proposed:

- random search: log-uniform draws in the box (GainSpace.sample);
- CMA-ES (the `cma` package, ask/tell) in y = log(gain - floor) per tuned entry, bounded to
  [log lo, log hi]: the coordinates GainSpace.sample draws in, started at the start gains;
- TPE (Optuna), uniform in the same y box, told the minibatch violation fraction as a
  constraint (feasible when 0), with the start as its first trial.

Budget: simulated path-steps, candidates x paths x steps summed over every simulate call
(minibatches, finite-difference probes, checks). The gradient tuner's backward passes are not
counted (they replay the forward it already paid for), so at equal path-steps it gets more wall
time; wall time is reported next to the path-steps for that reason.

A baseline run (`run_baseline`): check the start (as the tuner does), then generations of
`popsize` candidates on `paths` minibatch paths each; every `check_every` generations, and after
the last one, the candidate with the lowest minibatch cost not yet checked goes through the check;
a generation is only started while the budget still holds it and the check after it; what is left
buys checks of the next-best unchecked candidates. The result is the best checked candidate by
`better` (passing first, then the lower performance score). With margins="adaptive" a failed
check also tightens the minibatch cost by the tuner's own rule (BaselineSettings), so that the
baselines get the same feedback from the checks as the tuner; with "fixed" they optimise the
cost as given.

`cma` and `optuna` are optional (`pip install -e ".[bench]"`); only CMAES and TPE import them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import torch

import cfc_torch
from cfc_torch import Gains, Scenario

from .cost import CostWeights, cost
from .checks import CheckEntry, better, check_entries
from .optimise import TuneResult, tune
from .settings import TunerSettings, minibatch_horizon
from .params import GainSpace
from .records import MethodCheck, Source
from .seeds import seed_for
from .verify import VerificationSettings, check_feasible

__all__ = [
    "BASELINES",
    "CMAES",
    "MARGINS",
    "TPE",
    "BaselineError",
    "BaselineSettings",
    "Evaluator",
    "MethodRun",
    "RandomSearch",
    "TunerBudget",
    "check_steps",
    "log_excess",
    "log_excess_box",
    "make_search",
    "run_baseline",
    "run_tuner",
    "theta_from_log_excess",
]

BASELINES = ("random", "cma", "tpe")
MARGINS = ("fixed", "adaptive")


class BaselineError(ValueError):
    """Bad baseline settings or budget, or a missing optional package."""


# ---------------------------------------------------------------------------- coordinates
def _box(space: GainSpace) -> tuple[torch.Tensor, torch.Tensor]:
    """(lo, hi) of gain - floor per θ entry, each (dim,) float64 (GainSpace.limits by layout,
    so the kb scales keep the sampled loop's per-channel cap)."""
    lo, hi = [], []
    for name, _ in space.layout():
        g_lo, g_hi = space.limits(name)
        lo.append(g_lo - space.floor(name))
        hi.append(g_hi - space.floor(name))
    return torch.cat(lo), torch.cat(hi)


def log_excess_box(space: GainSpace) -> tuple[torch.Tensor, torch.Tensor]:
    """(log lo, log hi) per θ entry, each of shape (dim,) float64: the box of y = log(gain - floor)."""
    lo, hi = _box(space)
    return torch.log(lo), torch.log(hi)


def log_excess(space: GainSpace, theta: torch.Tensor) -> torch.Tensor:
    """y = log(gain - floor) of θ, shape (dim,) or (P, dim): the map of tuning.params,
    log(g - f) = logaddexp(θ, log lo) - softplus(θ - log hi)."""
    lo, hi = log_excess_box(space)
    theta = theta.to(torch.float64)
    return torch.logaddexp(theta, lo.expand_as(theta)) - torch.nn.functional.softplus(theta - hi)


def theta_from_log_excess(space: GainSpace, y: torch.Tensor) -> torch.Tensor:
    """θ of y = log(gain - floor), shape (dim,) or (P, dim); y is first clamped to the open box
    (1e-6 of its width inside each end, as GainSpace.sample), so every θ is finite.
    Inverse of tuning.params: θ = log(hi (d - lo) / (hi - d)), d = e^y."""
    lo, hi = _box(space)
    log_lo, log_hi = torch.log(lo), torch.log(hi)
    width = log_hi - log_lo
    y = torch.minimum(torch.maximum(y.to(torch.float64), log_lo + 1e-6 * width), log_hi - 1e-6 * width)
    d = torch.exp(y)
    return torch.log(hi * (d - lo) / (hi - d))


# ---------------------------------------------------------------------------- budget of the tuner
@dataclass(frozen=True, kw_only=True)
class TunerBudget:
    """Path-steps the gradient tuner (tuning.optimise.tune) simulates, by kind.

    Attributes:
        minibatch: one iteration's minibatch forward (paths x minibatch steps); its adjoint
            backward is not counted.
        probes: one iteration's central-difference probes (2 x entries in zeroth_order x paths x steps).
        check: one candidate on the check batch (check_paths x check steps), at its nominal
            size: the float64 re-runs of screened paths (VerificationSettings.precision
            "screened") are not counted, as the float32 pass stands for the check.
        check_every: the tuner's check period (0: only the start and the last iterate).
        frontier: the frontier-bisection checks after the loop (settings.frontier_checks; the
            tuner skips them when there is no bracket, and then spends less).
    """

    minibatch: int
    probes: int
    check: int
    check_every: int
    frontier: int = 0

    @classmethod
    def of(cls, scenario: Scenario, space: GainSpace, settings: TunerSettings,
           verification: VerificationSettings) -> TunerBudget:
        horizon, dt = minibatch_horizon(scenario, settings)
        steps = round(horizon / dt)
        fd = sum(sl.stop - sl.start for name, sl in space.layout() if name in settings.zeroth_order)
        return cls(minibatch=settings.paths * steps, probes=2 * fd * settings.paths * steps,
                   check=settings.check_paths * check_steps(scenario, verification), check_every=settings.check_every,
                   frontier=settings.frontier_checks)

    @property
    def iteration(self) -> int:
        return self.minibatch + self.probes

    def checks(self, iterations: int) -> int:
        """Checks of iterates in `iterations` iterations (the start's not included): every
        check_every-th iterate and the last one."""
        if iterations <= 0:
            return 0
        return math.ceil(iterations / self.check_every) if self.check_every else 1

    def planned(self, iterations: int) -> int:
        """Path-steps of a run of `iterations` iterations without early stop, start check and
        frontier checks included."""
        return self.check + iterations * self.iteration + (self.checks(iterations) + self.frontier) * self.check

    def iterations_within(self, budget: int) -> int:
        """The most iterations whose planned path-steps fit in `budget` (0 if not even one)."""
        n = 0
        while self.planned(n + 1) <= budget:
            n += 1
        return n

    def curve(self, result: TuneResult, weights: CostWeights) -> tuple[int, list[tuple[int, float | None]]]:
        """(path-steps spent, [(path-steps so far, best passing check score or None)] after each
        check), read off the tuner's history: the start's check first, then every record that
        carries a check, then the frontier checks, ranked with `better` as the tuner ranks them."""
        best = result.state.start_check
        spent = self.check
        points = [(spent, _score(best))]
        records = [(self.iteration, r) for r in result.history] + [(0, r) for r in result.frontier]  # no minibatch
        for minibatch, record in records:
            spent += minibatch
            if record.check is not None:
                spent += self.check
                if better(record.check, best):
                    best = record.check
                points.append((spent, _score(best)))
        return spent, points


def check_steps(scenario: Scenario, verification: VerificationSettings) -> int:
    """Steps of one check path (the verification horizon and step)."""
    t_final = scenario.t_final if verification.t_final is None else verification.t_final
    dt = scenario.dt if verification.dt is None else verification.dt
    return round(t_final / dt)


def _score(entry: CheckEntry | None) -> float | None:
    return float(entry.score) if entry is not None and entry.passed else None


@dataclass(frozen=True, kw_only=True)
class Checked:
    """A baseline's checked candidate: its check entry, θ (dim,) and where in the run it was.

    Attributes:
        entry: the check under the tuner's pass rule.
        theta: the candidate, (dim,) float64.
        source: "start" or "candidate k" (k-th proposal of the run, from 1).
        spent: path-steps simulated up to and including this check.
        barrier_onset, penalty_scale: the minibatch cost's q0 and weight factor at the check.
        minibatch_cost: the candidate's minibatch cost (None for the start).
    """

    entry: CheckEntry
    theta: torch.Tensor
    source: str
    spent: int
    barrier_onset: float
    penalty_scale: float
    minibatch_cost: float | None = None

    def record(self) -> MethodCheck:
        """Its row in MethodRun.checks: the entry, then where it was (θ left out)."""
        return MethodCheck(check=self.entry, source=self.source, spent=self.spent, barrier_onset=self.barrier_onset,
                           penalty_scale=self.penalty_scale, minibatch_cost=self.minibatch_cost)


# ---------------------------------------------------------------------------- evaluation layer
@dataclass(frozen=True, kw_only=True)
class BaselineSettings:
    """How a gradient-free baseline spends its budget.

    Attributes:
        popsize: candidates per generation, simulated as one population on common noise.
        paths: minibatch paths per candidate.
        check_every: check one candidate every this many generations (0: after the last only).
        sigma0: CMA-ES's initial step in y = log(gain - floor) (1.0: a factor e per standard
            deviation).
        margins: "fixed" (the cost's weights as given) or "adaptive": every failed check
            tightens the cost as the tuner's does (TunerSettings.margin_step, margin_floor,
            penalty_growth, penalty_cap: the barrier onset q0 down a step, the barrier and peak
            weights up a factor) and drops the unchecked candidates, ranked under the laxer cost.
    """

    popsize: int
    paths: int
    check_every: int
    sigma0: float = 1.0
    margins: str = "fixed"

    def __post_init__(self) -> None:
        for name, least in (("popsize", 1), ("paths", 1), ("check_every", 0)):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= least):
                raise BaselineError(f"BaselineSettings.{name} = {v!r}; give an int >= {least}")
        if not (isinstance(self.sigma0, (int, float)) and math.isfinite(self.sigma0) and self.sigma0 > 0):
            raise BaselineError(f"BaselineSettings.sigma0 = {self.sigma0!r}; give a step > 0 in log-gain units, e.g. 1")
        if self.margins not in MARGINS:
            raise BaselineError(f"BaselineSettings.margins = {self.margins!r}; choose one of {', '.join(MARGINS)}")

    @classmethod
    def matching(cls, space: GainSpace, settings: TunerSettings, *, popsize: int | None = None,
                 paths: int | None = None, sigma0: float = 1.0, margins: str = "fixed") -> BaselineSettings:
        """Generations that cost what a tuner iteration costs: popsize (default CMA-ES's
        4 + floor(3 ln dim)) x paths = the tuner's minibatch and probe paths, rounded; the
        tuner's check period."""
        fd = sum(sl.stop - sl.start for name, sl in space.layout() if name in settings.zeroth_order)
        pop = popsize if popsize is not None else 4 + int(3 * math.log(max(space.dim, 1)))
        per_iteration = settings.paths * (1 + 2 * fd)
        return cls(popsize=pop, paths=paths if paths is not None else max(1, round(per_iteration / pop)),
                   check_every=settings.check_every, sigma0=sigma0, margins=margins)


class Evaluator:
    """Minibatch costs and checks of θ populations, with every simulated path-step counted and
    the best checked candidate kept by `better`.

    Attributes:
        spent: path-steps simulated so far.
        best: the best checked candidate so far, or None.
        curve: (spent, best passing score or None) after every check.
        checks: every checked candidate, in order.
        onset, scale: the minibatch cost's barrier onset q0 and the factor on its barrier and
            peak weights (the given weights' q0 and 1 until `tighten`).
    """

    def __init__(self, scenario: Scenario, space: GainSpace, *, settings: TunerSettings,
                 weights: CostWeights, verification: VerificationSettings) -> None:
        self.scenario, self.space, self.settings, self.weights = scenario, space, settings, weights
        self.verification = verification
        self.horizon, self.dt = minibatch_horizon(scenario, settings)
        self.steps = round(self.horizon / self.dt)
        self.check_cost = settings.check_paths * check_steps(scenario, verification)
        v_horizon = scenario.t_final if verification.t_final is None else verification.t_final
        check_feasible(scenario, max(self.horizon, v_horizon), settings.allow_infeasible)
        self.dtype = torch.float32 if settings.dtype == "float32" else torch.float64
        self.spent = 0
        self.best: Checked | None = None
        self.curve: list[tuple[int, float | None]] = []
        self.checks: list[Checked] = []
        self.onset, self.scale = weights.barrier_onset, 1.0

    @property
    def minibatch_weights(self) -> CostWeights:
        """The weights of the minibatch cost at this point of the run (checks use the given ones)."""
        w = self.weights
        return replace(w, barrier_onset=self.onset, barrier=w.barrier * self.scale, peak=w.peak * self.scale)

    def tighten(self) -> None:
        """After a failed check, the tuner's rule: q0 down by margin_step (not below margin_floor),
        the barrier and peak weights times penalty_growth (up to penalty_cap)."""
        s = self.settings
        self.onset = max(s.margin_floor, self.onset - s.margin_step)
        self.scale = min(s.penalty_cap, self.scale * s.penalty_growth)

    def minibatch_cost(self, count: int, paths: int) -> int:
        return count * paths * self.steps

    def minibatch(self, theta: torch.Tensor, *, generation: int, paths: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Cost and minibatch violation fraction of θ (P, dim), each (P,) float64, on the noise of
        generation `generation` (every candidate on the same paths: common random numbers)."""
        index = generation if self.settings.noise == "fresh" else 0
        with torch.no_grad():
            res = cfc_torch.simulate(self.scenario, self.space.to_gains(theta), t_final=self.horizon, dt=self.dt,
                                     n_paths=paths, seed=seed_for(self.settings.seed, "tune", index),
                                     dtype=self.dtype, record_every=None, barrier_onset=self.onset,
                                     compile=self.settings.compile)
            cv = cost(res, self.minibatch_weights)
        self.spent += self.minibatch_cost(theta.shape[0], paths)
        return cv.total.detach().to(torch.float64), cv.violation_fraction.to(torch.float64)

    def check(self, theta: torch.Tensor, *, source: str, minibatch_cost: float | None = None) -> Checked:
        """One candidate θ (dim,) on the check batch (tuning.checks.check_entries); kept if `better`."""
        entry = check_entries(self.scenario, [self.space.to_gains(theta)], settings=self.settings,
                              weights=self.weights, verification=self.verification)[0]
        self.spent += self.check_cost
        checked = Checked(entry=entry, theta=theta.detach().clone(), source=source, spent=self.spent,
                          barrier_onset=self.onset, penalty_scale=self.scale, minibatch_cost=minibatch_cost)
        self.checks.append(checked)
        if better(entry, None if self.best is None else self.best.entry):
            self.best = checked
        self.curve.append((self.spent, _score(self.best.entry)))
        return checked


# ---------------------------------------------------------------------------- searches
class Search(Protocol):
    """An ask/tell search over θ."""

    name: str

    def ask(self, count: int) -> torch.Tensor:  # (count, dim) θ
        ...

    def tell(self, theta: torch.Tensor, cost: torch.Tensor, violation: torch.Tensor) -> None:
        ...


class RandomSearch:
    """Log-uniform draws in the box (GainSpace.sample); learns nothing."""

    name = "random"

    def __init__(self, space: GainSpace, *, seed: int) -> None:
        self.space = space
        self.generator = torch.Generator().manual_seed(seed)

    def ask(self, count: int) -> torch.Tensor:
        return self.space.sample(count, self.generator)

    def tell(self, theta: torch.Tensor, cost: torch.Tensor, violation: torch.Tensor) -> None:
        pass


def _optional(module: str) -> Any:
    try:
        return __import__(module)
    except ImportError as exc:
        raise BaselineError(f"the {module!r} package is not installed; it is an optional extra: "
                            f"pip install -e \".[bench]\" (or pip install {module})") from exc


class CMAES:
    """CMA-ES (`cma.CMAEvolutionStrategy`, ask/tell) in y = log(gain - floor), bounded to the box,
    from the start θ with step sigma0; minimises the minibatch cost."""

    name = "cma"

    def __init__(self, space: GainSpace, *, start: torch.Tensor, sigma0: float, popsize: int, seed: int) -> None:
        cma = _optional("cma")
        self.space, self.popsize = space, popsize
        lo, hi = log_excess_box(space)
        opts = {"bounds": [lo.tolist(), hi.tolist()], "popsize": popsize, "seed": seed % (2**31 - 1) or 1,
                "verbose": -9}
        self.es = cma.CMAEvolutionStrategy(log_excess(space, start).tolist(), sigma0, opts)
        self._asked: list | None = None

    def ask(self, count: int) -> torch.Tensor:
        if count != self.popsize:
            raise BaselineError(f"CMAES.ask({count}): this run's population is {self.popsize}")
        self._asked = self.es.ask()
        return theta_from_log_excess(self.space, torch.tensor([list(x) for x in self._asked], dtype=torch.float64))

    def tell(self, theta: torch.Tensor, cost: torch.Tensor, violation: torch.Tensor) -> None:
        self.es.tell(self._asked, [float(c) for c in cost])
        self._asked = None


class TPE:
    """Optuna's TPE sampler (ask/tell), uniform in the y = log(gain - floor) box per entry, with
    the minibatch violation fraction as its constraint (a trial is feasible when it is 0) and the
    start enqueued as the first trial; minimises the minibatch cost."""

    name = "tpe"

    def __init__(self, space: GainSpace, *, start: torch.Tensor, seed: int) -> None:
        optuna = _optional("optuna")
        self.space, self.labels = space, space.labels()
        lo, hi = log_excess_box(space)
        self.dists = {k: optuna.distributions.FloatDistribution(float(a), float(b))
                      for k, a, b in zip(self.labels, lo, hi, strict=True)}
        # Optuna >= 5 takes constraints on the trial (Trial.set_constraint); older ones through
        # the sampler's constraints_func (deprecated in 5).
        self._set_constraint = hasattr(optuna.trial.Trial, "set_constraint")
        kw = {} if self._set_constraint else {"constraints_func": lambda t: (t.user_attrs["violation"],)}
        sampler = optuna.samplers.TPESampler(seed=seed % 2**32, **kw)
        self.study = optuna.create_study(direction="minimize", sampler=sampler)
        y0 = log_excess(space, start)
        self.study.enqueue_trial({k: float(v) for k, v in zip(self.labels, y0, strict=True)})
        self._trials: list = []

    def ask(self, count: int) -> torch.Tensor:
        self._trials = [self.study.ask(self.dists) for _ in range(count)]
        y = torch.tensor([[t.params[k] for k in self.labels] for t in self._trials], dtype=torch.float64)
        return theta_from_log_excess(self.space, y)

    def tell(self, theta: torch.Tensor, cost: torch.Tensor, violation: torch.Tensor) -> None:
        for trial, c, v in zip(self._trials, cost.tolist(), violation.tolist(), strict=True):
            if self._set_constraint:
                trial.set_constraint("violation", float(v))
            else:
                trial.set_user_attr("violation", float(v))
            self.study.tell(trial, float(c))
        self._trials = []


# ---------------------------------------------------------------------------- runs
@dataclass
class MethodRun:
    """One method's run on one seed.

    Attributes:
        method, seed: which.
        gains, theta: the selected design (the best checked candidate by `better`), θ of shape (dim,).
        passed_check, source: whether it passed its check; where it came from.
        spent, budget: path-steps simulated (exactly), and the budget the run was given.
        wall_s: wall time of the run (compilation excluded when the caller warmed up).
        curve: (path-steps so far, best passing check score or None) after every check.
        checks: one MethodCheck per check, in order (θ left out).
        generations: tuner iterations, or baseline generations.
        evaluations: candidates simulated on minibatches (probes not included).
    """

    method: str
    seed: int
    gains: Gains
    theta: torch.Tensor
    passed_check: bool
    source: str
    spent: int
    budget: int
    wall_s: float
    curve: list[tuple[int, float | None]]
    checks: list[MethodCheck] = field(default_factory=list)
    generations: int = 0
    evaluations: int = 0


def run_baseline(search: Search, evaluator: Evaluator, *, start: torch.Tensor, budget: int,
                 settings: BaselineSettings) -> MethodRun:
    """Run a search on the evaluator within `budget` path-steps (see the module docstring).

    Args:
        search: RandomSearch, CMAES, TPE (or any ask/tell search over θ).
        evaluator: a fresh Evaluator (its spend starts at 0).
        start: θ (dim,) of the start, checked first.
        budget: path-steps; must hold the start's check, one generation and its check.
    """
    ev, s = evaluator, settings
    if ev.spent:
        raise BaselineError("run_baseline needs a fresh Evaluator (its spend is not 0)")
    gen_cost = ev.minibatch_cost(s.popsize, s.paths)
    least = 2 * ev.check_cost + gen_cost
    if budget < least:
        raise BaselineError(f"budget = {budget} path-steps holds no generation: the start's check, one generation "
                            f"and one check take {least}; raise the budget or lower popsize/paths/check_paths")
    t0 = time.perf_counter()
    ev.check(start, source="start")
    pool: list[tuple[float, int, torch.Tensor]] = []  # (minibatch cost, candidate index, θ), unchecked
    generation = count = 0

    def check_next() -> None:
        pool.sort(key=lambda item: (item[0], item[1]))
        cost_, index, theta = pool.pop(0)
        checked = ev.check(theta, source=f"candidate {index + 1}", minibatch_cost=cost_)
        if s.margins == "adaptive" and not checked.entry.passed:
            ev.tighten()
            pool.clear()

    while ev.spent + gen_cost + ev.check_cost <= budget:
        theta = search.ask(s.popsize)
        costs, viol = ev.minibatch(theta, generation=generation, paths=s.paths)
        search.tell(theta, costs, viol)
        for j in range(theta.shape[0]):
            pool.append((float(costs[j]), count + j, theta[j].clone()))
        count += theta.shape[0]
        generation += 1
        if s.check_every and generation % s.check_every == 0:
            check_next()
    if generation and (not s.check_every or generation % s.check_every):
        check_next()
    while pool and ev.spent + ev.check_cost <= budget:
        check_next()
    best = ev.best
    return MethodRun(method=search.name, seed=ev.settings.seed, gains=ev.space.to_gains(best.theta),
                     theta=best.theta, passed_check=best.entry.passed, source=best.source, spent=ev.spent,
                     budget=budget, wall_s=time.perf_counter() - t0, curve=list(ev.curve),
                     checks=[c.record() for c in ev.checks], generations=generation, evaluations=count)


def run_tuner(scenario: Scenario, space: GainSpace, *, settings: TunerSettings, weights: CostWeights,
              verification: VerificationSettings, budget: int | None = None) -> MethodRun:
    """The gradient tuner (tuning.optimise.tune, as is) as a MethodRun; its path-steps are read
    off its history (TunerBudget.curve). With a budget, settings.iterations must fit in it
    (TunerBudget.planned); without, the budget is the planned spend."""
    plan = TunerBudget.of(scenario, space, settings, verification)
    planned = plan.planned(settings.iterations)
    if budget is not None and planned > budget:
        raise BaselineError(f"the tuner's {settings.iterations} iterations plan {planned} path-steps, more than the "
                            f"budget {budget}; use TunerBudget.iterations_within(budget) = "
                            f"{plan.iterations_within(budget)} iterations")
    t0 = time.perf_counter()
    result = tune(scenario, space, settings=settings, weights=weights, verification=verification)
    wall = time.perf_counter() - t0
    spent, curve = plan.curve(result, weights)
    state = result.state
    theta = state.best.theta if state.best is not None else state.theta
    checks = [MethodCheck(check=state.start_check, source="start")] + [
        MethodCheck(check=r.check, source=str(Source.of_iteration(r.iteration)))
        for r in result.history if r.check is not None] + [
        MethodCheck(check=r.check, source=str(r.source)) for r in result.frontier]
    return MethodRun(method="gradient", seed=settings.seed, gains=result.gains, theta=theta.detach().clone(),
                     passed_check=result.passed_check, source=str(result.source), spent=spent,
                     budget=planned if budget is None else budget, wall_s=wall, curve=curve, checks=checks,
                     generations=state.iteration, evaluations=state.iteration)


def make_search(method: str, space: GainSpace, *, start: torch.Tensor, settings: BaselineSettings,
                seed: int) -> Search:
    """The search named `method` ("random", "cma", "tpe"), its randomness from the run seed
    (seed_for(seed, "tune", 99_999), the draw seed of tuning.random_search)."""
    draw = seed_for(seed, "tune", 99_999)
    if method == "random":
        return RandomSearch(space, seed=draw)
    if method == "cma":
        return CMAES(space, start=start, sigma0=settings.sigma0, popsize=settings.popsize, seed=draw)
    if method == "tpe":
        return TPE(space, start=start, seed=draw)
    raise BaselineError(f"method = {method!r}; choose from {', '.join(BASELINES)}")
