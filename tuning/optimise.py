"""The tuning loop: torch.optim on Monte Carlo minibatches, with in-loop checks driving the safety terms.

    check the start
    for each iteration:
        gradient of the minibatch loss (tuning.gradient: autodiff, CRN differences for ζ, ζ_m)
        clip entry-wise, optimiser step at the scheduled learning rate
        every check_every iterations: check the iterate (tuning.checks); keep the best passing one;
            a failed check tightens the safety terms and, if an iterate passed before, goes back
            to the best passing one with a smaller step (TunerSettings.backtrack)
        stop early when the smoothed loss stalls
    check the last iterate
    bisect from the best passing iterate towards the best-tracking failed one (frontier_checks)

Safety terms: with the margin-penalty objective (the default) a failed check lowers the onset
q0 of the cost's margin terms and grows their weights (TunerSettings.margin_step,
penalty_growth); with a risk constraint (TunerSettings.risk) every check moves the augmented
Lagrangian's multiplier, and the checks set its target ρ̄: the minibatch CVaR of the best
passing design plus an allowance, lowered by a failed check (tuning.settings.RiskConstraint).

The loop state (`TunerState`: θ, optimiser state, iteration, history, best, adaptation) is
handed to a checkpoint callback after every iteration, a copy of its own that the loop does not
change (`TunerState.to_dict` gives its checkpoint form, the typed records of `tuning.records` in
their dict forms, and `TunerState.from_dict` reads it back);
`tune(..., resume=state)` continues it and gives the same result as an uninterrupted run,
because every random number is derived from the seed and the iteration index, and the
learning rate is a function of the iteration.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from cfc_torch import Gains, Scenario

from . import eta
from .checks import (
    CheckEntry,
    better,
    check_candidates,
    check_entries,
    check_entry,
    choose_start,
    report_score,
)
from .cost import CostWeights
from .gradient import Minibatch, RiskState, minibatch_gradient
from .params import GainSpace
from .records import (
    FailedIterate,
    FrontierBracket,
    FrontierCheck,
    FrontierSkipped,
    IterationRecord,
    PhaseNote,
    Source,
    Stopped,
    StopReason,
    frontier_from_dict,
)
from .seeds import seed_for
from .select import FinalOutcome, select_and_verify
from .settings import RiskConstraint, TunerSettings, learning_rate, minibatch_horizon
from .verify import VerificationSettings, check_feasible

__all__ = [
    "BestIterate",
    "CheckEntry",
    "FinalOutcome",
    "RiskConstraint",
    "TuneResult",
    "TunerSettings",
    "TunerState",
    "TuningInterrupted",
    "TuningWarning",
    "better",
    "check_candidates",
    "check_entries",
    "check_entry",
    "choose_start",
    "learning_rate",
    "minibatch_horizon",
    "report_score",
    "select_and_verify",
    "tune",
]

STATE_FORMAT = 3


class TuningWarning(UserWarning):
    """Something in the tuning loop the user should know about (e.g. skipped non-finite steps)."""


class TuningInterrupted(Exception):
    """Ctrl-C during tuning; the last completed iteration's checkpoint is on disk (if a path was given)."""

    def __init__(self, iteration: int, checkpoint: str | None) -> None:
        super().__init__(f"interrupted after iteration {iteration}")
        self.iteration = iteration
        self.checkpoint = checkpoint


