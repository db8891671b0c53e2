"""The tuning loop: torch.optim on Monte Carlo minibatches, with in-loop verification checks.

One iteration: θ -> gains (tuning.params) -> simulate a minibatch of paths (one seed, so every
path of the minibatch and every finite-difference probe shares its noise: common random
numbers) -> cost (tuning.cost) -> backward, with the entries of gains whose autodiff gradient
is biased (ζ: the filter's sign() switching) replaced by central differences on the same
noise -> clip the gradient entry-wise -> optimiser step with the scheduled learning rate.
Failed checks widen the cost's safety margin (TunerSettings.margin_step, penalty_growth) and,
once some iterate has passed, send θ back to the best passing one with a smaller step
(TunerSettings.backtrack).
Every ``check_every`` iterations the current gains run on the
*check* batch (full horizon, seeds of the "check" role, the same batch every time so checks
compare candidates on common noise); a candidate passes when no check path violates and the
extrapolated tail probability of its worst ratios is small (check_tail_level), and the
passing candidate with the lowest performance cost (tracking + effort, tuning.cost.performance)
is kept as the best. The start is checked first: from a start that passes, the best can only
improve on it.

The loop state (θ, optimiser state, iteration, history, best, early-stopping counters) is a
plain dict saved after every iteration (tuning.io.save_checkpoint, atomic); `tune(...,
resume=state)` continues it and gives the same result as an uninterrupted run, because every
random number is derived from the seed and the iteration index, and the learning rate is a
function of the iteration.

`select_and_verify` then makes the one claim on held-out noise (tuning.verify).
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch

import cfc_torch
from cfc_torch import Gains, Scenario, ScenarioWarning

from .cost import CostWeights, cost
from .params import GAIN_NAMES, GainSpace
from .seeds import seed_for
from .verify import VerificationReport, VerificationSettings, check_feasible, relook, verify, verify_population

__all__ = [
    "FinalOutcome",
    "TuneResult",
    "TunerSettings",
    "TuningInterrupted",
    "better",
    "check_candidates",
    "check_entries",
    "check_entry",
    "choose_start",
    "learning_rate",
    "report_score",
    "select_and_verify",
    "tune",
]

_OPTIMISERS = ("adam", "sgd")
_SCHEDULES = ("constant", "cosine")
_NOISE = ("fresh", "fixed")


@dataclass(frozen=True, kw_only=True)
class TunerSettings:
    """Settings of the tuning loop.

    Attributes:
        iterations: optimiser steps.
        paths: Monte Carlo paths per minibatch.
        horizon, dt: of the minibatch simulations (default 10 s, capped at the scenario's
            horizon; None: the scenario's). Shorter horizons are much cheaper, but violations
            can start late (SPEC §7): the checks and the final verification always use the
            verification horizon (30 s for the presets).
        dtype: "float32" (default for minibatches; the cost's gradient agrees with float64 to
            ~1e-4, at half the memory) or "float64". It was chosen when float32 gradients ran
            ~1.5x faster; with the C++ wrapper and the store-all adjoint they no longer do on
            the 2-core CPU (256 paths x 30 s: 20.4 s in float32, 18.9 s in float64,
            benchmarks/bench.py). The default is kept so that the shipped results reproduce.
        optimizer: "adam" (default) or "sgd" (with momentum 0.9).
        lr, lr_schedule, lr_final, warmup: learning rate in θ units (log-gain: 0.1 changes a
            gain by ~10% per step); "cosine" decays from lr to lr·lr_final over the iterations
            after a linear warm-up of ``warmup`` iterations; "constant" keeps lr.
        grad_clip: clip every entry of the gradient to ±grad_clip (None: no clipping). Entry-wise,
            not by the 2-norm: on example 2 single entries spiked to 1e12 on paths that cross a
            barrier, and norm clipping then shrank every other entry's step to nothing.
        noise: "fresh" (a new minibatch seed every iteration) or "fixed" (the same paths every
            iteration: a deterministic sample-average problem).
        grad_checkpoint: steps per activation-checkpoint segment (memory O(steps/segment) at ~2x
            time); None picks 500 when steps x paths exceeds 1.5e6 (eagerly ~4 KiB of activations
            per path-step were measured, so ~6 GiB).
        check_every: check the current gains every this many iterations (0: only the start and
            the last iterate).
        check_paths: paths of the check batch (full verification horizon). 3,000 by default: a
            candidate must pass it with no violation (500 let candidates with p ~ 2e-3 through;
            1,000 let p ~ 3e-4 through, which then failed the 3,000-path verification).
        check_tail_level: a check passes when the estimated violation probability of its
            paths (cfc_torch.tail_exceedance of the per-path worst ratios, violating paths
            included) is <= this (default 1e-4); None: when no check path violates. Checks
            under 100 paths have no estimate and use the count. Why not the count alone: on
            example 1 violations are rare tail events, and some are common to nearly every gain set
            measured (check path 707 of seed 100,002 violates for 47 of the 48 sets of a grid over
            c_1 in [1.6, 3], c_2 in [1.6, 6], ζ in [7, 20]), so "no violating check path" can be
            out of reach while the probability is still well below the verification level.
        patience: stop when the smoothed cost (EMA, weight 0.2) has not improved by 0.1% for
            this many iterations (None: never).
        seed: the run seed (tuning.seeds: tune, check and verify noise are disjoint).
        allow_infeasible: tune even if a bound is <= 0 on the horizon.
        compile: run simulate's fused path (compile=True; it falls back to eager where no
            compiler works, saying so in Result.engine).
        zeroth_order, fd_step: gains whose gradient is replaced by central differences of the
            minibatch cost on the same noise (common random numbers), step fd_step in θ.
            Default ζ and ζ_m: autodiff ignores how the filter's sign() switching instants move
            (NUMERICS.md), and for ζ that bias flips the sign. Measured on example 1, 128 paths
            of 3 s: at the paper's gains autodiff dJ/dθ_ζ = +13.2 against CRN differences of
            -1.0 .. +1.4 (h = 0.2 .. 0.01); at a partly tuned point (c_1 = 3.4, ζ = 9.4) +2.4
            against -7.5 .. -8.8, so pure autodiff walked ζ down into unsafe gains. For c_1
            the two agree in sign (6.8 against 10.4). Cost: 2 forward passes (no graph) per
            entry, run as one population.
        margin_step, margin_floor, penalty_growth, penalty_cap: the safety margin adapts to the
            checks (a penalty method driven by the full-horizon checks). Every check that sees a
            violating path lowers the onset q0 of the margin terms by margin_step (not below
            margin_floor) and multiplies the weights of the margin terms (barrier and peak) by
            penalty_growth (up to penalty_cap times CostWeights'), so the optimiser keeps more
            distance from the bounds than the minibatch alone asks for. Violations are rare tail
            events (on example 1 the median path peak is ~0.55 of kc_3 where 1 path in 1,000
            crosses it) that 256 short paths cannot see, and lowering q0 alone was measured too
            weak (the cost at the bound stays 1 per channel): c_1 stalled at 2.5 with 2-3
            violations per 1,000 checked paths. margin_step = 0 and penalty_growth = 1 turn it off.
        backtrack: after a failed check, when some earlier iterate passed, go back to the best
            passing iterate, restart the optimiser's moments and multiply the learning rate by
            this (a trust-region habit; None: keep going from the failed iterate). Measured on
            example 1 without it: after the iterate passed at c_1 = 1.89, ζ = 9.4 the minibatch
            cost kept pulling c_1 up (2.07 ... 2.52) for 20 iterations with 3-11 violating check
            paths each, while the penalty weights grew 64-fold: those checks were spent away
            from the frontier.
    """

    iterations: int = 40
    paths: int = 256
    horizon: float | None = 10.0
    dt: float | None = None
    dtype: str = "float32"
    optimizer: str = "adam"
    lr: float = 0.1
    lr_schedule: str = "cosine"
    lr_final: float = 0.3
    warmup: int = 0
    grad_clip: float | None = 1.0
    noise: str = "fresh"
    grad_checkpoint: int | None = None
    check_every: int = 5
    check_paths: int = 3000
    check_tail_level: float | None = 1e-4
    patience: int | None = 20
    seed: int = 0
    allow_infeasible: bool = False
    compile: bool = False
    zeroth_order: tuple[str, ...] = ("zeta", "zeta_m")
    fd_step: float = 0.05
    margin_step: float = 0.05
    margin_floor: float = 0.6
    penalty_growth: float = 2.0
    penalty_cap: float = 64.0
    backtrack: float | None = 0.5

    def __post_init__(self) -> None:
        def pos_int(name: str, allow_zero: bool = False) -> None:
            v = getattr(self, name)
            ok = isinstance(v, int) and not isinstance(v, bool) and (v >= 0 if allow_zero else v >= 1)
            if not ok:
                raise ValueError(f"TunerSettings.{name} = {v!r}; give an int >= {0 if allow_zero else 1}")

        pos_int("iterations", allow_zero=True)
        pos_int("paths")
        pos_int("check_paths")
        pos_int("check_every", allow_zero=True)
        pos_int("warmup", allow_zero=True)
        pos_int("seed", allow_zero=True)
        for name in ("horizon", "dt"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TunerSettings.{name} = {v!r}; give seconds > 0 (or None for the scenario's)")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"TunerSettings.lr = {self.lr!r}; give a learning rate > 0, e.g. 0.05")
        if not (0 < self.lr_final <= 1):
            raise ValueError(f"TunerSettings.lr_final = {self.lr_final!r}; give a fraction in (0, 1]")
        if self.grad_clip is not None and not (self.grad_clip > 0):
            raise ValueError(f"TunerSettings.grad_clip = {self.grad_clip!r}; give a norm > 0 or None")
        for name, allowed in (("dtype", ("float32", "float64")), ("optimizer", _OPTIMISERS),
                              ("lr_schedule", _SCHEDULES), ("noise", _NOISE)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"TunerSettings.{name} = {getattr(self, name)!r}; choose one of {', '.join(allowed)}")
        if self.grad_checkpoint is not None:
            pos_int("grad_checkpoint")
        zo = (self.zeroth_order,) if isinstance(self.zeroth_order, str) else tuple(self.zeroth_order)
        bad = [n for n in zo if n not in GAIN_NAMES]
        if bad:
            raise ValueError(f"TunerSettings.zeroth_order = {self.zeroth_order!r}: unknown gain(s) {bad}; "
                             f"choose from {', '.join(GAIN_NAMES)} (or none)")
        object.__setattr__(self, "zeroth_order", zo)
        if not (1.0 <= self.penalty_growth and 1.0 <= self.penalty_cap < math.inf):
            raise ValueError(f"TunerSettings.penalty_growth = {self.penalty_growth!r}, penalty_cap = "
                             f"{self.penalty_cap!r}; give factors >= 1 (1: no growth)")
        if not (0.0 <= self.margin_step < 1.0 and 0.0 <= self.margin_floor < 1.0):
            raise ValueError(f"TunerSettings.margin_step = {self.margin_step!r}, margin_floor = {self.margin_floor!r}; "
                             "give fractions in [0, 1)")
        if not (isinstance(self.fd_step, (int, float)) and 0 < self.fd_step < 1):
            raise ValueError(f"TunerSettings.fd_step = {self.fd_step!r}; give a step in θ (log-gain) units in (0, 1)")
        if self.patience is not None:
            pos_int("patience")
        if self.backtrack is not None and not (0.0 < self.backtrack <= 1.0):
            raise ValueError(f"TunerSettings.backtrack = {self.backtrack!r}; give a learning-rate factor in (0, 1], "
                             "e.g. 0.5, or None to keep going from a failed iterate")
        if self.check_tail_level is not None and not (0.0 < self.check_tail_level < 1.0):
            raise ValueError(f"TunerSettings.check_tail_level = {self.check_tail_level!r}; give a probability in "
                             "(0, 1), e.g. 1e-4, or None to select on the violation count alone")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def minibatch_horizon(scenario: Scenario, settings: TunerSettings) -> tuple[float, float]:
    """(horizon, dt) of the minibatches: settings.horizon capped at the scenario's horizon."""
    horizon = scenario.t_final if settings.horizon is None else min(settings.horizon, scenario.t_final)
    return horizon, scenario.dt if settings.dt is None else settings.dt


def learning_rate(settings: TunerSettings, iteration: int) -> float:
    """The scheduled learning rate at an iteration (a pure function: resumes are exact)."""
    s = settings
    if s.warmup and iteration < s.warmup:
        return s.lr * (iteration + 1) / s.warmup
    if s.lr_schedule == "constant":
        return s.lr
    span = max(1, s.iterations - s.warmup - 1)
    frac = min(1.0, (iteration - s.warmup) / span)
    return s.lr * (s.lr_final + (1.0 - s.lr_final) * 0.5 * (1.0 + math.cos(math.pi * frac)))


class TuningInterrupted(Exception):
    """Ctrl-C during tuning; the last completed iteration's checkpoint is on disk (if a path was given)."""

    def __init__(self, iteration: int, checkpoint: str | None) -> None:
        super().__init__(f"interrupted after iteration {iteration}")
        self.iteration = iteration
        self.checkpoint = checkpoint


@dataclass
class TuneResult:
    """What `tune` returns.

    Attributes:
        gains: the selected candidate (the best passing check, else the candidate with the fewest
            check violations); not yet verified on held-out noise.
        source: where it came from ("start", "iteration 17", ...).
        passed_check: whether it passed its check.
        start_passed_check: whether the start gains passed the check.
        history: one dict per iteration.
        state: the loop state (for checkpoints).
        stopped: why the loop ended.
    """

    gains: Gains
    source: str
    passed_check: bool
    start_passed_check: bool
    history: list[dict[str, Any]]
    state: dict[str, Any]
    stopped: str


def report_score(report: VerificationReport, weights: CostWeights) -> float:
    """The performance cost (tuning.cost.performance) from a report's metrics."""
    m = report.metrics
    if m["rms_e_late"] is None:  # every path failed
        return math.inf
    return weights.tracking_late * m["rms_e_late"] ** 2 + weights.tracking * m["rms_e"] ** 2 + weights.effort * m[
        "rms_u"] ** 2


def check_candidates(scenario: Scenario, candidates: list[Gains], *, settings: TunerSettings,
                     verification: VerificationSettings) -> list[VerificationReport]:
    """Run candidates on the check batch (role "check", full verification horizon, same seeds each time)."""
    vs = replace(verification, paths=settings.check_paths, batch=min(settings.check_paths, verification.batch),
                 role="check", seed=settings.seed, looks=1, early_stop=False, brownian_bridge=False,
                 allow_infeasible=settings.allow_infeasible, compile=settings.compile or verification.compile)
    return verify_population(scenario, candidates, vs)


def check_entries(scenario: Scenario, candidates: list[Gains], *, settings: TunerSettings, weights: CostWeights,
                  verification: VerificationSettings) -> list[dict[str, Any]]:
    """`check_candidates`, each report turned into its `check_entry` under settings.check_tail_level."""
    reports = check_candidates(scenario, candidates, settings=settings, verification=verification)
    return [check_entry(r, weights, settings.check_tail_level) for r in reports]


def check_entry(report: VerificationReport, weights: CostWeights, tail_level: float | None = None) -> dict[str, Any]:
    """One check's record. Passed: no scenario warning and, with a tail_level, the estimated
    violation probability (report.tail_probability, which counts violating check paths too) is
    <= tail_level; without a tail_level, or for checks under 100 paths (no estimate), no check
    path may violate."""
    tail = report.tail_probability
    if tail_level is None or tail is None:
        ok = report.violations == 0
    else:
        ok = tail <= tail_level
    return {"violations": report.violations, "paths": report.paths, "score": report_score(report, weights),
            "passed": ok and not report.warnings,
            "rms_e_late": report.metrics["rms_e_late"],
            "peak": max(report.metrics["peak_x"] + report.metrics["peak_xi"]),
            "tail": tail, "first_violation_s": report.metrics["first_violation_s"]}


def better(entry: dict[str, Any], best: dict[str, Any] | None) -> bool:
    """Passing beats failing. Among passing candidates the lower performance score wins; among
    failing ones the lower estimated violation probability (tail), then fewer violating check
    paths, then the larger margin (lower worst peak |x|/kc, |ξ|/kb): the candidate most likely
    to pass the held-out verification."""
    if best is None:
        return True
    if entry["passed"] != best["passed"]:
        return entry["passed"]
    if entry["passed"]:
        return entry["score"] < best["score"]

    def risk(e: dict[str, Any]) -> tuple[float, float, float]:
        tail = e.get("tail")
        return (math.inf if tail is None else tail, e["violations"], e.get("peak", 0.0))

    return risk(entry) < risk(best)


def choose_start(scenario: Scenario, candidates: dict[str, Gains], *, settings: TunerSettings,
                 weights: CostWeights = CostWeights(), verification: VerificationSettings = VerificationSettings(),
                 ) -> tuple[str, dict[str, dict[str, Any]]]:
    """Check start candidates on the check batch (one population) and pick the best by `better`.

    Returns (name of the chosen start, {name: check entry}). Ties keep the first given.
    """
    if not candidates:
        raise ValueError("choose_start needs at least one candidate")
    names = list(candidates)
    found = check_entries(scenario, [candidates[k] for k in names], settings=settings, weights=weights,
                          verification=verification)
    entries = dict(zip(names, found, strict=True))
    best = names[0]
    for k in names[1:]:
        if better(entries[k], entries[best]):
            best = k
    return best, entries


def _finite_differences(scenario: Scenario, space: GainSpace, theta: torch.Tensor, index: list[int],
                        s: TunerSettings, w: CostWeights, *, horizon: float, dt: float, noise_seed: int,
                        dtype: torch.dtype) -> torch.Tensor:
    """Central differences of the minibatch cost in θ[index], on the minibatch's own noise.

    All 2·len(index) probes run as one population on the same seed (common random numbers),
    without autograd. Returns (len(index),) float64.
    """
    h = s.fd_step
    probes = []
    for i in index:
        for sign in (1.0, -1.0):
            p = theta.clone()
            p[i] += sign * h
            probes.append(p)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioWarning)
        res = cfc_torch.simulate(scenario, space.to_gains(torch.stack(probes)), t_final=horizon, dt=dt,
                                 n_paths=s.paths, seed=noise_seed, dtype=dtype, record_every=None,
                                 barrier_onset=w.barrier_onset, compile=s.compile)
        j = cost(res, w).total
    return (j[0::2] - j[1::2]) / (2.0 * h)


