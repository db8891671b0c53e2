"""Monte Carlo verification of gains (SPEC §6): count violating paths on held-out noise.

A path violates if at some step |x_i| >= kc_i(t) or a barrier K_i <= 0 is crossed
(`Result.violated`). With k violating paths out of n, the 95% one-sided Clopper-Pearson upper
bound on the violation probability is `cfc_torch.clopper_pearson_upper(k, n, 0.95)`; gains are
*verified* only when that bound is <= the requested level (default 1e-3, which takes zero
violations in at least 2,995 paths: the default is 3,000 paths, bound 9.98e-4).

When several candidates are tested one after another and the first to pass is kept, each look
spends part of the error budget: ``looks = m`` tests each at confidence 1 - (1 - confidence)/m
(Bonferroni), so the claim about whichever candidate is returned keeps its confidence.

Paths run in batches (``batch`` paths per simulate call, record_every=None, so memory stays
small), batch j on the noise seed `seed_for(seed, "verify", j)` (tuning.seeds), disjoint from
every tuning seed. Several candidates run as one population on the same noise (common random
numbers), which is also what makes the tuned-versus-paper table a paired comparison.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

import cfc_torch
from cfc_torch import Design, Gains, InfeasibleScenarioError, Scenario, ScenarioWarning, clopper_pearson_upper

from . import distributed
from .ledger import Ledger, LedgerError, current_folder, key_id, path_in, verification_key
from .records import VerificationMetrics, _as_read, _layout
from .screen import SCREEN_MARGIN, path_block, simulate_screened
from .seeds import seed_for
from .threads import available_cores, intra_op_threads, probe_threads

__all__ = ["VerificationReport", "VerificationSettings", "as_designs", "check_feasible", "relook", "structure_groups",
           "verify", "verify_population"]


def check_feasible(scenario: Scenario, t_final: float, allow_infeasible: bool) -> list[str]:
    """Refuse an infeasible scenario (a bound <= 0 on [0, t_final]) unless explicitly allowed.

    Returns the reasons (empty when feasible). Note that a preset reproducing an infeasible
    paper example carries allow_infeasible=True for plain simulation; the tuner and the
    verifier still refuse it without their own explicit override.
    """
    reasons = scenario.feasibility(t_final)
    if reasons and not allow_infeasible:
        raise InfeasibleScenarioError(
            f"scenario {scenario.name!r} is infeasible on [0, {t_final:g}] s: " + "; ".join(reasons)
            + ". No gains can be verified there. Amend the bounds (e.g. tuning/configs/paper_example_2_amended.toml), "
            "or pass --allow-infeasible (allow_infeasible=True) to run anyway; results will say unverified"
        )
    return reasons


@dataclass(frozen=True, kw_only=True)
class VerificationSettings:
    """How to verify.

    Attributes:
        paths: paths per candidate (default 3,000; cfc_torch.paths_needed(level) is the least
            that can pass with zero violations).
        batch: paths per noise seed: batch j runs on the seed seed_for(seed, role, j).
        batches_per_call: how many consecutive full batches one simulate call runs, side by side
            on their own seeds (cfc_torch.noise: a tuple of seeds): execution only. Each batch's
            record is cut from the call's result, so counts, metrics, ledgers and reports equal
            those of one call per batch; larger calls run faster per path (the step's fixed cost
            per step is shared over more paths). Default 1.
        level: the largest acceptable violation probability (upper bound must be <= level).
        confidence: of the one-sided Clopper-Pearson bound.
        looks: number of candidates tested in sequence for one claim (Bonferroni); 1 normally.
        t_final, dt: horizon and step (None: the scenario's, 30 s and 1e-3 s for the presets).
        dtype: "float64" (default: the reference scheme, in which claims are made) or "float32"
            (faster on the compiled path: 8.2 against 4.4 M path-steps/s forward at 4,096 paths,
            docs/performance.md).
        seed: the run seed; batch j uses seed_for(seed, role, j).
        role: "verify" (held-out, default) or "check" (the tuner's selection batches).
        brownian_bridge: also estimate crossings between grid points (reported, not counted:
            SPEC §6 counts violations at the steps).
        early_stop: stop a candidate once its bound can no longer reach the level.
        allow_infeasible: run on an infeasible scenario (never verified there).
        compile: use simulate's fused path (compile=True).
        cvar_beta: if set, the report's worst_ratio_cvar is the CVaR at this level β of the
            per-path worst ratios (the mean of the worst (1 − β) share; the tuner's risk constraint).
        precision: with dtype "float64", "screened" (default) runs every path in float32 and
            re-runs in float64, on the same noise, each path that violated, failed or came within
            ``screen_margin`` of a bound (tuning.screen): the counts, bounds and fates are those
            of float64, the other paths' tracking and effort sums float32's. "exact" runs every
            path in float64.
        screen_margin: the margin δ of the screen (tuning.screen.SCREEN_MARGIN, measured).
        threads: torch intra-op threads for the batches; None (default): when two or more batches
            are to run in one process, one core is left to the seeded noise's background draw:
            on two cores 1 thread, on more a short probe of the first call's work times 1 thread
            and all cores but one and keeps the faster (tuning.threads); the report says which.
            Results do not depend on it (the step has no reduction over paths).
    """

    paths: int = 3000
    batch: int = 1000
    batches_per_call: int = 1
    level: float = 1e-3
    confidence: float = 0.95
    looks: int = 1
    t_final: float | None = None
    dt: float | None = None
    dtype: str = "float64"
    seed: int = 0
    role: str = "verify"
    brownian_bridge: bool = False
    early_stop: bool = False
    allow_infeasible: bool = False
    compile: bool = False
    cvar_beta: float | None = None
    precision: str = "screened"
    screen_margin: float = SCREEN_MARGIN
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.threads is not None and not (isinstance(self.threads, int) and not isinstance(self.threads, bool)
                                             and self.threads >= 1):
            raise ValueError(f"VerificationSettings.threads = {self.threads!r}; give an int >= 1, or None to measure "
                             "1 thread against all cores on a short probe and keep the faster")
        if self.precision not in ("screened", "exact"):
            raise ValueError(f"VerificationSettings.precision = {self.precision!r}; use 'screened' (float32 with "
                             "float64 re-runs near the bounds, the default) or 'exact' (every path in float64)")
        if not (isinstance(self.screen_margin, float) and 0.0 < self.screen_margin < 1.0):
            raise ValueError(f"VerificationSettings.screen_margin = {self.screen_margin!r}; give δ in (0, 1) "
                             f"(default {SCREEN_MARGIN}, measured by benchmarks/screening_margin.py)")
        if self.cvar_beta is not None and not (0.0 < self.cvar_beta < 1.0):
            raise ValueError(f"VerificationSettings.cvar_beta = {self.cvar_beta!r}; give a level in (0, 1) or None")
        for name in ("paths", "batch", "looks", "batches_per_call"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"VerificationSettings.{name} = {v!r}; give an int >= 1")
        if not (0.0 < self.level < 1.0):
            raise ValueError(f"VerificationSettings.level = {self.level!r}; give a probability in (0, 1), e.g. 1e-3")
        if not (0.0 < self.confidence < 1.0):
            raise ValueError(f"VerificationSettings.confidence = {self.confidence!r}; give a level in (0, 1), e.g. 0.95")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"VerificationSettings.dtype = {self.dtype!r}; use 'float64' or 'float32'")
        if self.role not in ("verify", "check"):
            raise ValueError(f"VerificationSettings.role = {self.role!r}; use 'verify' (held-out) or 'check'")

    @property
    def screened(self) -> bool:
        """Whether paths run in float32 with float64 re-runs (float64 claims, precision "screened")."""
        return self.dtype == "float64" and self.precision == "screened"

    @property
    def effective_confidence(self) -> float:
        return 1.0 - (1.0 - self.confidence) / self.looks

    def seeds(self) -> list[int]:
        """The noise seed of each batch, in order."""
        return [seed_for(self.seed, self.role, j) for j in range(math.ceil(self.paths / self.batch))]

    def batch_paths(self, j: int) -> int:
        """Paths of batch j (the last may be short)."""
        return min(self.batch, self.paths - j * self.batch)

    def call_noise(self, batches: range, seeds: list[int]) -> tuple[int, int | tuple[int, ...]]:
        """(paths, seed) of the simulate call that runs `batches` side by side: their paths together,
        and their seeds (one int for a single batch, the tuple of one seed per batch otherwise)."""
        seed = seeds[batches[0]] if len(batches) == 1 else tuple(seeds[j] for j in batches)
        return sum(self.batch_paths(j) for j in batches), seed

    def call(self, j: int) -> range:
        """The batches one simulate call starting at batch j runs: up to batches_per_call full
        batches (a short last batch runs alone)."""
        n = math.ceil(self.paths / self.batch)
        stop = min(n, j + self.batches_per_call)
        if stop > j + 1 and self.batch_paths(stop - 1) < self.batch:  # only the last batch can be short
            stop -= 1
        return range(j, stop)


@dataclass(frozen=True, kw_only=True)
class VerificationReport:
    """The outcome for one candidate.

    Attributes:
        verified: upper <= level (and not infeasible, and not stopped early).
        paths, violations, failed: paths simulated, violating paths, paths that crossed a barrier.
        violation_fraction, upper: k/n and the one-sided Clopper-Pearson upper bound at
            `confidence_effective` (= confidence unless several looks were taken).
        level, confidence, looks: the request.
        reason: one sentence, why verified or not.
        metrics: SPEC §6 metrics (`tuning.records.VerificationMetrics`): rms_e, rms_e_late,
            rms_u, rms_v over the paths that did not fail (`tracked_paths` of them; None if every
            path failed), mean_e_late (the mean of e over [T/2, T] and those paths: the bias) and
            sd_e_late = sqrt(rms_e_late² − mean_e_late²) (the spread about it), max_abs_e,
            max_abs_u, max_abs_v, peak_x, peak_xi (per channel, max over paths),
            first_violation_s, failed_fraction.
        bridge_expected_extra: expected grid-missed crossings (Brownian bridge) or None.
        seeds, batch, t_final, dt, dtype, role: how the noise was drawn (reproducible).
        early_stopped, warnings, wall_s, engine (simulate's code path: "eager", "compiled", ...).
        tail_probability: cfc_torch.tail_exceedance of the per-path worst ratios (max over
            channels of |x_i|/kc_i and |ξ_i|/kb_i; a generalised Pareto tail): an extrapolated
            P(violation) that the tuner uses to select candidates; not part of the claim. None
            with fewer than 100 paths.
        worst_ratios: the 10 largest per-path worst ratios, largest first.
        worst_ratio_cvar: the CVaR of the per-path worst ratios at settings.cvar_beta (else None).
        precision: "exact" (every path in `dtype`) or "screened" (float32 paths, float64 re-runs
            near the bounds: float64 counts, float32 sums elsewhere); float64_reruns: paths re-run
            in float64 (summed over the candidates' populations).
        rerun_pass_probability: the estimated probability that a verification of as many fresh
            paths, at the same level and confidence, passes (cfc_torch.pass_probability: the
            posterior predictive of the observed count under a Jeffreys prior). How likely the
            claim survives someone else's run; an estimate, not part of the claim.
        threads, thread_probe: the intra-op threads the batches ran with, and the probe's seconds
            per thread count when they were measured (VerificationSettings.threads).
    """

    verified: bool
    paths: int
    violations: int
    failed: int
    violation_fraction: float
    upper: float
    level: float
    confidence: float
    confidence_effective: float
    looks: int
    reason: str
    metrics: VerificationMetrics
    bridge_expected_extra: float | None
    seeds: list[int]
    batch: int
    t_final: float
    dt: float
    dtype: str
    role: str
    early_stopped: bool = False
    warnings: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    engine: str = ""
    tail_probability: float | None = None
    worst_ratios: list[float] = field(default_factory=list)
    worst_ratio_cvar: float | None = None
    precision: str = "exact"
    float64_reruns: int = 0
    rerun_pass_probability: float | None = None
    threads: int = 1
    thread_probe: dict[str, float] | None = None
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    layout: tuple[str, ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.metrics, dict):  # a report built from plain metrics
            object.__setattr__(self, "metrics", VerificationMetrics.from_dict(self.metrics))

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: copy.deepcopy(getattr(self, f.name)) for f in dataclasses.fields(self)
             if f.name not in ("extra", "layout")}
        d["metrics"] = self.metrics.to_dict()
        d.update(copy.deepcopy(self.extra))
        return _as_read(d, self.layout)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VerificationReport:
        """The report of its dict form (gains.json's "verification", cfc-verify's --json), of any version."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra", "layout"}
        kw = {k: copy.deepcopy(v) for k, v in data.items() if k in names}
        kw["metrics"] = VerificationMetrics.from_dict(data["metrics"])
        rep = cls(**kw, extra={k: copy.deepcopy(v) for k, v in data.items() if k not in names})
        return dataclasses.replace(rep, layout=_layout(data, rep.to_dict()))

    def line(self) -> str:
        """One human line, e.g. 'VERIFIED: 0 of 3000 paths violate (95% upper bound 9.98e-04 <= 1e-03)'."""
        head = "VERIFIED" if self.verified else "NOT VERIFIED"
        power = "" if self.rerun_pass_probability is None else (
            f"; a verification on {self.paths} fresh paths would pass with probability about "
            f"{self.rerun_pass_probability:.2f}")
        return f"{head}: {self.reason}{power}"


_SUMS = ("int_e2", "int_e2_late", "int_e_late", "int_u2", "int_v2")
_MAXES = ("max_abs_e", "max_abs_u", "max_abs_v")


@dataclass(frozen=True, kw_only=True)
class _Part:
    """One candidate's summaries over one batch: what `_Accumulator.fold` adds up.

    Plain Python numbers, so that ranks can exchange them and a ledger can store them
    (tuning.ledger) and every rank folds the same values in batch order.
    top: the batch's largest per-path worst ratios, largest first: at least `keep` of them
    (or all), and every ratio >= 1 or NaN, which is all `_Accumulator.top` and `tail` ever use.
    first_index: the batch's earliest violating path (-1: none); first_hits: the bounds it
    reached, [bound, channel] each ("kc" for |x_i| >= kc_i, "kb" for |ξ_i| >= kb_i, channels
    from 1); reached: per channel, violating paths that reached a bound of that channel. A
    ledger batch of a version without them has their defaults (none known).
    """

    paths: int
    k: int
    failed: int
    tracked: int
    sums: dict[str, float]
    max: dict[str, float]
    peak_x: list[float]
    peak_xi: list[float]
    first_violation: float
    bridge: float | None
    top: list[float]
    hits: int
    T: float
    Tl: float
    first_index: int = -1
    first_hits: list[list[Any]] = field(default_factory=list)
    reached: list[int] | None = None

    @classmethod
    def of(cls, res: cfc_torch.Result, i: int | None, keep: int) -> _Part:
        """Candidate i of a population result (i None: a result without population dimension)."""

        def sel(t: torch.Tensor) -> torch.Tensor:
            return t if i is None else t[i]

        viol = sel(res.violated)
        # Tracking and effort over the paths that did not fail (a failed path's integrals stop
        # at its failure time), like Result.metrics.
        ok = ~sel(res.failed)
        sums = {}
        for name in _SUMS:
            v = sel(getattr(res, name)).to(torch.float64)
            sums[name] = float(torch.where(ok, v, torch.zeros_like(v)).sum())
        worst = torch.maximum(sel(res.peak_x).max(dim=-1).values, sel(res.peak_xi).max(dim=-1).values)
        worst = worst.detach().to(torch.float64).flatten().cpu()
        hits = int((worst >= 1.0).sum())
        top = torch.topk(worst, min(worst.numel(), max(keep, hits + int(worst.isnan().sum())))).values.tolist()
        bridge = None
        if res.bridge_crossing is not None:
            bc = sel(res.bridge_crossing)
            bridge = float(torch.where(viol, torch.zeros_like(bc), bc).sum())
        px, pxi = sel(res.peak_x), sel(res.peak_xi)  # (M, n)
        reach = viol[:, None] & ((px >= 1.0) | (pxi >= 1.0))
        tv = sel(res.t_violated)
        first = int(torch.argmin(tv)) if bool(viol.any()) else -1
        first_hits = [] if first < 0 else (
            [["kc", c + 1] for c in range(px.shape[-1]) if bool(px[first, c] >= 1.0)]
            + [["kb", c + 1] for c in range(pxi.shape[-1]) if bool(pxi[first, c] >= 1.0)])
        return cls(paths=viol.numel(), k=int(viol.sum()), failed=int(sel(res.failed).sum()), tracked=int(ok.sum()),
                   sums=sums, max={name: float(sel(getattr(res, name)).max()) for name in _MAXES},
                   peak_x=sel(res.peak_x).max(dim=0).values.tolist(), peak_xi=sel(res.peak_xi).max(dim=0).values.tolist(),
                   first_violation=float(sel(res.t_violated).min()), bridge=bridge, top=top, hits=hits,
                   T=res.steps * res.dt, Tl=res.late_duration, first_index=first, first_hits=first_hits,
                   reached=reach.sum(dim=0).tolist())


class _Accumulator:
    """Running per-candidate sums over batches, folded in batch order (one `_Part` each)."""

    def __init__(self, n: int) -> None:
        self.paths = 0
        self.k = 0
        self.failed = 0
        self.sums = dict.fromkeys(_SUMS, 0.0)
        self.max = dict.fromkeys(_MAXES, 0.0)
        self.peak_x = [0.0] * n
        self.peak_xi = [0.0] * n
        self.first_violation = math.inf
        self.tracked = 0
        self.worst: list[torch.Tensor] = []  # per batch: its largest max-over-channels |x|/kc and |ξ|/kb
        self.hits = 0  # worst ratios >= 1
        self.bridge = None
        self.T = 0.0
        self.Tl = 0.0
        self.batches = 0
        self.first_at: tuple[int, int] | None = None  # (batch, path in it) of the earliest violation
        self.first_hits: list[list[Any]] = []
        self.reached: list[int] | None = [0] * n

    def fold(self, p: _Part) -> None:
        self.paths += p.paths
        self.k += p.k
        self.failed += p.failed
        self.tracked += p.tracked
        for name in self.sums:
            self.sums[name] += p.sums.get(name, math.nan)  # NaN: a ledger batch of a version without this sum
        self.worst.append(torch.tensor(p.top, dtype=torch.float64))
        self.hits += p.hits
        for name in self.max:
            self.max[name] = max(self.max[name], p.max[name])
        self.peak_x = [max(a, b) for a, b in zip(self.peak_x, p.peak_x, strict=True)]
        self.peak_xi = [max(a, b) for a, b in zip(self.peak_xi, p.peak_xi, strict=True)]
        if p.first_violation < self.first_violation:
            self.first_at = (self.batches, p.first_index) if p.first_index >= 0 else None
            self.first_hits = [list(h) for h in p.first_hits]
        self.first_violation = min(self.first_violation, p.first_violation)
        self.reached = None if self.reached is None or p.reached is None else [
            a + b for a, b in zip(self.reached, p.reached, strict=True)]
        self.batches += 1
        if p.bridge is not None:
            self.bridge = p.bridge + (self.bridge or 0.0)
        self.T = p.T
        self.Tl = p.Tl

    def top(self, count: int) -> list[float]:
        """The `count` largest per-path worst ratios, largest first."""
        if not self.worst:
            return []
        w = torch.cat(self.worst)
        return torch.topk(w, min(count, w.numel())).values.tolist()

    def cvar(self, beta: float | None) -> float | None:
        """Mean of the worst ceil((1 − beta) n) per-path worst ratios (None without beta or paths)."""
        if beta is None or not self.worst:
            return None
        return float(torch.tensor(self.top(math.ceil((1.0 - beta) * self.paths))).mean())

    def tail(self) -> float | None:
        """cfc_torch.tail_exceedance of the worst ratios (None with fewer than 100 paths)."""
        if self.paths < 100:
            return None
        k = cfc_torch.stats.tail_k(self.paths)
        # Every ratio at or beyond the bound, too: past k of them their count is the estimate.
        return cfc_torch.tail_exceedance(self.top(max(k + 1, self.hits)), self.paths, k=k)

    def metrics(self) -> VerificationMetrics:
        n = max(self.paths, 1)
        m = self.tracked

        def rms(name: str, duration: float) -> float | None:  # None: every path failed
            return math.sqrt(self.sums[name] / (m * duration)) if m else None

        rms_late = rms("int_e2_late", self.Tl)
        mean_late = self.sums["int_e_late"] / (m * self.Tl) if m and math.isfinite(self.sums["int_e_late"]) else None
        return VerificationMetrics(
            rms_e=rms("int_e2", self.T),
            rms_e_late=rms_late,
            mean_e_late=mean_late,
            sd_e_late=None if mean_late is None else math.sqrt(max(rms_late**2 - mean_late**2, 0.0)),
            max_abs_e=self.max["max_abs_e"],
            rms_u=rms("int_u2", self.T),
            max_abs_u=self.max["max_abs_u"],
            rms_v=rms("int_v2", self.T),
            max_abs_v=self.max["max_abs_v"],
            peak_x=self.peak_x,
            peak_xi=self.peak_xi,
            first_violation_s=None if math.isinf(self.first_violation) else self.first_violation,
            failed_fraction=self.failed / n,
            tracked_paths=m,
            first_violation_channel=self.first_hits[0][1] if len(self.first_hits) == 1 else None,
            first_violation_bound=self.first_hits[0][0] if len(self.first_hits) == 1 else (
                "failure" if self.first_at is not None and not self.first_hits else None),
            violations_by_channel=None if self.reached is None or not self.paths else list(self.reached),
        )


def _decide(k: int, n: int, upper: float, *, level: float, confidence: float, reasons: list[str], stopped: bool,
            planned: int) -> tuple[bool, str]:
    """(verified, one-sentence reason)."""
    ok = upper <= level and not reasons and not stopped
    conf_txt = f"{100 * confidence:.4g}%"
    if reasons:
        return False, f"the scenario is infeasible ({reasons[0]}); {k} of {n} paths violate"
    if ok:
        return True, f"{k} of {n} paths violate ({conf_txt} upper bound {upper:.3g} <= {level:g})"
    if stopped:
        return False, (f"{k} of {n} paths violate; stopped early, since the {conf_txt} bound over {planned} paths "
                       f"could not reach {level:g}")
    need = cfc_torch.paths_needed(level, confidence)
    return False, f"{k} of {n} paths violate ({conf_txt} upper bound {upper:.3g} > {level:g})" + (
        f"; zero violations need at least {need} paths" if k == 0 else "")


def relook(report: VerificationReport, looks: int) -> VerificationReport:
    """The same data counted as one of `looks` Bonferroni looks: the bound at the corrected confidence."""
    conf = 1.0 - (1.0 - report.confidence) / looks
    upper = clopper_pearson_upper(report.violations, report.paths, conf)
    ok, why = _decide(report.violations, report.paths, upper, level=report.level, confidence=conf,
                      reasons=report.warnings, stopped=report.early_stopped, planned=report.paths)
    return dataclasses.replace(report, looks=looks, confidence_effective=conf, upper=upper, verified=ok, reason=why)


def structure_groups(designs: list[Design], active: list[int]) -> list[list[int]]:
    """The active candidates grouped by controller structure, in order of first appearance: each
    group runs as one population (a population shares one structure)."""
    groups: list[tuple[Any, list[int]]] = []
    for i in active:
        for variant, members in groups:
            if variant == designs[i].variant:
                members.append(i)
                break
        else:
            groups.append((designs[i].variant, [i]))
    return [members for _, members in groups]


def _simulate_call(scenario: Scenario, designs: list[Design], active: list[int], *, batches: range,
                   seeds: list[int], t_final: float, dt: float, dtype: torch.dtype, s: VerificationSettings,
                   keep: int, tag: str) -> list[dict[str, Any]]:
    """The batches of one call (`VerificationSettings.call`) for the active candidates, one
    population per controller structure, every one on the batches' noise, side by side: the
    record of each batch, cut from the call's result, that every rank folds."""
    width = [s.batch_paths(j) for j in batches]
    paths, seed = s.call_noise(batches, seeds)
    parts: list[dict[str, Any]] = [{} for _ in batches]
    engine, rerun = "", 0
    for group in structure_groups(designs, active):
        gains = [designs[i].gains for i in group]
        pop = Gains.stack(gains, kb_default=scenario.kb) if len(group) > 1 else gains[0]
        sc = designs[group[0]].scenario(scenario)
        with torch.no_grad(), warnings.catch_warnings():
            # The infeasibility (if overridden) is reported once, in the report's warnings.
            warnings.simplefilter("ignore", ScenarioWarning)
            if s.screened:
                res, n64 = simulate_screened(sc, pop, paths=paths, seed=seed, t_final=t_final, dt=dt,
                                             margin=s.screen_margin, brownian_bridge=s.brownian_bridge,
                                             compile=s.compile)
                rerun += n64
            else:
                res = cfc_torch.simulate(sc, pop, t_final=t_final, dt=dt, n_paths=paths, seed=seed, dtype=dtype,
                                         record_every=None, brownian_bridge=s.brownian_bridge, compile=s.compile)
        for b, start in enumerate(itertools.accumulate([0, *width[:-1]])):
            block = path_block(res, start, width[b])
            parts[b].update({str(i): asdict(_Part.of(block, slot if len(group) > 1 else None, keep))
                             for slot, i in enumerate(group)})
        engine = str(res.engine)
    # the call's float64 re-runs are counted on its first batch
    return [{"batch": j, "seed": seeds[j], "paths": width[b], "active": list(active), "engine": engine, "key": tag,
             "parts": parts[b], "rerun_f64": rerun if b == 0 else 0} for b, j in enumerate(batches)]


def as_designs(scenario: Scenario, candidates: list[Gains | Design]) -> list[Design]:
    """Candidates as designs: bare gains are in the scenario's own controller structure."""
    return [c if isinstance(c, Design) else Design(gains=c, variant=scenario.options.variant) for c in candidates]


class _Tally:
    """The candidates' accumulators, fed batch records in batch order, with early stopping."""

    def __init__(self, n: int, count: int, s: VerificationSettings) -> None:
        self.s = s
        self.acc = [_Accumulator(n) for _ in range(count)]
        self.active = list(range(count))
        self.stopped = [False] * count
        self.seeds: list[int] = []
        self.engine = ""
        self.rerun = 0  # paths re-run in float64 by the screen
        self.done = 0

    def fold(self, rec: dict[str, Any], where: str = "") -> None:
        """Add one batch's record (it must have run the active candidates)."""
        if rec["active"] != self.active:
            raise LedgerError(f"{where}: batch {rec['batch']} ran candidates {rec['active']}, where this verification "
                              f"runs {self.active} there; delete the file")
        for i in self.active:
            self.acc[i].fold(_Part(**rec["parts"][str(i)]))
        self.seeds.append(rec["seed"])
        self.engine = rec["engine"]
        self.rerun += rec.get("rerun_f64", 0)
        self.done += rec["paths"]
        s = self.s
        if s.early_stop:
            # Stop a candidate once even a clean remainder could not bring its bound to the level.
            for i in list(self.active):
                if clopper_pearson_upper(self.acc[i].k, s.paths, s.effective_confidence) > s.level:
                    self.active.remove(i)
                    self.stopped[i] = self.acc[i].paths < s.paths


def _rounds(tally: _Tally, s: VerificationSettings, simulate: Callable[[range, list[int]], list[dict[str, Any]]], *,
            tag: str, book: Ledger | None, group: Any, progress: Callable[[], None] | None) -> None:
    """Simulate and fold the batches the tally lacks, shared over the group's K ranks.

    A round: rank r runs the r-th of the next K calls (`VerificationSettings.call`) with the
    active candidates as they stand, and every rank folds the round's batches in order, as one
    process folds them. A batch that one process would have run with fewer candidates (early
    stopping dropped some after an earlier batch of the round), and every batch after it, is
    not folded but simulated again in the next round, since a population's results may differ
    in the last bits from those of a smaller one.
    """
    me, ranks = distributed.rank(group), distributed.world_size(group)
    n_batches = len(s.seeds())
    while len(tally.seeds) < n_batches and tally.active:
        calls = [s.call(len(tally.seeds))]
        while len(calls) < ranks and calls[-1].stop < n_batches:
            calls.append(s.call(calls[-1].stop))
        mine = simulate(calls[me], list(tally.active)) if me < len(calls) else None
        for r, recs in enumerate(distributed.gather(mine, group)):
            if not _fold_call(tally, recs, tag=tag, rank=(r, me, ranks), book=book, progress=progress):
                break


def _fold_call(tally: _Tally, recs: list[dict[str, Any]] | None, *, tag: str, rank: tuple[int, int, int],
               book: Ledger | None, progress: Callable[[], None] | None) -> bool:
    """Fold one call's records in order; False where the round stops folding (a record run with
    other candidates than the tally's active ones, or no records)."""
    if recs is None:
        return False
    for rec in recs:
        if rec["key"] != tag:
            r, me, ranks = rank
            raise distributed.RankFailure(
                f"rank {r} of {ranks} verified other candidates or settings than rank {me}: the ranks' inputs "
                "diverged (run every rank with the same command, software and kind of hardware)")
        if rec["active"] != tally.active or rec["batch"] != len(tally.seeds):
            return False
        if book is not None:
            book.append(rec)  # before the progress callback, where a Ctrl-C may land
        tally.fold(rec)
        if progress is not None:
            progress()
    return True


def _open_ledger(ledger: str | os.PathLike | None, key: dict[str, Any], role: str,
                 group: Any) -> tuple[Ledger | None, list[dict[str, Any]]]:
    """(the ledger on rank 0, else None; the records every rank replays). LedgerError on every rank."""
    folder = current_folder()
    path = ledger if ledger is not None else (path_in(folder, key) if folder is not None and role == "verify" else None)
    if path is None:
        return None, []
    book, err = None, None
    if distributed.is_main(group):
        try:
            book = Ledger.open(path, key)
        except LedgerError as exc:
            err = str(exc)
    records, err = distributed.broadcast(([] if book is None else list(book.records), err), group)
    if err is not None:
        raise LedgerError(err)
    return book, records


#: The least work (path-steps) of a verification for which the thread probe runs (~10 s on one core).
PROBE_MIN_PATH_STEPS = 5e7


def _choose_threads(scenario: Scenario, designs: list[Design], s: VerificationSettings, seeds: list[int], left: int,
                    t_final: float, dt: float, group: Any) -> tuple[int, dict[str, float] | None]:
    """(intra-op threads for the batches, the probe's seconds per count or None): settings.threads
    if given; else, with two or more batches left, one process and at least PROBE_MIN_PATH_STEPS
    of work, one thread per core but one, the core left to the seeded noise's background draw:
    on two cores 1 thread (measured: 62.5 s against 69.9 s with two threads and 75.3 s with the
    faster of 1 and 2 on a 300-step probe, which sees no background draw; docs/performance.md),
    on more the faster of 1 and cores − 1 on 300 steps of the first call's first population
    (tuning.threads); else the process's own setting."""
    if s.threads is not None:
        return s.threads, None
    cores = available_cores()
    work = s.paths * float(t_final) / float(dt)  # path-steps: a probe pays only where the phase takes a while
    if left < 2 or cores < 2 or work < PROBE_MIN_PATH_STEPS or distributed.world_size(group) > 1:
        return torch.get_num_threads(), None
    most = cores - 1  # one core draws the next block of noise while the others compute
    if most < 2:
        return 1, None
    first = structure_groups(designs, list(range(len(designs))))[0]
    gains = [designs[i].gains for i in first]
    pop = Gains.stack(gains, kb_default=scenario.kb) if len(first) > 1 else gains[0]
    sc = designs[first[0]].scenario(scenario)
    dtype = torch.float32 if s.screened or s.dtype == "float32" else torch.float64
    horizon = min(float(t_final), 300 * float(dt))
    paths, seed = s.call_noise(s.call(0), seeds)  # the size of the calls the phase makes

    def run() -> None:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", ScenarioWarning)
            cfc_torch.simulate(sc, pop, t_final=horizon, dt=dt, n_paths=paths, seed=seed,
                               dtype=dtype, record_every=None, compile=s.compile)

    best, times = probe_threads(run, (1, most))
    return best, {str(k): v for k, v in times.items()}


def verify_population(
    scenario: Scenario,
    candidates: list[Gains | Design],
    settings: VerificationSettings = VerificationSettings(),
    *,
    progress: Callable[[int, int], None] | None = None,
    group: Any = None,
    ledger: str | os.PathLike | None = None,
) -> list[VerificationReport]:
    """Verify several candidates on the same held-out noise (one population per batch).

    Args:
        scenario: the scenario (refused if infeasible unless settings.allow_infeasible).
        candidates: gains without population dimension (in the scenario's controller
            structure), or `cfc_torch.Design`s (gains with their own structure): candidates of
            one structure run as one population, every structure on the same noise.
        settings: see VerificationSettings.
        progress: called as progress(paths_done, paths_total) after each batch.
        group: a torch.distributed process group to share the batches with (None: the default
            group when torchrun launched the process, else this process alone). Rank r
            simulates batches r, r + K, ... of each round of K; every rank folds all of them
            in batch order, so every rank returns the reports one process returns, to the bit.
        ledger: a file that keeps the finished batches (tuning.ledger): batches already in it
            are folded from it, not simulated; new ones are appended (by rank 0). None: no
            ledger, unless a `tuning.ledger.ledgers_in` block is active and role is "verify".

    Returns:
        One VerificationReport per candidate, in order. Raises LedgerError for a ledger of
        another verification, tuning.distributed.RankFailure if another rank fails.
    """
    s = settings
    t_final = scenario.t_final if s.t_final is None else s.t_final
    dt = scenario.dt if s.dt is None else s.dt
    reasons = check_feasible(scenario, t_final, s.allow_infeasible)
    if not candidates:
        raise ValueError("verify_population needs at least one candidate")
    dtype = torch.float64 if s.dtype == "float64" else torch.float32
    conf = s.effective_confidence
    designs = as_designs(scenario, candidates)
    key = verification_key(scenario, designs, s, t_final=t_final, dt=dt)
    tag = key_id(key)
    book, replay = _open_ledger(ledger, key, s.role, group)
    tally = _Tally(scenario.n, len(candidates), s)
    # worst ratios per batch that `tail`, the top 10 and the CVaR can need (the overall top k lies
    # within the batches' top k)
    keep = max(10, cfc_torch.stats.tail_k(s.paths) + 1,
               0 if s.cvar_beta is None else math.ceil((1.0 - s.cvar_beta) * s.paths))
    seeds = s.seeds()
    t0 = time.perf_counter()
    for rec in replay:
        tally.fold(rec, where=f"ledger {book.path if book is not None else ledger}")
    if progress is not None:
        progress(tally.done, s.paths)  # 0, or where the ledger stopped

    def simulate(batches: range, active: list[int]) -> list[dict[str, Any]]:
        return _simulate_call(scenario, designs, active, batches=batches, seeds=seeds, t_final=t_final, dt=dt,
                              dtype=dtype, s=s, keep=keep, tag=tag)

    threads, probe = _choose_threads(scenario, designs, s, seeds, len(seeds) - len(tally.seeds), t_final, dt, group)
    with intra_op_threads(threads):
        _rounds(tally, s, simulate, tag=tag, book=book, group=group,
                progress=None if progress is None else lambda: progress(tally.done, s.paths))
    acc, stopped, seeds_used, engine = tally.acc, tally.stopped, tally.seeds, tally.engine
    if s.role == "verify":  # the first hit of an earliest violating path that reached several bounds
        for i, a in enumerate(acc):
            if a.first_at is not None and len(a.first_hits) > 1:
                b, m = a.first_at
                a.first_hits = _first_hit(scenario, designs[i], seed=seeds_used[b],
                                          paths=min(s.batch, s.paths - b * s.batch), index=m,
                                          t_first=a.first_violation, dt=dt, total=t_final)
    wall = time.perf_counter() - t0
    out = []
    for i, a in enumerate(acc):
        upper = clopper_pearson_upper(a.k, a.paths, conf)
        ok, why = _decide(a.k, a.paths, upper, level=s.level, confidence=conf, reasons=reasons, stopped=stopped[i],
                          planned=s.paths)
        out.append(VerificationReport(
            verified=ok, paths=a.paths, violations=a.k, failed=a.failed, violation_fraction=a.k / max(a.paths, 1),
            upper=upper, level=s.level, confidence=s.confidence, confidence_effective=conf, looks=s.looks, reason=why,
            metrics=a.metrics(), bridge_expected_extra=a.bridge, seeds=list(seeds_used[: math.ceil(a.paths / s.batch)]),
            batch=s.batch, t_final=float(t_final), dt=float(dt), dtype=s.dtype, role=s.role, early_stopped=stopped[i],
            warnings=list(reasons), wall_s=wall, engine=engine, tail_probability=a.tail(), worst_ratios=a.top(10),
            worst_ratio_cvar=a.cvar(s.cvar_beta), precision="screened" if s.screened else "exact",
            float64_reruns=tally.rerun,
            rerun_pass_probability=cfc_torch.pass_probability(a.k, a.paths, a.paths, s.level, s.confidence)
            if a.paths else None, threads=threads, thread_probe=probe,
        ))
    return out


def _first_hit(scenario: Scenario, design: Design, *, seed: int, paths: int, index: int, t_first: float, dt: float,
               total: float) -> list[list[Any]]:
    """[[bound, channel]] of the first bound that path `index` of the batch (seed, paths) reached,
    from a float64 re-run of that path alone up to its first violation, every step recorded."""
    steps = min(round(total / dt), math.floor(t_first / dt + 0.5) + 1)
    sc = design.scenario(scenario)
    with cfc_torch.noise.NoiseStream(paths, sc.plant.r, seed, dtype=torch.float64, device="cpu") as stream:
        noise = torch.cat([stream.take(min(cfc_torch.noise.BLOCK, steps - k))[:, index: index + 1]
                           for k in range(0, steps, cfc_torch.noise.BLOCK)])
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioWarning)
        res = cfc_torch.simulate(sc, design.gains, t_final=steps * dt, dt=dt, noise=noise, record_every=1)
    t = res.t.to(torch.float64)
    kb = (design.gains.kb if design.gains.kb is not None else sc.kb).value(t).to(torch.float64)
    rx = res.x[:, 0].abs().to(torch.float64) / sc.kc.value(t).to(torch.float64)  # (T', n)
    rxi = res.xi[:, 0].abs().to(torch.float64) / kb
    hit = (rx >= 1.0) | (rxi >= 1.0)
    rows = hit.any(dim=1).nonzero()
    if not rows.numel():
        return []
    k = int(rows[0])
    ratio = torch.where(rx[k] >= rxi[k], rx[k], rxi[k])
    c = int(torch.argmax(torch.where(hit[k], ratio, torch.zeros_like(ratio))))
    return [["kc" if bool(rx[k, c] >= 1.0) else "kb", c + 1]]


def verify(scenario: Scenario, gains: Gains | Design, settings: VerificationSettings = VerificationSettings(), *,
           progress: Callable[[int, int], None] | None = None, group: Any = None,
           ledger: str | os.PathLike | None = None) -> VerificationReport:
    """Verify one candidate (see verify_population)."""
    if (gains.gains if isinstance(gains, Design) else gains).population is not None:
        raise ValueError("verify takes one candidate; use verify_population for several")
    return verify_population(scenario, [gains], settings, progress=progress, group=group, ledger=ledger)[0]