@dataclass
class BestIterate:
    """The best checked candidate so far: its θ, where it came from and its check."""

    theta: torch.Tensor
    iteration: int
    source: Source
    entry: CheckEntry

    def to_dict(self) -> dict[str, Any]:
        return {"theta": self.theta, "iteration": self.iteration, "source": str(self.source),
                "entry": self.entry.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BestIterate:
        return cls(theta=d["theta"], iteration=d["iteration"], source=Source.parse(d["source"]),
                   entry=CheckEntry.from_dict(d["entry"]))


@dataclass
class TunerState:
    """Everything the loop carries from one iteration to the next (and into checkpoints).

    Attributes:
        theta: the current θ (dim,) float64.   optimizer: the optimiser's state_dict (None before the first step).
        iteration: completed iterations.   history: one IterationRecord per iteration.
        best: the best checked candidate (None before any check).   start_check: the start's check.
        barrier_onset, penalty_scale: the margin-penalty objective's q0 and weight factor.
        risk: the risk constraint's target, multiplier and penalty (None without a constraint).
        lr_scale: times the scheduled learning rate (backtracking shrinks it).
        ema, ema_best, stale: early stopping on the smoothed loss.   stopped: why the loop ended.
        failed: the failed checked iterates (the frontier's far end).
        frontier: the bisection's bracket after the loop, or why there is none
            (`_Loop.frontier_bracket`; None before it).
        frontier_log: one FrontierCheck per frontier check.
        settings, weights, tune: what the state was made with (a resume must match).
        wall_s: seconds spent so far, across resumes.
    """

    theta: torch.Tensor
    settings: dict[str, Any]
    weights: dict[str, Any]
    tune: list[str]
    barrier_onset: float
    risk: RiskState | None = None
    optimizer: dict[str, Any] | None = None
    iteration: int = 0
    history: list[IterationRecord] = field(default_factory=list)
    best: BestIterate | None = None
    start_check: CheckEntry | None = None
    penalty_scale: float = 1.0
    lr_scale: float = 1.0
    ema: float | None = None
    ema_best: float | None = None
    stale: int = 0
    stopped: Stopped | None = None
    failed: list[FailedIterate] = field(default_factory=list)
    frontier: FrontierBracket | FrontierSkipped | None = None
    frontier_log: list[FrontierCheck] = field(default_factory=list)
    wall_s: float = 0.0

    @classmethod
    def new(cls, space: GainSpace, settings: TunerSettings, weights: CostWeights) -> TunerState:
        return cls(theta=space.to_theta().clone(), settings=settings.to_dict(), weights=weights.to_dict(),
                   tune=list(space.tune), barrier_onset=weights.barrier_onset,
                   risk=None if settings.risk is None else RiskState.start(settings.risk))

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (tensors, numbers, strings, lists, dicts): a weights_only checkpoint loads it."""
        typed = ("best", "start_check", "risk", "theta", "history", "stopped", "failed", "frontier", "frontier_log")
        d = {k: copy.deepcopy(v) for k, v in self.__dict__.items() if k not in typed}
        d.update(history=[r.to_dict() for r in self.history],
                 stopped=None if self.stopped is None else str(self.stopped),
                 failed=[f.to_dict() for f in self.failed],
                 frontier=None if self.frontier is None else self.frontier.to_dict(),
                 frontier_log=[r.to_dict() for r in self.frontier_log])
        d.update(format=STATE_FORMAT, theta=self.theta.detach().clone(),
                 best=None if self.best is None else self.best.to_dict(),
                 start_check=None if self.start_check is None else self.start_check.to_dict(),
                 risk=None if self.risk is None else dict(self.risk.__dict__))
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TunerState:
        if d.get("format") != STATE_FORMAT:
            raise ValueError("the checkpoint's tuner state has another format; start afresh in a new --out folder")
        kw = {k: copy.deepcopy(v) for k, v in d.items() if k != "format"}
        kw["best"] = None if d["best"] is None else BestIterate.from_dict(d["best"])
        kw["start_check"] = None if d["start_check"] is None else CheckEntry.from_dict(d["start_check"])
        kw["risk"] = None if d["risk"] is None else RiskState(**d["risk"])
        kw["history"] = [IterationRecord.from_dict(r) for r in d["history"]]
        kw["stopped"] = None if d["stopped"] is None else Stopped.parse(d["stopped"])
        kw["failed"] = [FailedIterate.from_dict(f) for f in d["failed"]]
        kw["frontier"] = frontier_from_dict(d["frontier"])
        kw["frontier_log"] = [FrontierCheck.from_dict(r) for r in d["frontier_log"]]
        return cls(**kw)

    def require_match(self, space: GainSpace, settings: TunerSettings, weights: CostWeights) -> None:
        """Refuse to resume a state made with other settings, weights or tuned gains."""
        now = settings.to_dict()
        if self.settings != now or self.weights != weights.to_dict() or self.tune != list(space.tune):
            diff = {k: (self.settings.get(k), v) for k, v in now.items() if self.settings.get(k) != v}
            raise ValueError(
                f"the checkpoint was made with other settings (checkpoint vs now: {diff or 'cost weights / tuned gains'}); "
                "resume with the original command line, or start afresh in a new --out folder"
            )


@dataclass
class TuneResult:
    """What `tune` returns.

    Attributes:
        gains: the selected candidate (the best passing check, else the least risky checked
            one); not yet verified on held-out noise.
        source: where it came from (the start, an iteration, a frontier check).
        passed_check: whether it passed its check.
        start_passed_check: whether the start gains passed the check.
        history: one IterationRecord per iteration.
        frontier: one FrontierCheck per frontier check (TunerSettings.frontier_checks).
        state: the loop state at the end.
        stopped: why the loop ended.
    """

    gains: Gains
    source: Source
    passed_check: bool
    start_passed_check: bool
    history: list[IterationRecord]
    state: TunerState
    stopped: Stopped
    frontier: list[FrontierCheck] = field(default_factory=list)


def _make_optimizer(settings: TunerSettings, theta: torch.Tensor,
                    saved: dict[str, Any] | None = None) -> torch.optim.Optimizer:
    opt = (torch.optim.Adam([theta], lr=settings.lr, eps=settings.adam_eps) if settings.optimizer == "adam"
           else torch.optim.SGD([theta], lr=settings.lr, momentum=0.9))
    if saved is not None:
        opt.load_state_dict(saved)
    return opt


@dataclass
class _Loop:
    """The fixed inputs of one tuning run and the live θ / optimiser (tune's working set)."""

    scenario: Scenario
    space: GainSpace
    settings: TunerSettings
    weights: CostWeights
    verification: VerificationSettings
    state: TunerState
    theta: torch.Tensor
    opt: torch.optim.Optimizer | None = None
    notes: Callable[[PhaseNote], None] | None = None

    # ------------------------------------------------------------------ pieces of the algorithm
    def check(self, theta: torch.Tensor, doing: str = "checking the iterate", inner: bool = True) -> CheckEntry:
        """θ's check, announced (PhaseNote "check") and timed (tuning.eta)."""
        model, key, t_final = self.check_model()
        first = eta.compiles(self.settings.compile or self.verification.compile, key)
        self.note(PhaseNote(phase="check", doing=f"{doing} on {self.settings.check_paths} paths of {t_final:g} s",
                            expect_s=eta.expect("forward", model), compiling=first, inner=inner))
        t0 = time.perf_counter()
        entry = check_entries(self.scenario, [self.space.to_gains(theta.detach())], settings=self.settings,
                              weights=self.weights, verification=self.verification)[0]
        if not first:
            eta.measured("forward", model, time.perf_counter() - t0)
        return entry

    def check_model(self) -> tuple[float, tuple[Any, ...], float]:
        """(the model seconds of one check, its compiled shape, its horizon)."""
        s, v = self.settings, self.verification
        t_final = self.scenario.t_final if v.t_final is None else v.t_final
        steps = round(t_final / (self.scenario.dt if v.dt is None else v.dt))
        batch = min(s.check_paths, v.batch)
        dtype = "float32" if v.screened or v.dtype == "float32" else "float64"
        model = eta.model_seconds(batch, steps, compiled=s.compile or v.compile, dtype=dtype,
                                  forwards=math.ceil(s.check_paths / batch))
        return model, ("check", 1, batch, dtype, steps), t_final

    def step_model(self) -> tuple[float, bool]:
        """(the model seconds of one minibatch gradient, whether its first call compiles)."""
        s = self.settings
        horizon, dt = minibatch_horizon(self.scenario, s)
        steps = round(horizon / dt)
        probes = 2 * sum(sl.stop - sl.start for name, sl in self.space.layout() if name in s.zeroth_order)
        model = eta.model_seconds(s.paths, steps, compiled=s.compile, dtype=s.dtype,
                                  forwards=eta.GRADIENT_FACTOR + probes)
        return model, eta.compiles(s.compile, ("gradient", s.paths, s.dtype, steps))

    def expect_loop(self, step_s: float) -> float:
        """The expected seconds of the iterations left, their checks included."""
        s, st = self.settings, self.state
        left = range(st.iteration, s.iterations)
        checks = sum(1 for it in left if (s.check_every and (it + 1) % s.check_every == 0) or it + 1 == s.iterations)
        check_s = self.check_seconds()
        return len(left) * step_s + checks * check_s

    def check_seconds(self) -> float:
        return eta.expect("forward", self.check_model()[0])

    def keep_if_better(self, entry: CheckEntry, iteration: int, source: Source,
                       theta: torch.Tensor | None = None) -> bool:
        """Keep θ (default: the current one) as the best if its check is better; True if it was kept."""
        best = self.state.best
        if not better(entry, None if best is None else best.entry):
            return False
        theta = self.theta if theta is None else theta
        self.state.best = BestIterate(theta=theta.detach().clone(), iteration=iteration, source=source, entry=entry)
        return True

    def remember_failed(self, entry: CheckEntry, iteration: int) -> None:
        if not entry.passed:
            self.state.failed.append(FailedIterate(iteration=iteration, theta=self.theta.detach().clone(), check=entry))

    # ------------------------------------------------------------------ frontier bisection
    def frontier_bracket(self) -> FrontierBracket | FrontierSkipped:
        """The segment from the best passing iterate to the failed one that tracks best (lowest
        check score below the passing one's), or why there is none."""
        best = self.state.best
        if best is None or not best.entry.passed:
            return FrontierSkipped("no iterate passed its check")
        far = [(f.check.score, i) for i, f in enumerate(self.state.failed) if f.check.score < best.entry.score]
        if not far:
            return FrontierSkipped("no failed iterate tracks better than the best passing one")
        f = self.state.failed[min(far)[1]]
        return FrontierBracket(theta_safe=best.theta.clone(), theta_unsafe=f.theta.clone(), safe=best.source,
                               unsafe=Source.of_iteration(f.iteration))

    def frontier_step(self) -> None:
        """Check the bracket's midpoint θ_p + κ(θ_f − θ_p); a pass moves the safe end there (and
        keeps it if better), a failure the unsafe end."""
        st, b = self.state, self.state.frontier
        kappa = b.midpoint
        theta = b.theta_safe + kappa * (b.theta_unsafe - b.theta_safe)
        entry = self.check(theta, f"frontier check {b.done + 1} of {self.settings.frontier_checks}: κ = {kappa:g}")
        done = b.done + 1
        source = Source.frontier(done, kappa, b.safe, b.unsafe)
        kept = self.keep_if_better(entry, st.iteration, source, theta=theta)  # a failed check never beats the passing end
        st.frontier = replace(b, done=done, **{"lo" if entry.passed else "hi": kappa})
        st.frontier_log.append(FrontierCheck(number=done, kappa=kappa, safe=str(b.safe), unsafe=str(b.unsafe),
                                             source=source, kept=kept, check=entry, gains=self.space.describe(theta)))

    def note(self, note: PhaseNote) -> None:
        if self.notes is not None:
            self.notes(note)

    def iteration_weights(self) -> CostWeights:
        st, w = self.state, self.weights
        return replace(w, barrier_onset=st.barrier_onset, barrier=w.barrier * st.penalty_scale,
                       peak=w.peak * st.penalty_scale)

    def gradient_step(self, it: int) -> IterationRecord:
        """One minibatch gradient and optimiser step at iteration `it` (from 0); returns the
        iteration's record with the step's columns, before its check (IterationRecord.columns)."""
        s, st = self.settings, self.state
        horizon, dt = minibatch_horizon(self.scenario, s)
        steps = round(horizon / dt)
        batch = Minibatch(horizon=horizon, dt=dt, paths=s.paths,
                          seed=seed_for(s.seed, "tune", it if s.noise == "fresh" else 0),
                          dtype=torch.float32 if s.dtype == "float32" else torch.float64,
                          checkpoint_every=s.grad_checkpoint or (500 if steps * s.paths > 1.5e6 else None),
                          compile=s.compile)
        fd_index = [i for name, sl in self.space.layout() if name in s.zeroth_order for i in range(sl.start, sl.stop)]
        w_it = self.iteration_weights()
        lr = learning_rate(s, it) * st.lr_scale
        for group in self.opt.param_groups:
            group["lr"] = lr
        mg = minibatch_gradient(self.scenario, self.space, self.theta, batch, weights=w_it, fd_index=fd_index,
                                fd_step=s.fd_step, risk=s.risk, risk_state=st.risk)
        finite = bool(torch.isfinite(mg.grad).all())
        if not finite and not any(r.columns.get("step_skipped") for r in st.history):
            bad = [name for name, sl in self.space.layout() if not bool(torch.isfinite(mg.grad[sl]).all())]
            warnings.warn(f"iteration {it + 1}: the minibatch gradient of {', '.join(bad)} is not finite, so the step "
                          "is skipped (and every such step after it: see step_skipped in the history). When no step "
                          "goes through, the loop's pathwise gradients explode (e.g. through the implicit filter): "
                          f"estimate those gains by central differences, TunerSettings.zeroth_order / "
                          f"--zeroth-order {','.join(dict.fromkeys((*s.zeroth_order, *bad)))}",
                          TuningWarning, stacklevel=2)
        self.opt.zero_grad(set_to_none=True)
        if finite:  # never step on a non-finite gradient; the record says so
            self.theta.grad = mg.grad.to(self.theta.dtype)
            if s.grad_clip is not None:
                torch.nn.utils.clip_grad_value_([self.theta], s.grad_clip)
            self.opt.step()
        record: dict[str, Any] = {"noise_seed": batch.seed, "lr": lr, "barrier_onset": w_it.barrier_onset,
                                  "penalty_scale": st.penalty_scale}
        if st.risk is not None:
            record.update(risk_target=st.risk.target, risk_multiplier=st.risk.multiplier,
                          risk_penalty=st.risk.penalty)
        record.update(mg.value.summary())
        record.update(grad_norm=float(mg.grad.norm()) if finite else math.nan, step_skipped=not finite)
        record.update(mg.record)
        record.update(self.space.describe(self.theta))
        return IterationRecord(iteration=it + 1, columns=record)

    def recent_cvar(self, step: IterationRecord) -> float:
        """Mean minibatch CVaR_β(ρ) since the previous check (this iteration's step columns included)."""
        vals = [step.columns["cvar"]]
        for r in reversed(self.state.history):
            if r.check is not None:
                break
            vals.append(r.columns["cvar"])
        return sum(vals) / len(vals)

    def adapt_risk(self, entry: CheckEntry, step: IterationRecord, best_now: bool) -> None:
        """The risk constraint's outer step (RiskConstraint): multiplier, then the ratchet of ρ̄."""
        rc, r = self.settings.risk, self.state.risk
        cvar = self.recent_cvar(step)
        lam = r.multiplier if r.target is None else max(0.0, r.multiplier + r.penalty * (cvar - r.target))
        target, penalty = r.target, r.penalty
        if entry.passed and best_now:
            target = cvar + rc.allowance
        elif not entry.passed:
            target = max(rc.target_floor, cvar - rc.target_step if target is None else min(target, cvar - rc.target_step))
            penalty = min(rc.penalty * rc.penalty_cap, penalty * rc.penalty_growth)
        self.state.risk = RiskState(target=target, multiplier=lam, penalty=penalty)

    def adapt_after_check(self, entry: CheckEntry, step: IterationRecord, best_now: bool) -> int | None:
        """Move the safety terms after a check of the iterate of `step` (gradient_step's record);
        on a failed one, tighten and maybe backtrack. Returns the iteration it went back to (None: it did not)."""
        s, st = self.settings, self.state
        if st.risk is not None:
            self.adapt_risk(entry, step, best_now)
        if entry.passed:
            return None
        st.barrier_onset = max(s.margin_floor, st.barrier_onset - s.margin_step)
        st.penalty_scale = min(s.penalty_cap, st.penalty_scale * s.penalty_growth)
        best = st.best
        if s.backtrack is not None and best is not None and best.entry.passed:
            with torch.no_grad():  # back to the best passing iterate, fresh moments, smaller steps
                self.theta.copy_(best.theta)
            self.opt = _make_optimizer(s, self.theta)
            st.lr_scale *= s.backtrack
            return best.iteration
        return None

    def track_progress(self, record: IterationRecord) -> IterationRecord:
        """Append the record with the best candidate so far; early stopping on the smoothed loss (EMA, weight 0.2)."""
        s, st = self.settings, self.state
        best = st.best
        passing = best is not None and best.entry.passed
        record = replace(record, best_passing_score=best.entry.score if passing else None,
                         best_iteration=best.iteration if best is not None else None)
        c = record.cost
        st.ema = c if st.ema is None else 0.8 * st.ema + 0.2 * c
        if st.ema_best is None or st.ema < st.ema_best * (1 - 1e-3):
            st.ema_best, st.stale = st.ema, 0
        else:
            st.stale += 1
        st.history.append(record)
        st.iteration = record.iteration
        if s.patience is not None and st.stale >= s.patience:
            st.stopped = Stopped(StopReason.EARLY_STOP, s.patience)
        return record

    def sync(self) -> None:
        """Write the live θ and the optimiser's state into the loop state."""
        self.state.theta = self.theta.detach().clone()
        self.state.optimizer = None if self.opt is None else copy.deepcopy(self.opt.state_dict())


def tune(
    scenario: Scenario,
    space: GainSpace,
    *,
    settings: TunerSettings = TunerSettings(),
    weights: CostWeights = CostWeights(),
    verification: VerificationSettings = VerificationSettings(),
    resume: TunerState | None = None,
    checkpoint: Callable[[TunerState], None] | None = None,
    callback: Callable[[IterationRecord, TunerState], None] | None = None,
    start_check: CheckEntry | None = None,
    notes: Callable[[PhaseNote], None] | None = None,
) -> TuneResult:
    """Tune the gains of `space` on `scenario` (the algorithm in the module docstring).

    Args:
        scenario: refused if infeasible on the tuning or verification horizon (unless
            settings.allow_infeasible).
        space: which gains, their start and box (tuning.params.GainSpace).
        settings, weights: the loop and the cost.
        verification: horizon, dt, dtype and batch of the checks (their paths are check_paths).
        resume: a state from a checkpoint (TunerState.from_dict of its dict form): continue it
            (the loop works on a copy; the given state is left as it is).
        checkpoint: called with a copy of the state after every completed iteration (e.g. an
            atomic save of its TunerState.to_dict).
        callback: called as callback(record, state) after every iteration (progress bars); it may
            raise KeyboardInterrupt.
        start_check: the start's check if it was already checked on this run's check batch
            (e.g. by `choose_start`); otherwise the start is checked first.
        notes: called with a `tuning.records.PhaseNote` before each phase (the start's check, the
            loop, the frontier bisection) and before each step within one (a minibatch gradient,
            a check), with what it does and how long it expects to take (tuning.eta).

    Returns:
        TuneResult. Raises TuningInterrupted on KeyboardInterrupt (state as of the last completed
        iteration, already handed to `checkpoint`).
    """
    s = settings
    horizon, _ = minibatch_horizon(scenario, s)
    v_horizon = scenario.t_final if verification.t_final is None else verification.t_final
    check_feasible(scenario, max(horizon, v_horizon), s.allow_infeasible)
    if resume is None:
        state = TunerState.new(space, s, weights)
    else:
        state = copy.deepcopy(resume)
        state.require_match(space, s, weights)
    loop = _Loop(scenario, space, s, weights, verification, state,
                 theta=state.theta.detach().clone().requires_grad_(True), notes=notes)
    t_start = time.perf_counter() - state.wall_s

    def save() -> None:
        state.wall_s = time.perf_counter() - t_start
        if checkpoint is not None:
            loop.sync()
            checkpoint(copy.deepcopy(state))

    try:
        loop.opt = _make_optimizer(s, loop.theta, state.optimizer)  # imports torch._dynamo: inside the handler
        _check_start(loop, start_check, save)
        _iterate(loop, horizon, save, callback)
        _check_last(loop, save)
        _bisect_frontier(loop, save)
    except KeyboardInterrupt:
        raise TuningInterrupted(state.iteration, None) from None

    best = state.best or BestIterate(theta=space.to_theta(), iteration=0, source=Source.start(),
                                     entry=state.start_check)
    loop.sync()
    return TuneResult(gains=space.to_gains(best.theta.detach()), source=best.source, passed_check=best.entry.passed,
                      start_passed_check=state.start_check.passed, history=state.history, state=state,
                      stopped=state.stopped, frontier=state.frontier_log)


def _check_start(loop: _Loop, start_check: CheckEntry | None, save: Callable[[], None]) -> None:
    """Phase 1: the start's check (given, or run now); a passing start is the first best."""
    state = loop.state
    if state.start_check is not None:
        return
    state.start_check = start_check if start_check is not None else loop.check(
        loop.theta, "checking the start", inner=False)
    if state.start_check.passed:
        loop.keep_if_better(state.start_check, 0, Source.start())
    save()


def _iterate(loop: _Loop, horizon: float, save: Callable[[], None],
             callback: Callable[[IterationRecord, TunerState], None] | None) -> None:
    """Phase 2: minibatch gradient steps, a check every check_every iterations and after the last,
    each check kept if better and followed by the step-size and risk adaptation."""
    s, state = loop.settings, loop.state
    step_model, compiling = loop.step_model()
    if state.iteration < s.iterations and state.stopped is None:
        left = s.iterations - state.iteration
        loop.note(PhaseNote(
            phase="tune", doing=f"{left} iteration{'s' if left != 1 else ''} of {s.paths} paths x "
            f"{horizon:g} s (iterations {state.iteration + 1}-{s.iterations}), a check of {s.check_paths} paths "
            + (("every iteration" if s.check_every == 1 else f"every {s.check_every} iterations and after the last")
               if s.check_every else "after the last"),
            expect_s=loop.expect_loop(eta.expect("gradient", step_model)), compiling=compiling))
    while state.iteration < s.iterations and state.stopped is None:
        t_it = time.perf_counter()
        it = state.iteration
        loop.note(PhaseNote(phase="tune", doing=f"iteration {it + 1} of {s.iterations}: minibatch gradient",
                            expect_s=eta.expect("gradient", step_model), compiling=compiling, inner=True))
        step = loop.gradient_step(it)
        if not compiling:
            eta.measured("gradient", step_model, time.perf_counter() - t_it)
        compiling = False
        entry, back = None, None
        if (s.check_every and (it + 1) % s.check_every == 0) or it + 1 == s.iterations:
            entry = loop.check(loop.theta, f"iteration {it + 1} of {s.iterations}: checking the iterate")
            kept = loop.keep_if_better(entry, it + 1, Source.of_iteration(it + 1))
            loop.remember_failed(entry, it + 1)
            back = loop.adapt_after_check(entry, step, best_now=kept)
        record = loop.track_progress(replace(step, check=entry, backtracked_to=back,
                                             wall_s=time.perf_counter() - t_it))
        save()
        if callback is not None:
            callback(record, state)


def _check_last(loop: _Loop, save: Callable[[], None]) -> None:
    """Phase 3: the stop reason, and a check of the last iterate when the loop stopped between checks."""
    state = loop.state
    if state.stopped is None:
        state.stopped = Stopped(StopReason.COMPLETED, loop.settings.iterations)
    if state.iteration and state.history[-1].check is None:  # stopped early between checks
        entry = loop.check(loop.theta, f"iteration {state.iteration} (stopped early): checking the last iterate",
                           inner=False)
        state.history[-1] = replace(state.history[-1], check=entry, check_after_loop=True)
        loop.keep_if_better(entry, state.iteration, Source.of_iteration(state.iteration))
        loop.remember_failed(entry, state.iteration)
    save()


def _bisect_frontier(loop: _Loop, save: Callable[[], None]) -> None:
    """Phase 4: the frontier bracket (or why there is none), then its bisection checks."""
    s, state = loop.settings, loop.state
    if s.frontier_checks and state.frontier is None:
        state.frontier = loop.frontier_bracket()
        if isinstance(state.frontier, FrontierSkipped):
            loop.note(PhaseNote(phase="frontier", doing=f"no bisection: {state.frontier.reason}", expect_s=0.0))
        save()
    if isinstance(state.frontier, FrontierBracket) and state.frontier.done < s.frontier_checks:
        left = s.frontier_checks - state.frontier.done
        loop.note(PhaseNote(phase="frontier", doing=f"bisecting from {state.frontier.safe} towards "
                            f"{state.frontier.unsafe}: {left} check{'s' if left != 1 else ''} of {s.check_paths} "
                            "paths", expect_s=left * loop.check_seconds()))
    while isinstance(state.frontier, FrontierBracket) and state.frontier.done < s.frontier_checks:
        loop.frontier_step()
        save()
