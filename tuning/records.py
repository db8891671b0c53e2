"""Typed records of a tuning run: what the modules hand each other, and what the files hold.

Modules pass these records; the files (gains.json, history.csv, checkpoint.pt, the JSON of
the benchmarks) hold their dict forms, written by ``to_dict`` and read by ``from_dict``:

- `Source`: where a candidate came from ("start", "iteration 17", a frontier check, the start
  as a fallback, a random-search candidate), its kind decided when it is made;
- `Stopped` and `StopReason`: why the tuning loop ended;
- `IterationRecord`: one iteration of the tuner, with its check (`tuning.checks.CheckEntry`)
  when the iterate was checked; `FrontierCheck`: one check of the frontier bisection;
- `FailedIterate`: a checked iterate that failed (the bisection's far end); `FrontierBracket`
  or `FrontierSkipped`: the bisection's bracket, or why there is none;
- `VerificationMetrics`: the SPEC §6 metrics of a held-out verification (`tuning.verify`);
- `ScreenedCandidate` and `CandidateCheck`: a random-search candidate on the minibatch, and the
  check of a shortlisted one; `RandomSearchRecord`: the random search's pick and bookkeeping,
  one field list for its result (`tuning.random_search.RandomSearchResult`) and
  `RandomSearchState`, the same as checkpointed;
- `MethodCheck`: one check of a tuner's or a baseline's run (`tuning.baselines.MethodRun`);
- `RunArtifact`: the content of gains.json (``"format": ARTIFACT_FORMAT``);
- `PhaseNote`: what a phase of a job is about to do and how long it expects to take.

A history record, a frontier check, the verification metrics, a screened candidate, a
candidate's check and a method's check also read as mappings of their flat columns (``record["cost"]``, ``metrics["rms_e_late"]``), the names the files use.

Records read from older files give back the dict they were read from: a file that lacks a key
of today's form, or orders its keys otherwise, is written back with its own keys in its own
order (``layout``), and keys this version does not know are kept (``extra``). A file of a
newer format than this version reads is refused (`file_format`).
"""

from __future__ import annotations

import copy
import enum
import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import torch

if TYPE_CHECKING:
    from .checks import CheckEntry
    from .verify import VerificationReport

__all__ = [
    "ARTIFACT_FORMAT",
    "CHECKPOINT_FORMAT",
    "CandidateCheck",
    "ComparisonColumn",
    "FailedIterate",
    "FrontierBracket",
    "FrontierCheck",
    "FrontierSkipped",
    "IterationRecord",
    "MethodCheck",
    "PhaseNote",
    "RandomSearchRecord",
    "RandomSearchState",
    "RunArtifact",
    "ScreenedCandidate",
    "Source",
    "SourceKind",
    "StopReason",
    "Stopped",
    "VerificationMetrics",
    "file_format",
    "frontier_from_dict",
]

#: The format number of gains.json (`RunArtifact`); files without one are of format 0.
ARTIFACT_FORMAT = 1
#: The format number of checkpoint.pt (`tuning.run.JobState`); checkpoints without one are of format 0.
CHECKPOINT_FORMAT = 1


def file_format(data: Mapping[str, Any], newest: int, what: str, fix: str,
                error: type[Exception] = ValueError) -> int:
    """The format number of a file's dict ("format"; 0 where it has none).

    Refused with `error` where it is no int or newer than `newest`: the message is `what` with
    ``{fmt}`` the number as written (e.g. "gains.json format {fmt} is"), then "newer than this
    version reads (newest); " and `fix`.
    """
    fmt = data.get("format", 0)
    if not isinstance(fmt, int) or fmt > newest:
        raise error(f"{what.format(fmt=repr(fmt))} newer than this version reads ({newest}); {fix}")
    return fmt


def _entry_type() -> type[CheckEntry]:
    from .checks import CheckEntry  # tuning.checks imports tuning.verify, which imports this module

    return CheckEntry


def _as_read(canonical: dict[str, Any], layout: tuple[str, ...]) -> dict[str, Any]:
    """The canonical dict, or, for a record read from a file whose keys differ, the file's keys in its order."""
    if not layout:
        return canonical
    return {k: canonical[k] for k in layout if k in canonical}


