"""One tuning job end to end: tune -> (baseline) -> held-out verification -> files.

`tuning.job.tune_job` builds a `TuneJob` from the options of a request (as cfc-tune does), and
`run_job` runs it; a script can also build the `TuneJob` itself. Files written to the output
folder (all atomically):

    checkpoint.pt   the resumable state (JobState: phase, start choice, tuner state, baseline result)
    gains.json      scenario, gains (c, a, gamma, sigma, zeta, zeta_m), verification, comparison,
                    history, command line, seeds, versions, settings
    history.csv     one row per iteration
    report.txt      the tuned-versus-paper table
    ledger/         the held-out verification's finished batches (tuning.ledger), for --resume
"""

from __future__ import annotations

import dataclasses
import platform
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy
import torch

import cfc_torch
from cfc_torch import ControllerVariant, Design, Gains, Scenario
from cfc_torch.gains import default_zeta_m

from . import __version__, distributed
from .cost import CostWeights
from .fingerprint import content as scenario_content
from .fingerprint import describe_differences
from .io import atomic_write_text, jsonable, load_checkpoint, save_checkpoint, write_csv, write_json
from .checks import CheckEntry, choose_start
from .ledger import ledgers_in
from .optimise import TuneResult, TuningInterrupted, tune
from .select import FinalOutcome, select_and_verify
from .settings import TunerSettings, minibatch_horizon
from .params import GainSpace
from .random_search import random_search
from .report import comparison_table, gains_table
from .seeds import role_range
from .verify import VerificationSettings

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_INTERRUPTED",
    "EXIT_NOT_VERIFIED",
    "EXIT_VERIFIED",
    "JobResult",
    "JobState",
    "RunError",
    "StartChoice",
    "TuneJob",
    "gains_payload",
    "run_job",
    "versions",
]

EXIT_VERIFIED, EXIT_NOT_VERIFIED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 3, 2, 130


class RunError(ValueError):
    """Bad use of an output folder (exists without --resume, missing checkpoint, mismatched job)."""


def versions() -> dict[str, str]:
    return {"tuning": __version__, "cfc_torch": str(cfc_torch.__version__), "torch": str(torch.__version__),
            "numpy": str(numpy.__version__), "python": sys.version.split()[0], "platform": platform.platform()}


def gains_payload(gains: Gains | Design, variant: ControllerVariant | None = None) -> dict[str, Any]:
    """Gains.to_dict() with zeta_m written out (SPEC §3.5's default when it was tied to ζ) and the
    controller structure under "controller" (a Design's own, else ``variant``; none for the paper's)."""
    if isinstance(gains, Design):
        gains, variant = gains.gains, gains.variant
    d = Design(gains=gains, variant=variant).to_dict()
    if d["zeta_m"] is None:
        d["zeta_m"] = float(default_zeta_m(gains.zeta.detach().to(torch.float64)))
    return d


