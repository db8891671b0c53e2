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

import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

import cfc_torch
from cfc_torch import Gains, InfeasibleScenarioError, Scenario, ScenarioWarning, clopper_pearson_upper

from .seeds import seed_for

__all__ = ["VerificationReport", "VerificationSettings", "check_feasible", "relook", "verify", "verify_population"]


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
        batch: paths per simulate call.
        level: the largest acceptable violation probability (upper bound must be <= level).
        confidence: of the one-sided Clopper-Pearson bound.
        looks: number of candidates tested in sequence for one claim (Bonferroni); 1 normally.
        t_final, dt: horizon and step (None: the scenario's, 30 s and 1e-3 s for the presets).
        dtype: "float64" (default: the reference scheme; measured to cost about the same as
            float32 here, where per-op overhead dominates) or "float32".
        seed: the run seed; batch j uses seed_for(seed, role, j).
        role: "verify" (held-out, default) or "check" (the tuner's selection batches).
        brownian_bridge: also estimate crossings between grid points (reported, not counted:
            SPEC §6 counts violations at the steps).
        early_stop: stop a candidate once its bound can no longer reach the level.
        allow_infeasible: run on an infeasible scenario (never verified there).
        compile: use simulate's fused path (compile=True).
        cvar_beta: if set, the report's worst_ratio_cvar is the CVaR at this level β of the
            per-path worst ratios (the mean of the worst (1 − β) share; the tuner's risk constraint).
    """

    paths: int = 3000
    batch: int = 1000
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

    def __post_init__(self) -> None:
        if self.cvar_beta is not None and not (0.0 < self.cvar_beta < 1.0):
            raise ValueError(f"VerificationSettings.cvar_beta = {self.cvar_beta!r}; give a level in (0, 1) or None")
        for name in ("paths", "batch", "looks"):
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
    def effective_confidence(self) -> float:
        return 1.0 - (1.0 - self.confidence) / self.looks

    def seeds(self) -> list[int]:
        return [seed_for(self.seed, self.role, j) for j in range(math.ceil(self.paths / self.batch))]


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
        metrics: SPEC §6 metrics: rms_e, rms_e_late, rms_u, rms_v over the paths that did not
            fail (`tracked_paths` of them; None if every path failed), max_abs_e, max_abs_u,
            max_abs_v, peak_x, peak_xi (per channel, max over paths), first_violation_s,
            failed_fraction.
        bridge_expected_extra: expected grid-missed crossings (Brownian bridge) or None.
        seeds, batch, t_final, dt, dtype, role: how the noise was drawn (reproducible).
        early_stopped, warnings, wall_s, engine (simulate's code path: "eager", "compiled", ...).
        tail_probability: cfc_torch.tail_exceedance of the per-path worst ratios (max over
            channels of |x_i|/kc_i and |ξ_i|/kb_i): an extrapolated P(violation) that the tuner
            uses to select candidates; not part of the claim. None with fewer than 100 paths.
        worst_ratios: the 10 largest per-path worst ratios, largest first.
        worst_ratio_cvar: the CVaR of the per-path worst ratios at settings.cvar_beta (else None).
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
    metrics: dict[str, Any]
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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VerificationReport:
        return cls(**data)

    def line(self) -> str:
        """One human line, e.g. 'VERIFIED: 0 of 3000 paths violate (95% upper bound 9.98e-04 <= 1e-03)'."""
        head = "VERIFIED" if self.verified else "NOT VERIFIED"
        return f"{head}: {self.reason}"


class _Accumulator:
    """Running per-candidate sums over batches."""

    def __init__(self, n: int) -> None:
        self.paths = 0
        self.k = 0
        self.failed = 0
        self.sums = {"int_e2": 0.0, "int_e2_late": 0.0, "int_u2": 0.0, "int_v2": 0.0}
        self.max = {"max_abs_e": 0.0, "max_abs_u": 0.0, "max_abs_v": 0.0}
        self.peak_x = [0.0] * n
        self.peak_xi = [0.0] * n
        self.first_violation = math.inf
        self.tracked = 0
        self.worst: list[torch.Tensor] = []  # per path: max over channels of |x|/kc and |ξ|/kb
        self.bridge = None
        self.T = 0.0
        self.Tl = 0.0

    def add(self, res: cfc_torch.Result, i: int | None) -> None:
        def sel(t: torch.Tensor) -> torch.Tensor:
            return t if i is None else t[i]

        viol = sel(res.violated)
        self.paths += viol.numel()
        self.k += int(viol.sum())
        self.failed += int(sel(res.failed).sum())
        # Tracking and effort over the paths that did not fail (a failed path's integrals stop
        # at its failure time), like Result.metrics.
        ok = ~sel(res.failed)
        self.tracked += int(ok.sum())
        for name in self.sums:
            v = sel(getattr(res, name)).to(torch.float64)
            self.sums[name] += float(torch.where(ok, v, torch.zeros_like(v)).sum())
        worst = torch.maximum(sel(res.peak_x).max(dim=-1).values, sel(res.peak_xi).max(dim=-1).values)
        self.worst.append(worst.detach().to(torch.float64).flatten().cpu())
        for name in self.max:
            self.max[name] = max(self.max[name], float(sel(getattr(res, name)).max()))
        px = sel(res.peak_x).max(dim=0).values.tolist()
        pxi = sel(res.peak_xi).max(dim=0).values.tolist()
        self.peak_x = [max(a, b) for a, b in zip(self.peak_x, px, strict=True)]
        self.peak_xi = [max(a, b) for a, b in zip(self.peak_xi, pxi, strict=True)]
        self.first_violation = min(self.first_violation, float(sel(res.t_violated).min()))
        if res.bridge_crossing is not None:
            bc = sel(res.bridge_crossing)
            extra = float(torch.where(viol, torch.zeros_like(bc), bc).sum())
            self.bridge = extra + (self.bridge or 0.0)
        self.T = res.steps * res.dt
        self.Tl = res.late_duration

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
        hits = int(sum(int((w >= 1.0).sum()) for w in self.worst))
        # Every ratio at or beyond the bound, too: past k of them their count is the estimate.
        return cfc_torch.tail_exceedance(self.top(max(k + 1, hits)), self.paths, k=k)

    def metrics(self) -> dict[str, Any]:
        n = max(self.paths, 1)
        m = self.tracked

        def rms(name: str, duration: float) -> float | None:  # None: every path failed
            return math.sqrt(self.sums[name] / (m * duration)) if m else None

        return {
            "rms_e": rms("int_e2", self.T),
            "rms_e_late": rms("int_e2_late", self.Tl),
            "max_abs_e": self.max["max_abs_e"],
            "rms_u": rms("int_u2", self.T),
            "max_abs_u": self.max["max_abs_u"],
            "rms_v": rms("int_v2", self.T),
            "max_abs_v": self.max["max_abs_v"],
            "peak_x": self.peak_x,
            "peak_xi": self.peak_xi,
            "first_violation_s": None if math.isinf(self.first_violation) else self.first_violation,
            "failed_fraction": self.failed / n,
            "tracked_paths": m,
        }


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


def verify_population(
    scenario: Scenario,
    candidates: list[Gains],
    settings: VerificationSettings = VerificationSettings(),
    *,
    progress: Callable[[int, int], None] | None = None,
) -> list[VerificationReport]:
    """Verify several candidates on the same held-out noise (one population per batch).

    Args:
        scenario: the scenario (refused if infeasible unless settings.allow_infeasible).
        candidates: gains without population dimension.
        settings: see VerificationSettings.
        progress: called as progress(paths_done, paths_total) after each batch.

    Returns:
        One VerificationReport per candidate, in order.
    """
    s = settings
    t_final = scenario.t_final if s.t_final is None else s.t_final
    dt = scenario.dt if s.dt is None else s.dt
    reasons = check_feasible(scenario, t_final, s.allow_infeasible)
    if not candidates:
        raise ValueError("verify_population needs at least one candidate")
    dtype = torch.float64 if s.dtype == "float64" else torch.float32
    conf = s.effective_confidence
    acc = [_Accumulator(scenario.n) for _ in candidates]
    active = list(range(len(candidates)))
    stopped = [False] * len(candidates)
    seeds_used: list[int] = []
    engine = ""
    t0 = time.perf_counter()
    done = 0
    if progress is not None:
        progress(0, s.paths)
    for j, noise_seed in enumerate(s.seeds()):
        m = min(s.batch, s.paths - j * s.batch)
        if not active:
            break
        pop = (Gains.stack([candidates[i] for i in active], kb_default=scenario.kb) if len(active) > 1
               else candidates[active[0]])
        with torch.no_grad(), warnings.catch_warnings():
            # The infeasibility (if overridden) is reported once, in the report's warnings.
            warnings.simplefilter("ignore", ScenarioWarning)
            res = cfc_torch.simulate(scenario, pop, t_final=t_final, dt=dt, n_paths=m, seed=noise_seed, dtype=dtype,
                                     record_every=None, brownian_bridge=s.brownian_bridge,
                                     compile=s.compile)
        seeds_used.append(noise_seed)
        engine = str(res.engine)
        for slot, i in enumerate(active):
            acc[i].add(res, slot if len(active) > 1 else None)
        done += m
        if progress is not None:
            progress(done, s.paths)
        if s.early_stop:
            # Stop a candidate once even a clean remainder could not bring its bound to the level.
            for i in list(active):
                if clopper_pearson_upper(acc[i].k, s.paths, conf) > s.level:
                    active.remove(i)
                    stopped[i] = acc[i].paths < s.paths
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
            worst_ratio_cvar=a.cvar(s.cvar_beta),
        ))
    return out


def verify(scenario: Scenario, gains: Gains, settings: VerificationSettings = VerificationSettings(), *,
           progress: Callable[[int, int], None] | None = None) -> VerificationReport:
    """Verify one candidate (see verify_population)."""
    if gains.population is not None:
        raise ValueError("verify takes one candidate; use verify_population for several")
    return verify_population(scenario, [gains], settings, progress=progress)[0]