def _layout(data: Mapping[str, Any], canonical: dict[str, Any]) -> tuple[str, ...]:
    keys = tuple(data)
    return () if keys == tuple(canonical) else keys


class _Columns(Mapping[str, Any]):
    """Read access by column name to a record's flat dict form (its ``to_dict()``)."""

    @cached_property
    def _flat(self) -> dict[str, Any]:
        return self.to_dict()  # type: ignore[attr-defined]

    def __getitem__(self, key: str) -> Any:
        return self._flat[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._flat)

    def __len__(self) -> int:
        return len(self._flat)


# ---------------------------------------------------------------------------- sources and stops
class SourceKind(enum.Enum):
    """Where a candidate came from."""

    START = "start"  #: the start gains
    ITERATION = "iteration"  #: an iterate of the tuning loop
    FRONTIER = "frontier check"  #: a point of the frontier bisection
    FALLBACK = "start (fallback)"  #: the start, returned because the tuned gains did not do
    CANDIDATE = "candidate"  #: a baseline's candidate
    OTHER = "other"  #: anything else a caller named


@dataclass(frozen=True)
class Source:
    """Where a candidate came from: its kind, the iteration where there is one, and its text
    (``str(source)``, as the files write it, e.g. "iteration 17")."""

    kind: SourceKind
    text: str
    iteration: int | None = None

    def __str__(self) -> str:
        return self.text

    @property
    def is_start(self) -> bool:
        """The start gains, chosen or as a fallback."""
        return self.kind in (SourceKind.START, SourceKind.FALLBACK)

    @classmethod
    def start(cls) -> Source:
        return cls(SourceKind.START, "start", 0)

    @classmethod
    def of_iteration(cls, iteration: int) -> Source:
        return cls(SourceKind.ITERATION, f"iteration {iteration}", iteration)

    @classmethod
    def frontier(cls, number: int, kappa: float, safe: Source | str, unsafe: Source | str) -> Source:
        return cls(SourceKind.FRONTIER, f"frontier check {number}: κ = {kappa:g} from {safe} towards {unsafe}")

    @classmethod
    def fallback(cls, why: str) -> Source:
        return cls(SourceKind.FALLBACK, f"start (fallback: {why})", 0)

    @classmethod
    def candidate(cls, index: int, of: int) -> Source:
        return cls(SourceKind.CANDIDATE, f"candidate {index} of {of}")

    @classmethod
    def parse(cls, text: str | Source) -> Source:
        """The source a file's text names (the inverse of ``str``)."""
        if isinstance(text, Source):
            return text
        if text == "start":
            return cls.start()
        if text.startswith("start (fallback"):
            return cls(SourceKind.FALLBACK, text, 0)
        m = re.fullmatch(r"iteration (\d+)", text)
        if m:
            return cls.of_iteration(int(m.group(1)))
        if text.startswith("frontier check "):
            return cls(SourceKind.FRONTIER, text)
        if text.startswith("candidate "):
            return cls(SourceKind.CANDIDATE, text)
        return cls(SourceKind.OTHER, text)


class StopReason(enum.Enum):
    """Why the tuning loop ended."""

    COMPLETED = "completed"  #: it ran its iterations
    EARLY_STOP = "early stop"  #: the smoothed cost stalled for `TunerSettings.patience` iterations


@dataclass(frozen=True)
class Stopped:
    """Why the tuning loop ended, and after how many iterations: the iterations run when it
    completed, the patience window when it stopped early. ``str()`` is the sentence the files hold."""

    reason: StopReason
    iterations: int

    def __str__(self) -> str:
        if self.reason is StopReason.COMPLETED:
            return f"completed {self.iterations} iterations"
        return f"early stop: no improvement of the smoothed cost for {self.iterations} iterations"

    @classmethod
    def parse(cls, text: str | Stopped) -> Stopped:
        if isinstance(text, Stopped):
            return text
        m = re.fullmatch(r"completed (\d+) iterations", text)
        if m:
            return cls(StopReason.COMPLETED, int(m.group(1)))
        m = re.fullmatch(r"early stop: no improvement of the smoothed cost for (\d+) iterations", text)
        if m:
            return cls(StopReason.EARLY_STOP, int(m.group(1)))
        raise ValueError(f"stop reason {text!r} is none this version writes")


