"""Checks: candidates on the check batch, the pass rule, and which candidate is better.

A check runs candidates on the *check* batch (noise seeds of the "check" role, the
verification horizon, the same paths every time, so checks compare candidates on common
noise; tuning.seeds keeps them apart from the held-out verification seeds). A candidate
*passes* when the scenario raised no warning and the estimated probability that a path
violates (cfc_torch.tail_exceedance of the per-path worst ratios, violating paths included)
is at most `TunerSettings.check_tail_level`; without a level, or on checks under 100 paths
(no estimate), when no check path violates. Passing beats failing; among passing candidates
the lower performance score (tracking + effort) wins; among failing ones the smaller risk.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from cfc_torch import Gains, Scenario

from .cost import CostWeights
from .settings import TunerSettings
from .verify import VerificationReport, VerificationSettings, verify_population

__all__ = ["CheckEntry", "better", "check_candidates", "check_entries", "check_entry", "choose_start", "report_score"]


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
    if m["rms_e_late"] is None:  # every path failed
        return math.inf
    return weights.tracking_late * m["rms_e_late"] ** 2 + weights.tracking * m["rms_e"] ** 2 + weights.effort * m[
        "rms_u"] ** 2


def check_candidates(scenario: Scenario, candidates: list[Gains], *, settings: TunerSettings,
                     verification: VerificationSettings) -> list[VerificationReport]:
    """Run candidates on the check batch (role "check", full verification horizon, same seeds each time)."""
    vs = replace(verification, paths=settings.check_paths, batch=min(settings.check_paths, verification.batch),
                 role="check", seed=settings.seed, looks=1, early_stop=False, brownian_bridge=False,
                 allow_infeasible=settings.allow_infeasible, compile=settings.compile or verification.compile,
                 cvar_beta=None if settings.risk is None else settings.risk.beta)
    return verify_population(scenario, candidates, vs)


def check_entry(report: VerificationReport, weights: CostWeights, tail_level: float | None = None) -> CheckEntry:
    """One check's entry under the pass rule (module docstring) at `tail_level`."""
    tail = report.tail_probability
    ok = report.violations == 0 if tail_level is None or tail is None else tail <= tail_level
    return CheckEntry(
        passed=ok and not report.warnings, violations=report.violations, paths=report.paths,
        score=report_score(report, weights), rms_e_late=report.metrics["rms_e_late"],
        peak=max(report.metrics["peak_x"] + report.metrics["peak_xi"]), tail=tail,
        cvar=report.worst_ratio_cvar, first_violation_s=report.metrics["first_violation_s"],
    )


def check_entries(scenario: Scenario, candidates: list[Gains], *, settings: TunerSettings, weights: CostWeights,
                  verification: VerificationSettings) -> list[CheckEntry]:
    """`check_candidates`, each report turned into its `check_entry` under settings.check_tail_level."""
    reports = check_candidates(scenario, candidates, settings=settings, verification=verification)
    return [check_entry(r, weights, settings.check_tail_level) for r in reports]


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
