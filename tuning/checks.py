"""Checks: candidates on the check batch, the pass rule, and which candidate is better.

A check runs candidates on the *check* batch (noise seeds of the "check" role, the
verification horizon, the same paths every time, so checks compare candidates on common
noise; tuning.seeds keeps them apart from the held-out verification seeds). A candidate
*passes* when the scenario raised no warning and its estimated violation probability p̂ (the
report's tail_probability, from the per-path worst ratios, violating paths included) says a
claim would survive:

- with `TunerSettings.claim_power` (default 0.95, `ClaimRule`): when the predicted probability
  that a held-out verification of the configured size passes, at p̂ spread by the estimator's
  measured scatter, is at least the power (for 12,000 paths at 1e-3 and 95 %: p̂ ≲ 2e-4);
- without it, when p̂ <= `TunerSettings.check_tail_level`, and without that level too, or on
  checks under 100 paths (no estimate), when no check path violates.

Passing beats failing; among passing candidates the lower performance score (tracking +
effort) wins; among failing ones the smaller risk.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy

from cfc_torch import Gains, Scenario
from cfc_torch.stats import TAIL_LOG10_SPREAD, max_violations, pass_probability_at_rate

from .cost import CostWeights
from .settings import TunerSettings
from .verify import VerificationReport, VerificationSettings, verify_population

__all__ = ["CheckEntry", "ClaimRule", "better", "check_candidates", "check_entries", "check_entry", "choose_start", "report_score"]


@dataclass(frozen=True, kw_only=True)
class CheckEntry:
    """One candidate's check.

    Attributes:
        passed: the pass rule (module docstring).
        violations, paths: violating check paths, of paths.
        score: performance cost from the check's metrics (`report_score`); inf if every path failed.
        rms_e_late: tracking over the late half (None if every path failed).
        peak: the largest worst ratio over the check paths (max_i of peak |x_i|/kc_i, |ξ_i|/kb_i).
        tail: the estimated violation probability (None under 100 paths).
        cvar: the CVaR of the per-path worst ratio at the risk constraint's β (None unless asked).
        first_violation_s: the earliest violation time (None if none).
        power: under a claim rule, the predicted probability that the held-out verification
            passes (`ClaimRule.predicted`); None otherwise.
    """

    passed: bool
    violations: int
    paths: int
    score: float
    rms_e_late: float | None
    peak: float
    tail: float | None = None
    cvar: float | None = None
    first_violation_s: float | None = None
    power: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CheckEntry:
        return cls(**data)

    def record(self) -> dict[str, Any]:
        """The entry as flat history columns (check_passed, check_violations, ...)."""
        return {f"check_{k}": v for k, v in self.to_dict().items() if k != "first_violation_s"}

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> CheckEntry:
        """The entry of a history record that carries a check (its check_* columns, as `record` writes them)."""
        names = {f.name for f in fields(cls)}
        return cls.from_dict({k[len("check_"):]: v for k, v in record.items()
                              if k.startswith("check_") and k[len("check_"):] in names})


def report_score(report: VerificationReport, weights: CostWeights) -> float:
    """The performance cost (tuning.cost.performance) from a report's metrics."""
    m = report.metrics
    if m.rms_e_late is None:  # every path failed
        return math.inf
    return weights.tracking_late * m.rms_e_late**2 + weights.tracking * m.rms_e**2 + weights.effort * m.rms_u**2


def check_candidates(scenario: Scenario, candidates: list[Gains], *, settings: TunerSettings,
                     verification: VerificationSettings) -> list[VerificationReport]:
    """Run candidates on the check batch (role "check", full verification horizon, same seeds each time)."""
    vs = replace(verification, paths=settings.check_paths, batch=min(settings.check_paths, verification.batch),
                 role="check", seed=settings.seed, looks=1, early_stop=False, brownian_bridge=False,
                 allow_infeasible=settings.allow_infeasible, compile=settings.compile or verification.compile,
                 cvar_beta=None if settings.risk is None else settings.risk.beta)
    return verify_population(scenario, candidates, vs)