# ---------------------------------------------------------------------------- the tuner's history
def _as_columns(entry: CheckEntry | None) -> CheckEntry | None:
    """A check as a history row's check_* columns hold it: without its first violation time."""
    if entry is None or entry.first_violation_s is None:
        return entry
    return replace(entry, first_violation_s=None)


_AFTER = ("backtracked_to", "wall_s", "best_verified_score", "best_iteration")


@dataclass(frozen=True, kw_only=True)
class IterationRecord(_Columns):
    """One iteration of the tuner: its minibatch step and, if the iterate was checked, its check.

    Attributes:
        iteration: the iteration, from 1.
        columns: the step's flat columns in order: noise seed, learning rate, the safety terms,
            the minibatch cost and its parts, the gradient's norm and estimates, the gains.
        check: the iterate's check as the check_* columns hold it (its first violation time
            left out; None: not checked at this iteration).
        backtracked_to: the iteration of the best passing iterate the loop went back to after
            this failed check (None: it did not).
        wall_s: seconds the iteration took.
        best_passing_score: the score of the best candidate that passed its check so far (None:
            none has); column "best_verified_score".
        best_iteration: the iteration of the best checked candidate so far (0: the start).
        check_after_loop: the check ran after the loop stopped early between checks (its columns
            follow the others).
        layout: the keys of the dict it was read from, in order, where they differ from today's.
    """

    iteration: int
    columns: Mapping[str, Any] = field(default_factory=dict)
    check: CheckEntry | None = None
    backtracked_to: int | None = None
    wall_s: float | None = None
    best_passing_score: float | None = None
    best_iteration: int | None = None
    check_after_loop: bool = False
    layout: tuple[str, ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "columns", dict(self.columns))
        object.__setattr__(self, "check", _as_columns(self.check))

    @property
    def cost(self) -> float:
        return self.columns["cost"]

    @property
    def violation_fraction(self) -> float:
        return self.columns["violation_fraction"]

    def to_dict(self) -> dict[str, Any]:
        """The flat history row (history.csv, gains.json's "history"): iteration, the step's
        columns, the check's check_* columns, then backtracked_to, wall_s, best_verified_score,
        best_iteration."""
        head = {"iteration": self.iteration, **copy.deepcopy(self.columns)}
        tail: dict[str, Any] = {} if self.backtracked_to is None else {"backtracked_to": self.backtracked_to}
        tail.update(wall_s=self.wall_s, best_verified_score=self.best_passing_score,
                    best_iteration=self.best_iteration)
        check = {} if self.check is None else self.check.record()
        d = {**head, **tail, **check} if self.check_after_loop else {**head, **check, **tail}
        return _as_read(d, self.layout)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> IterationRecord:
        entry_type = _entry_type()
        check = entry_type.from_record(data) if "check_passed" in data else None
        check_keys = set() if check is None else set(check.record())
        columns = {k: v for k, v in data.items() if k != "iteration" and k not in _AFTER and k not in check_keys}
        keys = list(data)
        late = check is not None and "wall_s" in data and keys.index("check_passed") > keys.index("wall_s")
        rec = cls(iteration=data["iteration"], columns=columns, check=check, backtracked_to=data.get("backtracked_to"),
                  wall_s=data.get("wall_s"), best_passing_score=data.get("best_verified_score"),
                  best_iteration=data.get("best_iteration"), check_after_loop=late)
        return replace(rec, layout=_layout(data, rec.to_dict()))