def _new_state(space: GainSpace, settings: TunerSettings, weights: CostWeights) -> dict[str, Any]:
    return {
        "format": 1,
        "theta": space.to_theta().clone(),
        "optimizer": None,
        "iteration": 0,
        "history": [],
        "best": None,  # {"theta", "iteration", check entry...}
        "start_check": None,
        "barrier_onset": weights.barrier_onset,  # q0, lowered by failed checks (margin_step)
        "penalty_scale": 1.0,  # times the barrier and peak weights, grown by failed checks
        "lr_scale": 1.0,  # times the scheduled learning rate, shrunk by backtracking
        "ema": None,
        "ema_best": None,
        "stale": 0,
        "stopped": None,
        "settings": settings.to_dict(),
        "weights": weights.to_dict(),
        "tune": list(space.tune),
        "wall_s": 0.0,
    }


def _make_optimizer(settings: TunerSettings, theta: torch.Tensor) -> torch.optim.Optimizer:
    if settings.optimizer == "adam":
        return torch.optim.Adam([theta], lr=settings.lr)
    return torch.optim.SGD([theta], lr=settings.lr, momentum=0.9)


def tune(
    scenario: Scenario,
    space: GainSpace,
    *,
    settings: TunerSettings = TunerSettings(),
    weights: CostWeights = CostWeights(),
    verification: VerificationSettings = VerificationSettings(),
    resume: dict[str, Any] | None = None,
    checkpoint: Callable[[dict[str, Any]], None] | None = None,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    start_check: dict[str, Any] | None = None,
) -> TuneResult:
    """Tune the gains of `space` on `scenario`.

    Args:
        scenario: refused if infeasible on the tuning or verification horizon (unless
            settings.allow_infeasible).
        space: which gains, their start and box (tuning.params.GainSpace).
        settings, weights: the loop and the cost.
        verification: horizon, dt, dtype and batch of the checks (their paths are check_paths).
        resume: a state dict from a checkpoint: continue it.
        checkpoint: called with the state dict after every completed iteration (e.g. an atomic save).
        callback: called as callback(record, state) after every iteration (progress bars); it may
            raise KeyboardInterrupt.
        start_check: the start's check entry if it was already checked on this run's check
            batch (e.g. by `choose_start`); otherwise the start is checked first.

    Returns:
        TuneResult. Raises TuningInterrupted on KeyboardInterrupt (state as of the last completed
        iteration, already handed to `checkpoint`).
    """
    s, w = settings, weights
    horizon, dt = minibatch_horizon(scenario, s)
    v_horizon = scenario.t_final if verification.t_final is None else verification.t_final
    check_feasible(scenario, max(horizon, v_horizon), s.allow_infeasible)
    steps = round(horizon / dt)
    grad_ckpt = s.grad_checkpoint
    if grad_ckpt is None and steps * s.paths > 1.5e6:
        grad_ckpt = 500
    dtype = torch.float32 if s.dtype == "float32" else torch.float64

    if resume is None:
        state = _new_state(space, s, w)
    else:
        state = copy.deepcopy(resume)
        if state.get("format") != 1:
            raise ValueError("the checkpoint has an unknown format; start afresh without --resume")
        if state["settings"] != s.to_dict() or state["weights"] != w.to_dict() or state["tune"] != list(space.tune):
            diff = {k: (state["settings"].get(k), v) for k, v in s.to_dict().items() if state["settings"].get(k) != v}
            raise ValueError(
                f"the checkpoint was made with other settings (checkpoint vs now: {diff or 'cost weights / tuned gains'}); "
                "resume with the original command line, or start afresh in a new --out folder"
            )
    labels = space.labels()
    fd_index = [i for name, sl in space.layout() if name in s.zeroth_order for i in range(sl.start, sl.stop)]
    theta = state["theta"].detach().clone().requires_grad_(True)

    def snapshot() -> dict[str, Any]:
        snap = dict(state)
        snap["theta"] = theta.detach().clone()
        snap["optimizer"] = copy.deepcopy(opt.state_dict())
        return snap

    def check(cands: list[Gains]) -> list[dict[str, Any]]:
        return check_entries(scenario, cands, settings=s, weights=w, verification=verification)

    t_start = time.perf_counter() - state["wall_s"]
    try:
        # Inside the Ctrl-C handler: building the optimiser imports torch._dynamo (seconds).
        opt = _make_optimizer(s, theta)
        if state["optimizer"] is not None:
            opt.load_state_dict(state["optimizer"])
        if state["start_check"] is None:
            entry = start_check if start_check is not None else check([space.to_gains(state["theta"])])[0]
            state["start_check"] = entry
            if entry["passed"]:
                state["best"] = {**entry, "theta": state["theta"].clone(), "iteration": 0, "source": "start"}
            state["wall_s"] = time.perf_counter() - t_start
            if checkpoint is not None:
                checkpoint(snapshot())

        while state["iteration"] < s.iterations and state["stopped"] is None:
            it = state["iteration"]
            t_it = time.perf_counter()
            noise_seed = seed_for(s.seed, "tune", it if s.noise == "fresh" else 0)
            lr = learning_rate(s, it) * state.get("lr_scale", 1.0)
            for group in opt.param_groups:
                group["lr"] = lr
            opt.zero_grad(set_to_none=True)
            gains = space.to_gains(theta)
            scale = state.get("penalty_scale", 1.0)
            w_it = replace(w, barrier_onset=state["barrier_onset"], barrier=w.barrier * scale, peak=w.peak * scale)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ScenarioWarning)  # refused or overridden above
                res = cfc_torch.simulate(scenario, gains, t_final=horizon, dt=dt, n_paths=s.paths, seed=noise_seed,
                                         dtype=dtype, record_every=None, barrier_onset=w_it.barrier_onset,
                                         checkpoint_every=grad_ckpt, compile=s.compile)
            cv = cost(res, w_it)
            cv.total.backward()
            fd_log = {}
            if fd_index:
                fd = _finite_differences(scenario, space, theta.detach(), fd_index, s, w_it, horizon=horizon, dt=dt,
                                         noise_seed=noise_seed, dtype=dtype)
                for j, i in enumerate(fd_index):
                    fd_log[f"grad_autodiff_{labels[i]}"] = float(theta.grad[i])
                    fd_log[f"grad_fd_{labels[i]}"] = float(fd[j])
                theta.grad[fd_index] = fd.to(theta.grad.dtype)
            grad = theta.grad
            finite = grad is not None and bool(torch.isfinite(grad).all())
            if finite:
                gnorm = float(grad.norm())
                if s.grad_clip is not None:
                    torch.nn.utils.clip_grad_value_([theta], s.grad_clip)
                opt.step()
            else:
                # Never step on a non-finite gradient; the record says so.
                gnorm = math.nan
                opt.zero_grad(set_to_none=True)
            record: dict[str, Any] = {"iteration": it + 1, "noise_seed": noise_seed, "lr": lr,
                                      "barrier_onset": w_it.barrier_onset, "penalty_scale": scale}
            record.update(cv.summary())
            record["grad_norm"] = gnorm
            record["step_skipped"] = not finite
            record["engine"] = res.engine
            record.update(fd_log)
            record.update(space.describe(theta))

            due = (s.check_every and (it + 1) % s.check_every == 0) or it + 1 == s.iterations
            if due:
                entry = check([space.to_gains(theta.detach())])[0]
                record.update({f"check_{k}": v for k, v in entry.items() if k != "first_violation_s"})
                if better(entry, state["best"]):
                    state["best"] = {**entry, "theta": theta.detach().clone(), "iteration": it + 1,
                                     "source": f"iteration {it + 1}"}
                if not entry["passed"]:
                    state["barrier_onset"] = max(s.margin_floor, state["barrier_onset"] - s.margin_step)
                    state["penalty_scale"] = min(s.penalty_cap, state.get("penalty_scale", 1.0) * s.penalty_growth)
                    best_now = state["best"]
                    if s.backtrack is not None and best_now is not None and best_now["passed"]:
                        # Back to the best passing iterate, fresh moments, smaller steps.
                        with torch.no_grad():
                            theta.copy_(best_now["theta"])
                        opt = _make_optimizer(s, theta)
                        state["lr_scale"] = state.get("lr_scale", 1.0) * s.backtrack
                        record["backtracked_to"] = best_now["iteration"]
            best = state["best"]
            record["best_verified_score"] = best["score"] if best is not None and best["passed"] else None
            record["best_iteration"] = best["iteration"] if best is not None else None
            record["wall_s"] = time.perf_counter() - t_it

            # Early stopping on the smoothed minibatch cost.
            c = record["cost"]
            state["ema"] = c if state["ema"] is None else 0.8 * state["ema"] + 0.2 * c
            if state["ema_best"] is None or state["ema"] < state["ema_best"] * (1 - 1e-3):
                state["ema_best"], state["stale"] = state["ema"], 0
            else:
                state["stale"] += 1
            state["history"].append(record)
            state["iteration"] = it + 1
            if s.patience is not None and state["stale"] >= s.patience:
                state["stopped"] = f"early stop: no improvement of the smoothed cost for {s.patience} iterations"
            state["wall_s"] = time.perf_counter() - t_start
            if checkpoint is not None:
                checkpoint(snapshot())
            if callback is not None:
                callback(record, state)

        if state["stopped"] is None:
            state["stopped"] = f"completed {s.iterations} iterations"
        # The last iterate is always checked (the loop may have stopped early between checks).
        last_it = state["iteration"]
        if last_it and "check_passed" not in state["history"][-1]:
            entry = check([space.to_gains(theta.detach())])[0]
            state["history"][-1].update({f"check_{k}": v for k, v in entry.items() if k != "first_violation_s"})
            if better(entry, state["best"]):
                state["best"] = {**entry, "theta": theta.detach().clone(), "iteration": last_it,
                                 "source": f"iteration {last_it}"}
        state["wall_s"] = time.perf_counter() - t_start
        if checkpoint is not None:
            checkpoint(snapshot())
    except KeyboardInterrupt:
        raise TuningInterrupted(state["iteration"], None) from None

    best = state["best"]
    if best is None:  # zero iterations and a failing start
        best = {**state["start_check"], "theta": state["theta"], "iteration": 0, "source": "start"}
    return TuneResult(
        gains=space.to_gains(best["theta"].detach()),
        source=best["source"],
        passed_check=bool(best["passed"]),
        start_passed_check=bool(state["start_check"]["passed"]),
        history=state["history"],
        state=snapshot(),
        stopped=state["stopped"],
    )