@dataclass(frozen=True, kw_only=True)
class ClaimRule:
    """Pass a check when a held-out verification of the configured size is predicted to pass.

    Attributes:
        power: the least predicted pass probability (`TunerSettings.claim_power`).
        paths, level, confidence: the held-out verification the claim will face.
        spread: the estimator's scatter, the standard deviation of log10(estimate / truth)
            over check batches (cfc_torch.stats.TAIL_LOG10_SPREAD, measured by
            benchmarks/risk_calibration.py).
    """

    power: float
    paths: int
    level: float
    confidence: float
    spread: float = TAIL_LOG10_SPREAD

    def predicted(self, tail: float) -> float:
        """E[P(the verification passes | rate p)] for p = tail · 10^(spread·Z), Z standard normal
        (Gauss-Hermite quadrature, 20 nodes): the pass probability with the estimate's uncertainty."""
        if tail <= 0.0:
            return 1.0
        total = 0.0
        for z, w in _HERMITE:
            p = min(1.0, tail * 10.0 ** (self.spread * math.sqrt(2.0) * z))
            total += w * pass_probability_at_rate(p, self.paths, self.level, self.confidence)
        return total / math.sqrt(math.pi)

    @classmethod
    def of(cls, settings: TunerSettings, verification: VerificationSettings) -> ClaimRule | None:
        """The rule of a tuning run: None without settings.claim_power, and None when the configured
        verification cannot pass at all (too few paths for its level: cfc_torch.paths_needed), where
        the check_tail_level rule decides instead."""
        if settings.claim_power is None or max_violations(verification.paths, verification.level,
                                                           verification.confidence) < 0:
            return None
        return cls(power=settings.claim_power, paths=verification.paths, level=verification.level,
                   confidence=verification.confidence)


# Gauss-Hermite nodes and weights (∫ e^{-x²} f(x) dx ≈ Σ w f(x)), 20 points, from numpy's hermgauss.
_HERMITE = tuple(zip(*(a.tolist() for a in numpy.polynomial.hermite.hermgauss(20)), strict=True))


def check_entry(report: VerificationReport, weights: CostWeights, tail_level: float | None = None,
                claim: ClaimRule | None = None) -> CheckEntry:
    """One check's entry under the pass rule (module docstring): `claim` if given, else `tail_level`."""
    tail = report.tail_probability
    power = None
    if claim is not None and tail is not None:
        power = claim.predicted(tail)
        ok = power >= claim.power
    else:
        ok = report.violations == 0 if tail_level is None or tail is None else tail <= tail_level
    return CheckEntry(
        passed=ok and not report.warnings, violations=report.violations, paths=report.paths,
        score=report_score(report, weights), rms_e_late=report.metrics["rms_e_late"],
        peak=max(report.metrics["peak_x"] + report.metrics["peak_xi"]), tail=tail,
        cvar=report.worst_ratio_cvar, first_violation_s=report.metrics["first_violation_s"], power=power,
    )


def check_entries(scenario: Scenario, candidates: list[Gains], *, settings: TunerSettings, weights: CostWeights,
                  verification: VerificationSettings) -> list[CheckEntry]:
    """`check_candidates`, each report turned into its `check_entry` under the run's pass rule."""
    reports = check_candidates(scenario, candidates, settings=settings, verification=verification)
    claim = ClaimRule.of(settings, verification)
    return [check_entry(r, weights, settings.check_tail_level, claim) for r in reports]


def better(entry: CheckEntry, best: CheckEntry | None) -> bool:
    """Passing beats failing. Among passing candidates the lower performance score wins; among
    failing ones the lower estimated violation probability (tail), then fewer violating check
    paths, then the larger margin (lower worst peak |x|/kc, |ξ|/kb): the candidate most likely
    to pass the held-out verification."""
    if best is None:
        return True
    if entry.passed != best.passed:
        return entry.passed
    if entry.passed:
        return entry.score < best.score

    def risk(e: CheckEntry) -> tuple[float, float, float]:
        return (math.inf if e.tail is None else e.tail, e.violations, e.peak)

    return risk(entry) < risk(best)


def choose_start(scenario: Scenario, candidates: dict[str, Gains], *, settings: TunerSettings,
                 weights: CostWeights = CostWeights(), verification: VerificationSettings = VerificationSettings(),
                 ) -> tuple[str, dict[str, CheckEntry]]:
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