@dataclass
class TuneJob:
    """Everything a tuning run needs.

    Attributes:
        scenario: the (feasible, or explicitly allowed) scenario; its t_final/dt are the
            verification horizon and step unless `verification` says otherwise.
        space: tuned gains, start and box.
        settings, weights, verification: see TunerSettings, CostWeights, VerificationSettings.
        references: extra gain sets for the table (e.g. {"paper": scenario.paper_gains}); a
            `cfc_torch.Design` runs in its own controller structure (e.g. the paper's gains beside
            a tuned variant), on the same noise.
        random_search: baseline candidates (0: none).
        start_candidates: if given, the start is chosen among these (tuning.optimise.choose_start:
            checked on the check batch, passing beats failing, then the lower score) and
            `space.start` is only the nominal one; e.g. {"paper": ..., "gentle": ...}.
        out: output folder.
        command: the command line, recorded in gains.json.
        scenario_info: how the scenario was given (preset / config), recorded.
    """

    scenario: Scenario
    space: GainSpace
    settings: TunerSettings
    weights: CostWeights
    verification: VerificationSettings
    out: Path
    references: dict[str, Gains | Design] = field(default_factory=dict)
    random_search: int = 0
    start_candidates: dict[str, Gains] = field(default_factory=dict)
    command: list[str] = field(default_factory=list)
    scenario_info: dict[str, Any] = field(default_factory=dict)

    def fingerprint(self) -> dict[str, Any]:
        """What must match for --resume to continue this job: everything the result depends on.

        The scenario by content (tuning.fingerprint: signals, dead zone, initial state, options,
        filter, fuzzy basis, horizon and step, the plant's functions by source), the settings,
        the gain space, the start (candidates) and the reference gains of the table.
        """
        return {
            "scenario": scenario_content(self.scenario),
            "settings": self.settings.to_dict(),
            "weights": self.weights.to_dict(),
            # threads change how fast, not what (the step has no reduction over paths)
            "verification": {k: v for k, v in dataclasses.asdict(self.verification).items() if k != "threads"},
            "tune": list(self.space.tune),
            "c_min": self.space.c_min,
            "box": {k: list(v) for k, v in self.space.box.items()},
            "kb_limit": None if self.space.kb_limit is None else list(self.space.kb_limit),
            "kb_base": None if self.space.kb_base is None else self.space.kb_base.to_dict(),
            "start": gains_payload(self.space.start),
            "random_search": self.random_search,
            "start_candidates": {k: gains_payload(v) for k, v in self.start_candidates.items()},
            "references": {k: gains_payload(v) for k, v in self.references.items()},
        }


@dataclass
class JobResult:
    exit_code: int
    outcome: FinalOutcome | None
    payload: dict[str, Any]
    table: str


@dataclass
class StartChoice:
    """Which start candidate the tuner began from, and every candidate's check."""

    name: str
    checks: dict[str, CheckEntry]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "checks": {k: e.to_dict() for k, e in self.checks.items()}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StartChoice:
        return cls(name=d["name"], checks={k: CheckEntry.from_dict(e) for k, e in d["checks"].items()})


@dataclass
class JobState:
    """What checkpoint.pt holds, phase by phase: tuning -> tuned -> done.

    Attributes:
        job: the job's fingerprint (a resume must match it).
        phase: the last phase completed ("tuning" while the tuner runs).
        start_choice: the start chosen among the candidates (None: not chosen yet, or no candidates).
        tuner: the tuner's state (tuning.optimise.TunerState.to_dict), None before the first save.
        random_search: the baseline's pick and bookkeeping, None before it ran.
        final: the payload of gains.json once done.
    """

    job: dict[str, Any]
    phase: str = "tuning"
    start_choice: StartChoice | None = None
    tuner: dict[str, Any] | None = None
    random_search: dict[str, Any] | None = None
    final: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["start_choice"] = None if self.start_choice is None else self.start_choice.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> JobState:
        kw = {k: d.get(k) for k in ("job", "phase", "tuner", "random_search", "final")}
        sc = d.get("start_choice")
        return cls(**kw, start_choice=None if sc is None else StartChoice.from_dict(sc))


class _Store:
    """The output folder of a job: its checkpoint (written by rank 0 alone under torchrun)."""

    def __init__(self, job: TuneJob, resume: bool) -> None:
        self.out = Path(job.out)
        self.path = self.out / "checkpoint.pt"
        fp = job.fingerprint()
        if resume:
            if not self.path.is_file():
                raise RunError(f"--resume: {self.path} does not exist; run without --resume to start this job")
            data = load_checkpoint(self.path)
            if data.get("job") != fp:
                raise RunError(
                    f"--resume: {self.path} belongs to another job; it differs in "
                    f"{describe_differences(data.get('job'), fp) or 'its format'} (checkpoint -> this command). "
                    "Resume with the original scenario, plant and settings, or pick a new --out"
                )
            self.state = JobState.from_dict(data)
        else:
            if self.path.exists():
                raise RunError(f"{self.out} already holds a run ({self.path}); pass --resume to continue it, or pick "
                               "a new --out")
            self.state = JobState(job=fp)
        self.out.mkdir(parents=True, exist_ok=True)
        distributed.barrier()  # every rank has looked at the folder before rank 0 writes to it
        if not resume:
            self.save()  # from here on the folder belongs to this job, and --resume can continue it

    def save(self) -> None:
        if distributed.is_main():  # under torchrun every rank holds the same state; rank 0 writes
            save_checkpoint(self.path, self.state.to_dict())

    def interrupted(self, iteration: int) -> TuningInterrupted:
        return TuningInterrupted(iteration, str(self.path))


