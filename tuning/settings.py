"""Settings of the tuning loop (TunerSettings, RiskConstraint) and the pure schedules derived from them."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from cfc_torch import Scenario

from .params import GAIN_NAMES

__all__ = ["RiskConstraint", "TunerSettings", "learning_rate", "minibatch_horizon"]


@dataclass(frozen=True, kw_only=True)
class RiskConstraint:
    """Safety as a constraint: minimise tracking + effort s.t. CVaR_β(ρ) <= ρ̄ (an augmented Lagrangian).

    ρ is a path's worst constraint ratio, max_i max_t (|x_i|/kc_i, |ξ_i|/kb_i) (>= 1: the path
    violates). CVaR_β(ρ) is the mean of the worst (1 − β) share of the minibatch paths' ρ
    (tuning.cost.worst_ratio_cvar): a smooth, tail-focused measure with a gradient on every
    minibatch, where the chance P(ρ >= 1) itself (~1e-4) has none. The minibatch loss adds
    ψ(g; λ, μ) = (max(0, λ + μ g)² − λ²) / (2μ) with g = CVaR_β(ρ) − ρ̄ to the tracking cost.

    The checks set the level. Which CVaR is safe enough is known only from the full-horizon
    check batches, so ρ̄ is a ratchet driven by them: a check that passes and gives the best
    design so far sets ρ̄ to the minibatch CVaR measured since the previous check plus
    `allowance` (room to improve tracking beyond the known-safe design); a check that fails
    sets ρ̄ to that CVaR minus `target_step` (if lower than ρ̄), not below `target_floor`, and
    multiplies μ by `penalty_growth` (up to `penalty_cap` times `penalty`). Every check moves the
    multiplier, λ <- max(0, λ + μ g) with g the mean minibatch constraint value since the
    previous check (the method of multipliers). Before the first check ρ̄ is `target` (None:
    no constraint until a check has set it).

    Attributes:
        beta: CVaR level β in (0, 1): the worst (1 − β) share of the minibatch paths.
        target: ρ̄ before the first check (None: unset), a ratio in (0, 2].
        allowance: how far above the best passing design's CVaR the target is set.
        target_step, target_floor: how a failed check tightens ρ̄.
        penalty: μ at the start (cost units per unit of ratio).
        penalty_growth, penalty_cap: μ's growth on a failed check, and its cap (times `penalty`).
        multiplier: λ at the start (>= 0).
    """

    beta: float = 0.9
    target: float | None = None
    allowance: float = 0.05
    target_step: float = 0.05
    target_floor: float = 0.3
    penalty: float = 10.0
    penalty_growth: float = 2.0
    penalty_cap: float = 64.0
    multiplier: float = 0.0

    def __post_init__(self) -> None:
        checks = (("beta", 0.0 < self.beta < 1.0, "a level in (0, 1), e.g. 0.9"),
                  ("allowance", 0.0 <= self.allowance < 1.0, "a ratio in [0, 1), e.g. 0.05"),
                  ("target_step", 0.0 <= self.target_step < 1.0, "a step in [0, 1)"),
                  ("target_floor", 0.0 < self.target_floor <= 2.0, "a ratio in (0, 2]"),
                  ("penalty", 0.0 < self.penalty < math.inf, "a weight > 0, e.g. 10"),
                  ("penalty_growth", 1.0 <= self.penalty_growth < math.inf, "a factor >= 1"),
                  ("penalty_cap", 1.0 <= self.penalty_cap < math.inf, "a factor >= 1"),
                  ("multiplier", 0.0 <= self.multiplier < math.inf, "a multiplier >= 0"))
        if self.target is not None:
            checks += (("target", self.target_floor <= self.target <= 2.0, "a ratio in [target_floor, 2], or None"),)
        for name, ok, fix in checks:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not ok:
                raise ValueError(f"RiskConstraint.{name} = {v!r}; give {fix}")

    def to_dict(self) -> dict[str, float | None]:
        return asdict(self)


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
        dtype: "float32" (default for minibatches: the cost's gradient agrees with float64 to
            ~1e-4, at about half the memory and 0.75x the time of a float64 gradient: 7.0 s
            against 9.3 s for 256 paths of 30 s on the 2-core CPU, docs/performance.md) or
            "float64".
        optimizer: "adam" (default) or "sgd" (with momentum 0.9).
        adam_eps: Adam's ε, added to the root of the second-moment estimate. Adam steps every
            entry by about lr whatever the size of its gradient, so an entry whose gradient is
            1e-5 (a gain that barely matters) moves as fast as one at 1e-2; an ε near the size of
            the gradients that matter (1e-3 on example 1, where the cost's gradient entries
            lie between 1e-5 and 1e-2) scales the step of an entry with gradient g by about
            |g| / (|g| + ε), so the gains that barely matter stay near the start. On example 1 that
            did not improve the tuned design (docs/guide.md), so the default stays torch's 1e-8.
        lr, lr_schedule, lr_final, warmup: learning rate in θ units (log-gain: 0.1 changes a
            gain by ~10% per step); "cosine" decays from lr to lr·lr_final over the iterations
            after a linear warm-up of ``warmup`` iterations; "constant" keeps lr.
        grad_clip: clip every entry of the gradient to ±grad_clip (None: no clipping). Entry-wise,
            not by the 2-norm: on example 2 single entries spiked to 1e12 on paths that cross a
            barrier, and norm clipping then shrank every other entry's step to nothing.
        noise: "fresh" (a new minibatch seed every iteration) or "fixed" (the same paths every
            iteration: a deterministic sample-average problem).
        grad_checkpoint: steps per activation-checkpoint segment (memory O(steps/segment) at ~2x
            time); None picks 500 when steps x paths exceeds 1.5e6 (eager autograd keeps ~4 KiB
            of activations per path-step, measured, so ~6 GiB there).
        check_every: check the current gains every this many iterations (0: only the start and
            the last iterate).
        check_paths: paths of the check batch (full verification horizon). 3,000 by default, the
            size of a verification at 1e-3 (measured on example 1: 500 check paths let candidates
            with p ~ 2e-3 through; 1,000 let p ~ 3e-4 through, which then fail a 3,000-path
            verification).
        check_tail_level: a check passes when the estimated violation probability of its
            paths (cfc_torch.tail_exceedance of the per-path worst ratios, violating paths
            included) is <= this (default 1e-4); None: when no check path violates. Checks
            under 100 paths have no estimate and use the count. Why not the count alone: on
            example 1 violations are rare tail events, and some are common to nearly every gain set
            measured (check path 707 of seed 100,002 violates for 47 of the 48 sets of a grid over
            c_1 in [1.6, 3], c_2 in [1.6, 6], ζ in [7, 20]), so "no violating check path" can be
            out of reach while the probability is still well below the verification level.
        claim_power: a check passes when the predicted probability that the held-out
            verification (its paths, level and confidence) passes is at least this (default
            0.95; tuning.checks.ClaimRule), so that the returned claim survives a re-run; None:
            the check_tail_level rule instead. For 12,000 paths at 1e-3 the rule admits an
            estimated rate up to about 2e-4.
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
            against -7.5 .. -8.8, so pure autodiff walks ζ down into unsafe gains. For c_1
            the two agree in sign (6.8 against 10.4). Cost: 2 forward passes (no graph) per
            entry, run as one population.
        margin_step, margin_floor, penalty_growth, penalty_cap: the safety margin adapts to the
            checks (a penalty method driven by the full-horizon checks). Every failed check (the
            pass rule: check_tail_level) lowers the onset q0 of the margin terms by margin_step (not below
            margin_floor) and multiplies the weights of the margin terms (barrier and peak) by
            penalty_growth (up to penalty_cap times CostWeights'), so the optimiser keeps more
            distance from the bounds than the minibatch alone asks for. Violations are rare tail
            events (on example 1 the median path peak is ~0.55 of kc_3 where 1 path in 1,000
            crosses it) that 256 short paths cannot see, and lowering q0 alone is too weak (the
            cost at the bound stays 1 per channel; measured: c_1 stalls at 2.5 with 2-3
            violations per 1,000 checked paths). margin_step = 0 and penalty_growth = 1 turn it off.
        backtrack: after a failed check, when some earlier iterate passed, go back to the best
            passing iterate, restart the optimiser's moments and multiply the learning rate by
            this (a trust-region habit; None: keep going from the failed iterate). Without it,
            measured on example 1: after an iterate passes at c_1 = 1.89, ζ = 9.4 the minibatch
            cost keeps pulling c_1 up (2.07 ... 2.52) for 20 iterations with 3-11 violating check
            paths each, while the penalty weights grow 64-fold: those checks are spent away
            from the frontier.
        frontier_checks: after the loop, bisect towards the safety frontier with this many
            checks (0: off). The segment runs from the best passing iterate θ_p to the failed
            checked iterate with the lowest performance score below θ_p's, θ_f; each check of
            θ_p + κ(θ_f − θ_p) at the midpoint κ of the bracket keeps the point if it passes and
            moves the bracket's safe end there, else moves the unsafe end. The loop's checks
            bracket the frontier (an iterate passes, a later one fails), but a failed check sends
            the loop back to the passing end, so without this the result sits at the bracket's
            safe end; three checks put it within 1/8 of the segment from the frontier, at the
            cost of three checks and none of the minibatch budget.
        risk: None (default): the cost's margin terms carry safety (tuning.cost, with the
            margin adaptation above). A RiskConstraint: minimise tracking and effort subject to a
            smooth tail constraint on the per-path worst constraint ratio, by an augmented
            Lagrangian whose multiplier and target are driven by the checks (RiskConstraint).
    """

    iterations: int = 40
    paths: int = 256
    horizon: float | None = 10.0
    dt: float | None = None
    dtype: str = "float32"
    optimizer: str = "adam"
    adam_eps: float = 1e-8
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
    claim_power: float | None = 0.95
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
    frontier_checks: int = 0
    risk: RiskConstraint | None = None

    def __post_init__(self) -> None:
        if self.risk is not None and not isinstance(self.risk, RiskConstraint):
            if isinstance(self.risk, dict):
                object.__setattr__(self, "risk", RiskConstraint(**self.risk))
            else:
                raise ValueError(f"TunerSettings.risk = {self.risk!r}; give a RiskConstraint (or None for the "
                                 "margin-penalty objective alone)")
        _check(self, _CHECKS_BEFORE_ZEROTH_ORDER)
        zo = (self.zeroth_order,) if isinstance(self.zeroth_order, str) else tuple(self.zeroth_order)
        bad = [n for n in zo if n not in GAIN_NAMES]
        if bad:
            raise ValueError(f"TunerSettings.zeroth_order = {self.zeroth_order!r}: unknown gain(s) {bad}; "
                             f"choose from {', '.join(GAIN_NAMES)} (or none)")
        object.__setattr__(self, "zeroth_order", zo)
        _check(self, _CHECKS_AFTER_ZEROTH_ORDER)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _int_at_least(low: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= low


def _seconds_or_none(v: Any) -> bool:
    return v is None or (isinstance(v, (int, float)) and math.isfinite(v) and v > 0)


def _one_of(allowed: tuple[str, ...]) -> tuple[Callable[[Any], bool], str]:
    return (lambda v: v in allowed), f"choose one of {', '.join(allowed)}"


def _or_none(ok: Callable[[Any], bool]) -> Callable[[Any], bool]:
    return lambda v: v is None or ok(v)


#: TunerSettings' checks, in order: (field or fields, predicate of their values, the fix). A
#: failing check raises "TunerSettings.<field> = <value>[, <field> = <value>]; <fix>".
_Check = tuple[str | tuple[str, ...], Callable[..., bool], str]
_CHECKS_BEFORE_ZEROTH_ORDER: tuple[_Check, ...] = (
    ("iterations", _int_at_least(0), "give an int >= 0"),
    ("paths", _int_at_least(1), "give an int >= 1"),
    ("check_paths", _int_at_least(1), "give an int >= 1"),
    ("check_every", _int_at_least(0), "give an int >= 0"),
    ("warmup", _int_at_least(0), "give an int >= 0"),
    ("seed", _int_at_least(0), "give an int >= 0"),
    ("horizon", _seconds_or_none, "give seconds > 0 (or None for the scenario's)"),
    ("dt", _seconds_or_none, "give seconds > 0 (or None for the scenario's)"),
    ("lr", lambda v: isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
     "give a learning rate > 0, e.g. 0.05"),
    ("lr_final", lambda v: 0 < v <= 1, "give a fraction in (0, 1]"),
    ("adam_eps", lambda v: isinstance(v, (int, float)) and v > 0 and math.isfinite(v),
     "give a positive number, e.g. 1e-3 (about the size of the gradient entries that matter) or 1e-8 "
     "(torch's default)"),
    ("grad_clip", _or_none(lambda v: v > 0), "give a norm > 0 or None"),
    ("dtype", *_one_of(("float32", "float64"))),
    ("optimizer", *_one_of(_OPTIMISERS)),
    ("lr_schedule", *_one_of(_SCHEDULES)),
    ("noise", *_one_of(_NOISE)),
    ("grad_checkpoint", _or_none(_int_at_least(1)), "give an int >= 1"),
)
_CHECKS_AFTER_ZEROTH_ORDER: tuple[_Check, ...] = (
    (("penalty_growth", "penalty_cap"), lambda growth, cap: 1.0 <= growth and 1.0 <= cap < math.inf,
     "give factors >= 1 (1: no growth)"),
    (("margin_step", "margin_floor"), lambda step, floor: 0.0 <= step < 1.0 and 0.0 <= floor < 1.0,
     "give fractions in [0, 1)"),
    ("fd_step", lambda v: isinstance(v, (int, float)) and 0 < v < 1,
     "give a step in θ (log-gain) units in (0, 1)"),
    ("patience", _or_none(_int_at_least(1)), "give an int >= 1"),
    ("frontier_checks", lambda v: _int_at_least(0)(v) and v <= 20,
     "give a number of checks in 0..20 (0: no frontier bisection), e.g. 3"),
    ("backtrack", _or_none(lambda v: 0.0 < v <= 1.0),
     "give a learning-rate factor in (0, 1], e.g. 0.5, or None to keep going from a failed iterate"),
    ("claim_power", _or_none(lambda v: isinstance(v, float) and 0.0 < v < 1.0),
     "give the least predicted probability that the held-out verification passes, in (0, 1) (default 0.95), or "
     "None for the check_tail_level rule"),
    ("check_tail_level", _or_none(lambda v: 0.0 < v < 1.0),
     "give a probability in (0, 1), e.g. 1e-4, or None to select on the violation count alone"),
)


def _check(settings: TunerSettings, checks: tuple[_Check, ...]) -> None:
    """Raise ValueError at the first check that fails, naming the field(s), the value(s) and the fix."""
    for fields, ok, fix in checks:
        names = (fields,) if isinstance(fields, str) else fields
        values = [getattr(settings, name) for name in names]
        if not ok(*values):
            shown = ", ".join(f"{name} = {value!r}" for name, value in zip(names, values, strict=True))
            raise ValueError(f"TunerSettings.{shown}; {fix}")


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