@dataclass(frozen=True, kw_only=True)
class FrontierCheck(_Columns):
    """One check of the frontier bisection at θ_p + κ(θ_f − θ_p).

    Attributes:
        number: which check of the bisection (from 1); column "check".
        kappa: κ.
        safe, unsafe: the bracket's ends, the passing and the failed candidate (columns "from", "towards").
        source: this point as a candidate's source.
        kept: whether it became the best candidate.
        check: its check as the check_* columns hold it (its first violation time left out).
        gains: the design's entries at this point (GainSpace.describe).
        layout: the keys of the dict it was read from, where they differ from today's.
    """

    number: int
    kappa: float
    safe: str
    unsafe: str
    source: Source
    kept: bool
    check: CheckEntry
    gains: Mapping[str, Any] = field(default_factory=dict)
    layout: tuple[str, ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "gains", dict(self.gains))
        object.__setattr__(self, "check", _as_columns(self.check))

    def to_dict(self) -> dict[str, Any]:
        d = {"check": self.number, "kappa": self.kappa, "from": self.safe, "towards": self.unsafe,
             "source": str(self.source), "kept": self.kept, **self.check.record(), **dict(self.gains)}
        return _as_read(d, self.layout)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FrontierCheck:
        check = _entry_type().from_record(data)
        known = {"check", "kappa", "from", "towards", "source", "kept", *check.record()}
        source = Source.parse(data["source"]) if "source" in data else Source.frontier(
            data["check"], data["kappa"], data["from"], data["towards"])
        rec = cls(number=data["check"], kappa=data["kappa"], safe=data["from"], unsafe=data["towards"], source=source,
                  kept=data["kept"], check=check, gains={k: v for k, v in data.items() if k not in known})
        return replace(rec, layout=_layout(data, rec.to_dict()))


@dataclass(frozen=True, kw_only=True)
class FailedIterate:
    """A checked iterate that failed its check: the frontier bisection's far end."""

    iteration: int
    theta: torch.Tensor
    check: CheckEntry

    def to_dict(self) -> dict[str, Any]:
        return {"iteration": self.iteration, "theta": self.theta.detach().clone(), "entry": self.check.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FailedIterate:
        return cls(iteration=data["iteration"], theta=data["theta"], check=_entry_type().from_dict(data["entry"]))


@dataclass(frozen=True, kw_only=True)
class FrontierBracket:
    """The frontier bisection's segment from the passing end θ_p to the failed end θ_f, in κ ∈ [lo, hi].

    Attributes:
        theta_safe, theta_unsafe: θ_p and θ_f.
        safe, unsafe: their sources.
        lo, hi: the κ of the passing and the failed end so far.
        done: checks made.
    """

    theta_safe: torch.Tensor
    theta_unsafe: torch.Tensor
    safe: Source
    unsafe: Source
    lo: float = 0.0
    hi: float = 1.0
    done: int = 0

    @property
    def midpoint(self) -> float:
        return 0.5 * (self.lo + self.hi)

    def to_dict(self) -> dict[str, Any]:
        return {"theta_safe": self.theta_safe.detach().clone(), "theta_unsafe": self.theta_unsafe.detach().clone(),
                "safe": str(self.safe), "unsafe": str(self.unsafe), "lo": self.lo, "hi": self.hi, "done": self.done}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FrontierBracket:
        return cls(theta_safe=data["theta_safe"], theta_unsafe=data["theta_unsafe"], safe=Source.parse(data["safe"]),
                   unsafe=Source.parse(data["unsafe"]), lo=data["lo"], hi=data["hi"], done=data["done"])


@dataclass(frozen=True)
class FrontierSkipped:
    """Why there is no frontier bisection (no passing iterate, or no failed one that tracks better)."""

    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"skipped": self.reason}


def frontier_from_dict(data: Mapping[str, Any] | None) -> FrontierBracket | FrontierSkipped | None:
    """The bracket, or the reason there is none, of a checkpoint's dict (None: not decided yet)."""
    if data is None:
        return None
    if "skipped" in data:
        return FrontierSkipped(data["skipped"])
    return FrontierBracket.from_dict(data)