def run_job(
    job: TuneJob,
    *,
    resume: bool = False,
    progress: Callable[[dict[str, Any], Any], None] | None = None,
    phase_progress: Callable[[str, int, int], None] | None = None,
) -> JobResult:
    """Run (or resume) a job: choose the start, tune, run the baseline, verify, write the files.

    Returns the exit code (0 verified, 3 not verified) and the payload. Raises RunError for a
    bad output folder, TuningInterrupted on Ctrl-C (the checkpoint is saved).
    """
    store = _Store(job, resume)
    if store.state.phase == "done" and store.state.final is not None:
        payload = store.state.final
        return JobResult(exit_code=payload["exit_code"], outcome=None, payload=payload, table=payload["table"])

    def bar(name: str) -> Callable[[int, int], None] | None:
        return (lambda d, t: phase_progress(name, d, t)) if phase_progress else None

    space, start_check = _choose_start(job, store)
    result = _tune(job, space, start_check, store, progress)
    try:
        rs_info = _random_search(job, store, bar("random search"))
        refs = dict(job.references)
        if rs_info is not None:
            refs["random search"] = Gains.from_dict(rs_info["gains"])
        with ledgers_in(store.out / "ledger"):  # finished held-out batches survive an interruption
            outcome = select_and_verify(
                job.scenario, result.gains, source=result.source, start=space.start,
                start_passed_check=result.start_passed_check, references=refs, verification=job.verification,
                weights=job.weights, progress=bar("verification"))
    except KeyboardInterrupt:
        raise store.interrupted(result.state.iteration) from None
    payload = _payload(job, space, result, outcome, refs, store.state)
    _write_results(store, payload, result, outcome)
    return JobResult(exit_code=payload["exit_code"], outcome=outcome, payload=payload, table=payload["table"])


def _choose_start(job: TuneJob, store: _Store) -> tuple[GainSpace, CheckEntry | None]:
    """The space with the chosen start (checkpointed), and the start's check if it was checked."""
    if not job.start_candidates:
        return job.space, None
    st = store.state
    if st.start_choice is None:
        try:
            name, entries = choose_start(job.scenario, job.start_candidates, settings=job.settings,
                                         weights=job.weights, verification=job.verification)
        except KeyboardInterrupt:
            raise store.interrupted(0) from None
        st.start_choice = StartChoice(name=name, checks=entries)
        store.save()
    name = st.start_choice.name
    return dataclasses.replace(job.space, start=job.start_candidates[name]), st.start_choice.checks[name]


def _tune(job: TuneJob, space: GainSpace, start_check: CheckEntry | None, store: _Store,
          progress: Callable | None) -> TuneResult:
    def on_state(state: dict[str, Any]) -> None:
        store.state.tuner = state
        store.save()

    try:
        result = tune(job.scenario, space, settings=job.settings, weights=job.weights, verification=job.verification,
                      resume=store.state.tuner, checkpoint=on_state, callback=progress, start_check=start_check)
    except TuningInterrupted as exc:
        raise store.interrupted(exc.iteration) from None
    store.state.phase = "tuned"
    store.save()
    return result


def _random_search(job: TuneJob, store: _Store, progress: Callable | None) -> dict[str, Any] | None:
    """The baseline's pick (checkpointed), or None without one."""
    if not job.random_search or store.state.random_search is not None:
        return store.state.random_search
    rs = random_search(job.scenario, job.space, candidates=job.random_search, settings=job.settings,
                       weights=job.weights, verification=job.verification, progress=progress)
    store.state.random_search = {
        "gains": gains_payload(rs.gains), "passed_check": rs.passed_check, "source": rs.source,
        "candidates": rs.candidates, "checks": rs.checks, "paths_each": rs.paths_each,
        "budget_path_steps": rs.budget_path_steps, "wall_s": rs.wall_s}
    store.save()
    return store.state.random_search


