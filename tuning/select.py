"""The claim: the tuned design verified on held-out noise, with the start as a fallback, family-wise at one level.

Held-out verification (tuning.verify) tests "this design's violation probability exceeds the
level" and rejects it when the one-sided Clopper-Pearson bound is at most the level. When the
tuned design may be replaced by the start (the start passed its check), two designs can be
returned called verified, and testing each at the full level would let the chance of
returning an unsafe design called verified grow to about twice the level's error. We use a
fixed-sequence test (Maurer, Hothorn & Lehmacher 1995): the order is fixed before any
held-out noise is seen, the start first (it passed its check, so it is the likelier to
verify), then the tuned design, each at the full confidence, and the sequence stops at the
first design that does not verify. Whatever is returned, the family-wise error stays within
1 − confidence, and neither claim pays a Bonferroni penalty in paths. If the start does not
verify, no claim is made for the tuned design either (its own bound is still reported).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

from cfc_torch import Gains, Scenario

from .checks import report_score
from .cost import CostWeights
from .records import Source, SourceKind
from .verify import VerificationReport, VerificationSettings, verify_population

__all__ = ["FinalOutcome", "fixed_sequence", "select_and_verify"]


@dataclass
class FinalOutcome:
    """The held-out verification of the selected gains.

    Attributes:
        gains: what to return (the tuned candidate, or the start as a fallback).
        source: where it came from (an iteration, the start, the start as a fallback, ...).
        report: its verification report (the claim).
        table: {name: report} of every candidate run on the same held-out noise (tuned, paper,
            start, baselines) for the comparison table; the reference rows are not claims.
    """

    gains: Gains
    source: Source
    report: VerificationReport
    table: dict[str, VerificationReport] = field(default_factory=dict)


def fixed_sequence(start_verified: bool, tuned_verified: bool, tuned_worse: bool) -> tuple[str, bool]:
    """(which design to return, whether it is verified) under the fixed-sequence test.

    The start is tested first: if it does not verify, the sequence stops and the tuned design is
    returned without a claim. Otherwise the tuned design is returned if it verifies and scores no
    worse than the start, else the start.
    """
    if not start_verified:
        return "tuned", False
    if tuned_verified and not tuned_worse:
        return "tuned", True
    return "start", True


def select_and_verify(
    scenario: Scenario,
    selected: Gains,
    *,
    source: Source | str,
    start: Gains | None,
    start_passed_check: bool,
    references: dict[str, Gains],
    verification: VerificationSettings,
    weights: CostWeights = CostWeights(),
    progress: Callable[[int, int], None] | None = None,
) -> FinalOutcome:
    """Verify the selected gains on held-out noise, with the references on the same noise.

    With a fallback possible (a start that passed its check, other than the selected gains),
    the claim follows `fixed_sequence`; otherwise the selected gains are the one claim. `source`
    says where the selected gains came from (a `tuning.records.Source`, or its text).
    """
    source = Source.parse(source)
    names = ["tuned"] + [k for k in references if k != "tuned"]
    cands = [selected] + [references[k] for k in names[1:]]
    start_name = next((k for k in names[1:] if references[k] is start), None)  # e.g. start = paper gains
    if start is not None and start_name is None:
        names.append("start")
        cands.append(start)
        start_name = "start"
    reports = dict(zip(names, verify_population(scenario, cands, verification, progress=progress), strict=True))
    rep = reports["tuned"]
    if start is None or not start_passed_check or source.kind is SourceKind.START:
        return FinalOutcome(gains=selected, source=source, report=rep, table=reports)
    start_rep = reports[start_name]
    worse = report_score(rep, weights) > report_score(start_rep, weights)
    pick, verified = fixed_sequence(start_rep.verified, rep.verified, worse)
    if pick == "start":
        why = "tuned gains failed held-out verification" if not rep.verified else "tuned gains scored worse than the start"
        return FinalOutcome(gains=start, source=Source.fallback(why), report=start_rep, table=reports)
    if not verified and rep.verified:
        rep = dataclasses.replace(rep, verified=False, reason=(
            f"{rep.reason}; not claimed: the fixed-sequence test stops at the start, which was tested first "
            f"and did not verify ({start_rep.violations} of {start_rep.paths} paths violate)"))
    return FinalOutcome(gains=selected, source=source, report=rep, table=reports)