# ---------------------------------------------------------------------------- verification metrics
@dataclass(frozen=True, kw_only=True)
class VerificationMetrics(_Columns):
    """SPEC §6 metrics of a held-out verification, over the paths that did not fail for the
    tracking and effort sums (None where every path failed).

    Attributes:
        rms_e, rms_e_late: RMS of e = x_1 − x_d over [0, T] and [T/2, T].
        mean_e_late, sd_e_late: the mean of e over [T/2, T] (the bias) and the spread about it,
            sqrt(rms_e_late² − mean_e_late²).
        max_abs_e, rms_u, max_abs_u, rms_v, max_abs_v: the largest |e|, the control's RMS and
            largest magnitude after (u) and before (v) the dead zone.
        peak_x, peak_xi: per channel, the largest |x_i|/kc_i and |ξ_i|/kb_i over paths and time.
        first_violation_s: the earliest violation time over the paths (None: no path violates).
        failed_fraction: the share of paths that failed; tracked_paths: paths that did not.
        first_violation_channel, first_violation_bound: the channel i (from 1) and the bound of
            the earliest violation's first hit: "kc" (|x_i| reached kc_i), "kb" (|ξ_i| reached
            kb_i, a barrier crossing) or "failure" (a path stopped without reaching a bound:
            non-finite, or beyond the state limit; channel None). None: no path violates, or
            the hit is not known (a check whose earliest violating path reached several bounds).
        violations_by_channel: per channel, the violating paths that reached a bound (kc_i or
            kb_i) of that channel; a path that reached bounds of several channels counts on each.
        e_late_level, e_overshoot, e_settling_s, transient_paths: the transient of the tracking
            error on a recorded run of `transient_paths` paths (tuning.trajectories; None where
            none ran): the late level of the median |e|, its overshoot above that level before
            T/2, and the time from which it stays within 2 % of max|x_d| of that level (None:
            it leaves the band again by T).
        extra: keys of a file this version does not know; layout: a file's own keys, in order.
    """

    rms_e: float | None
    rms_e_late: float | None
    mean_e_late: float | None = None
    sd_e_late: float | None = None
    max_abs_e: float
    rms_u: float | None
    max_abs_u: float
    rms_v: float | None
    max_abs_v: float
    peak_x: list[float]
    peak_xi: list[float]
    first_violation_s: float | None
    failed_fraction: float
    tracked_paths: int
    first_violation_channel: int | None = None
    first_violation_bound: str | None = None
    violations_by_channel: list[int] | None = None
    e_late_level: float | None = None
    e_overshoot: float | None = None
    e_settling_s: float | None = None
    transient_paths: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)
    layout: tuple[str, ...] = field(default=(), compare=False, repr=False)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self) if f.name not in ("extra", "layout")}
        d.update(copy.deepcopy(dict(self.extra)))
        return _as_read(d, self.layout)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> VerificationMetrics:
        names = {f.name for f in fields(cls)} - {"extra", "layout"}
        kw = {k: v for k, v in data.items() if k in names}
        for name in ("rms_e", "rms_e_late", "rms_u", "rms_v", "first_violation_s"):
            kw.setdefault(name, None)
        kw.setdefault("max_abs_e", math.nan)
        kw.setdefault("max_abs_u", math.nan)
        kw.setdefault("max_abs_v", math.nan)
        kw.setdefault("peak_x", [])
        kw.setdefault("peak_xi", [])
        kw.setdefault("failed_fraction", math.nan)
        kw.setdefault("tracked_paths", 0)
        m = cls(**kw, extra={k: v for k, v in data.items() if k not in names})
        return replace(m, layout=_layout(data, m.to_dict()))


# ---------------------------------------------------------------------------- the random search
@dataclass(frozen=True, kw_only=True)
class ScreenedCandidate(_Columns):
    """One random-search candidate on the minibatch noise.

    Attributes:
        index: its place in draw order, from 0.
        cost: its minibatch cost (tuning.cost.cost's total).
        violation_fraction: the share of its minibatch paths that violate a bound.
        gains: the design's entries (GainSpace.describe: name -> value).
    """

    index: int
    cost: float
    violation_fraction: float
    gains: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The JSON row: index, cost, violation_fraction, then the gains' entries."""
        return {"index": self.index, "cost": self.cost, "violation_fraction": self.violation_fraction,
                **dict(self.gains)}


@dataclass(frozen=True, kw_only=True)
class CandidateCheck(_Columns):
    """The check of a shortlisted random-search candidate: its index (ScreenedCandidate.index) and check."""

    index: int
    check: CheckEntry

    def to_dict(self) -> dict[str, Any]:
        """The JSON row: index, then the check's fields (CheckEntry.to_dict)."""
        return {"index": self.index, **self.check.to_dict()}


_G = TypeVar("_G")
_C = TypeVar("_C")
_K = TypeVar("_K")