@dataclass
class FinalOutcome:
    """The held-out verification of the selected gains.

    Attributes:
        gains: what to return (the tuned candidate, or the start as a fallback).
        source: "tuned (iteration k)", "start (fallback: ...)", ...
        report: its verification report (the claim).
        table: {name: report} of every candidate run on the same held-out noise (tuned, paper,
            start, baselines) for the comparison table; the reference rows are not claims.
    """

    gains: Gains
    source: str
    report: VerificationReport
    table: dict[str, VerificationReport] = field(default_factory=dict)


def select_and_verify(
    scenario: Scenario,
    selected: Gains,
    *,
    source: str,
    start: Gains | None,
    start_passed_check: bool,
    references: dict[str, Gains],
    verification: VerificationSettings,
    weights: CostWeights = CostWeights(),
    progress: Callable[[int, int], None] | None = None,
) -> FinalOutcome:
    """Verify the selected gains on held-out noise, with the references on the same noise.

    One claim per run: the selected candidate is tested once. Only if it fails, or scores worse
    than a start that passed its check, is the start tested as well; that second look is
    Bonferroni-corrected (looks = 2: each claim at confidence 1 - (1 - c)/2), so "verified" keeps
    its confidence whichever gains are returned. The start ran on the same held-out noise with
    the population; where that is too few paths for the corrected bound but the request could
    verify at one look (the default 3,000 paths: 0 of 3,000 bound 1.2e-3 at 97.5%), the start
    runs again on paths_needed(level, 1 - (1 - c)/2) paths (3,688 by default).
    """
    names = ["tuned"] + [k for k in references if k != "tuned"]
    cands = [selected] + [references[k] for k in names[1:]]
    start_name = next((k for k in names[1:] if references[k] is start), None)  # e.g. start = paper gains
    if start is not None and start_name is None:
        names.append("start")
        cands.append(start)
        start_name = "start"
    reports = dict(zip(names, verify_population(scenario, cands, verification, progress=progress), strict=True))
    rep = reports["tuned"]
    if start is None or not start_passed_check or source == "start":
        return FinalOutcome(gains=selected, source=source, report=rep, table=reports)
    start_rep = reports[start_name]
    worse = report_score(rep, weights) > report_score(start_rep, weights)
    if rep.verified and not worse:
        return FinalOutcome(gains=selected, source=source, report=rep, table=reports)
    # Second look: the start, at the Bonferroni-corrected confidence. Its paths already ran with the
    # population; only if they are too few for the corrected bound (but the request could verify
    # at one look, e.g. the default 3,000 paths) does it run again with enough paths.
    vs2 = replace(verification, looks=2)
    need2 = cfc_torch.paths_needed(vs2.level, vs2.effective_confidence)
    need1 = cfc_torch.paths_needed(vs2.level, verification.effective_confidence)
    if start_rep.violations == 0 and need1 <= verification.paths < need2:
        rep2 = verify(scenario, start, replace(vs2, paths=need2), progress=progress)
    else:
        rep2 = relook(start_rep, 2)
    why = "tuned gains failed held-out verification" if not rep.verified else "tuned gains scored worse than the start"
    if rep2.verified or not rep.verified:
        return FinalOutcome(gains=start, source=f"start (fallback: {why})", report=rep2, table=reports)
    return FinalOutcome(gains=selected, source=source, report=rep, table=reports)