def _payload(job: TuneJob, space: GainSpace, result: TuneResult, outcome: FinalOutcome, refs: dict[str, Gains],
             st: JobState) -> dict[str, Any]:
    """What gains.json holds: the returned gains and their claim, the table, how they were made."""
    # Table: the returned gains first, then the references (the start column only if it differs).
    table_reports = dict(outcome.table)
    if outcome.source.startswith("start"):
        table_reports = {"returned (start)": outcome.report, **table_reports}
    variant = job.scenario.options.variant
    table_gains = {"tuned": result.gains, "returned (start)": outcome.gains, "start": space.start, **refs}
    table = comparison_table(table_reports)
    gains_txt = gains_table({"returned": gains_payload(outcome.gains, variant),
                             **{k: gains_payload(v, variant) for k, v in refs.items()}})
    mb_horizon, mb_dt = minibatch_horizon(job.scenario, job.settings)
    t_final = job.verification.t_final or job.scenario.t_final
    return {
        "scenario": {"name": job.scenario.name, **job.scenario_info, "t_final": t_final,
                     "dt": job.verification.dt or job.scenario.dt, "feasibility": job.scenario.feasibility(t_final),
                     "notes": job.scenario.notes},
        "gains": gains_payload(outcome.gains, variant),
        "verified": outcome.report.verified,
        "selected": outcome.source,
        "verification": outcome.report.to_dict(),
        "comparison": {name: {"verification": rep.to_dict(), "gains": gains_payload(table_gains[name], variant)}
                       for name, rep in table_reports.items()},
        "table": table,
        "gains_table": gains_txt,
        "start": {"gains": gains_payload(space.start, variant), "check": result.state.start_check.to_dict(),
                  "chosen": None if st.start_choice is None else st.start_choice.name,
                  "candidates": None if st.start_choice is None else st.start_choice.to_dict()["checks"]},
        "tuning": {"settings": job.settings.to_dict(), "weights": job.weights.to_dict(), "tune": list(job.space.tune),
                   "c_min": job.space.c_min, "box": {k: list(v) for k, v in job.space.box.items()},
                   "kb_limit": None if job.space.kb_limit is None else list(job.space.kb_limit),
                   "stopped": result.stopped, "iterations_run": result.state.iteration,
                   "selected_before_verification": result.source, "passed_check": result.passed_check,
                   "frontier": result.frontier,
                   "budget_path_steps": result.state.iteration * job.settings.paths * round(mb_horizon / mb_dt),
                   "wall_s": result.state.wall_s},
        "verification_settings": dataclasses.asdict(job.verification),
        "random_search": st.random_search,
        "history": result.history,
        "command": " ".join(job.command),
        "argv": list(job.command),
        "seeds": {"seed": job.settings.seed, "tune": list(role_range(job.settings.seed, "tune")),
                  "check": list(role_range(job.settings.seed, "check")),
                  "verify": outcome.report.seeds, "verify_batch": job.verification.batch},
        "versions": versions(),
        "exit_code": EXIT_VERIFIED if outcome.report.verified else EXIT_NOT_VERIFIED,
    }


def _write_results(store: _Store, payload: dict[str, Any], result: TuneResult, outcome: FinalOutcome) -> None:
    """gains.json, history.csv, report.txt (rank 0), then the checkpoint's final phase."""
    if distributed.is_main():
        write_json(store.out / "gains.json", payload)
        write_csv(store.out / "history.csv", result.history)
        atomic_write_text(store.out / "report.txt", payload["table"] + "\n\n" + payload["gains_table"] + "\n\n"
                          + outcome.report.line() + "\n")
    store.state.phase = "done"
    store.state.final = jsonable(payload)  # JSON-like types only: the weights_only loader accepts them
    store.save()