@dataclass(frozen=True, kw_only=True)
class RandomSearchRecord(Generic[_G, _C, _K]):
    """The random-search baseline's pick and bookkeeping, with its gains of type G, its candidates'
    rows of type C and its checks' rows of type K (typed in the result, JSON forms in the state).

    Attributes:
        gains: the best candidate passing the check (else the least violating checked one).
        passed_check: whether it passed.
        source: "candidate j of N".
        candidates: one row per candidate, in draw order.
        checks: one row per shortlisted candidate's check.
        paths_each: minibatch paths per candidate.
        budget_path_steps: path-steps simulated on the minibatch (candidates x paths_each x steps).
        wall_s: seconds the search took.
    """

    gains: _G
    passed_check: bool
    source: str
    candidates: Sequence[_C]
    checks: Sequence[_K]
    paths_each: int
    budget_path_steps: int
    wall_s: float


@dataclass(frozen=True, kw_only=True)
class RandomSearchState(RandomSearchRecord[Mapping[str, Any], Mapping[str, Any], Mapping[str, Any]]):
    """The random-search baseline's pick and bookkeeping, as the checkpoint and gains.json hold it
    (`tuning.random_search.RandomSearchResult` with its gains and rows in their JSON forms)."""

    layout: tuple[str, ...] = field(default=(), compare=False, repr=False)

    @classmethod
    def of(cls, result: RandomSearchRecord[Any, ScreenedCandidate, CandidateCheck],
           gains: Mapping[str, Any]) -> RandomSearchState:
        """The state of a RandomSearchResult, with `gains` its gains in their JSON form."""
        rows = {"gains": gains, "candidates": [c.to_dict() for c in result.candidates],
                "checks": [c.to_dict() for c in result.checks]}
        return cls(**{f.name: rows[f.name] if f.name in rows else getattr(result, f.name)
                      for f in fields(RandomSearchRecord)})

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self) if f.name != "layout"}
        d["gains"], d["candidates"], d["checks"] = dict(d["gains"]), list(d["candidates"]), list(d["checks"])
        return _as_read(d, self.layout)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> RandomSearchState | None:
        if data is None:
            return None
        names = {f.name for f in fields(cls)} - {"layout"}
        st = cls(**{k: copy.deepcopy(v) for k, v in data.items() if k in names})
        return replace(st, layout=_layout(data, st.to_dict()))


# ---------------------------------------------------------------------------- runs of the tuner benchmark
@dataclass(frozen=True, kw_only=True)
class MethodCheck(_Columns):
    """One check of a tuner's or a baseline's run (`tuning.baselines.MethodRun.checks`).

    Attributes:
        check: the check under the tuner's pass rule.
        source: where the candidate came from ("start", "iteration 17", "candidate 4", ...).
        spent: a baseline's path-steps simulated up to and including this check (None: the tuner's check).
        barrier_onset, penalty_scale: a baseline's minibatch cost q0 and weight factor at the check
            (None: the tuner's check).
        minibatch_cost: a baseline candidate's minibatch cost (None: the start, or the tuner's check).
    """

    check: CheckEntry
    source: str
    spent: int | None = None
    barrier_onset: float | None = None
    penalty_scale: float | None = None
    minibatch_cost: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON row: the check's fields (CheckEntry.to_dict), source, then those of spent,
        barrier_onset, penalty_scale, minibatch_cost that are not None."""
        out = {**self.check.to_dict(), "source": self.source}
        for name in ("spent", "barrier_onset", "penalty_scale", "minibatch_cost"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out


# ---------------------------------------------------------------------------- gains.json
@dataclass(frozen=True, kw_only=True)
class ComparisonColumn:
    """One column of the table: a candidate's report on the shared held-out noise and its gains."""

    verification: VerificationReport
    gains: Mapping[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"verification": self.verification.to_dict(), "gains": copy.deepcopy(dict(self.gains))}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ComparisonColumn:
        from .verify import VerificationReport

        return cls(verification=VerificationReport.from_dict(data["verification"]), gains=data["gains"])


_ARTIFACT_KEYS = ("scenario", "gains", "verified", "selected", "verification", "comparison", "table", "gains_table",
                  "start", "tuning", "verification_settings", "random_search", "history", "command", "argv", "seeds",
                  "versions", "exit_code")


@dataclass(frozen=True, kw_only=True)
class RunArtifact:
    """What gains.json holds: the returned gains and their claim, the table, how they were made.

    Attributes:
        format: the file's format number (ARTIFACT_FORMAT; 0 for files without one).
        scenario: name, how it was given, horizon, step, feasibility, notes.
        gains: the returned gains (Gains.to_dict with zeta_m written out, and the controller structure).
        verified, exit_code: the claim, and the exit code of cfc-tune (0 verified, 3 not).
        selected: where the returned gains came from (a `Source`'s text).
        verification: the returned gains' held-out report.
        comparison: {column: ComparisonColumn} of the table, on the same noise.
        table, gains_table: the printed tables.
        start, tuning, verification_settings, seeds, versions: how the gains were made.
        random_search: the baseline's state (None: none ran).
        history: one IterationRecord per iteration.
        command, argv: the command line.
        extra: keys of a file this version does not know; layout: a file's own keys, in order.
    """

    format: int = ARTIFACT_FORMAT
    scenario: Mapping[str, Any]
    gains: Mapping[str, Any]
    verified: bool
    selected: str
    verification: VerificationReport
    comparison: Mapping[str, ComparisonColumn]
    table: str
    gains_table: str
    start: Mapping[str, Any]
    tuning: Mapping[str, Any]
    verification_settings: Mapping[str, Any]
    random_search: RandomSearchState | None
    history: Sequence[IterationRecord]
    command: str
    argv: Sequence[str]
    seeds: Mapping[str, Any]
    versions: Mapping[str, str]
    exit_code: int
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)
    layout: tuple[str, ...] = field(default=(), compare=False, repr=False)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"format": self.format}
        for k in _ARTIFACT_KEYS:
            v = getattr(self, k)
            if k == "verification":
                v = v.to_dict()
            elif k == "comparison":
                v = {name: col.to_dict() for name, col in v.items()}
            elif k == "random_search":
                v = None if v is None else v.to_dict()
            elif k == "history":
                v = [r.to_dict() for r in v]
            elif k == "argv":
                v = list(v)
            else:
                v = copy.deepcopy(dict(v) if isinstance(v, Mapping) else v)
            d[k] = v
        d.update(copy.deepcopy(dict(self.extra)))
        return _as_read(d, self.layout)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunArtifact:
        """The artifact of a gains.json written by cfc-tune (any format up to ARTIFACT_FORMAT)."""
        from .verify import VerificationReport

        fmt = file_format(data, ARTIFACT_FORMAT, "gains.json format {fmt} is", "update the package")
        missing = [k for k in _ARTIFACT_KEYS if k not in data]
        if missing:
            raise ValueError(f"not a cfc-tune gains.json: it lacks {', '.join(missing)}")
        kw: dict[str, Any] = {k: copy.deepcopy(data[k]) for k in _ARTIFACT_KEYS}
        kw["verification"] = VerificationReport.from_dict(data["verification"])
        kw["comparison"] = {name: ComparisonColumn.from_dict(col) for name, col in data["comparison"].items()}
        kw["random_search"] = RandomSearchState.from_dict(data["random_search"])
        kw["history"] = tuple(IterationRecord.from_dict(r) for r in data["history"])
        known = {"format", *_ARTIFACT_KEYS}
        art = cls(format=fmt, **kw, extra={k: v for k, v in data.items() if k not in known})
        return replace(art, layout=_layout(data, art.to_dict()))


# ---------------------------------------------------------------------------- progress of a job
@dataclass(frozen=True, kw_only=True)
class PhaseNote:
    """What a phase of a job is about to do, said before it starts.

    Attributes:
        phase: its name ("start choice", "tune", "check", "frontier", "random search",
            "verification", "trajectories", "figures", "resume").
        doing: what it does, one clause (e.g. "checking 2 start candidates on 3000 paths of 30 s").
        expect_s: the seconds it expects to take, compiling left out (None: not known yet, e.g.
            before anything of its kind was timed).
        compiling: its first call compiles a new shape (torch.compile, about 30-70 s on top).
        inner: a step within the phase that is running (e.g. a check within the tuning loop),
            rather than a phase of its own.
    """

    phase: str
    doing: str
    expect_s: float | None = None
    compiling: bool = False
    inner: bool = False
