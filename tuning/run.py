"""One tuning job end to end: tune -> (baseline) -> held-out verification -> files.

`tuning.job.tune_job` builds a `TuneJob` from the options of a request (as cfc-tune does), and
`run_job` runs it; a script can also build the `TuneJob` itself. Files written to the output
folder (all atomically):

    checkpoint.pt   the resumable state (JobState: format, phase, start choice, tuner state, baseline
                    result)
    gains.json      format, scenario, gains (c, a, gamma, sigma, zeta, zeta_m), verification,
                    comparison, history, command line, seeds, versions, settings (RunArtifact)
    history.csv     one row per iteration (IterationRecord.to_dict)
    report.txt      the tuned-versus-paper table
    ledger/         the held-out verification's finished batches (tuning.ledger), for --resume
"""

from __future__ import annotations

import dataclasses
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy
import torch

import cfc_torch
from cfc_torch import ControllerVariant, Design, Gains, Scenario
from cfc_torch.gains import default_zeta_m

from . import __version__, distributed, eta
from .cost import CostWeights
from .fingerprint import content as scenario_content
from .fingerprint import describe_differences
from .io import atomic_write_text, jsonable, load_checkpoint, save_checkpoint, write_csv, write_json
from .checks import CheckEntry, choose_start
from .ledger import ledgers_in
from .optimise import TuneResult, TunerState, TuningInterrupted, tune
from .records import (
    CHECKPOINT_FORMAT,
    ComparisonColumn,
    IterationRecord,
    PhaseNote,
    RandomSearchState,
    RunArtifact,
    file_format,
)
from .select import FinalOutcome, select_and_verify
from .settings import TunerSettings, minibatch_horizon
from .params import GainSpace
from .random_search import baseline_budget, random_search
from .report import comparison_table, gains_table
from .seeds import role_range, seed_for
from .trajectories import TRANSIENT_PATHS, RecordedRun, record_designs, with_transients
from .verify import VerificationSettings, as_designs, structure_groups

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_INTERRUPTED",
    "EXIT_NOT_VERIFIED",
    "EXIT_VERIFIED",
    "JobResult",
    "JobState",
    "RunError",
    "ScenarioInfo",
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


@dataclass(frozen=True, kw_only=True)
class ScenarioInfo:
    """How a job was given its scenario (`tuning.job.resolve_scenario`), as gains.json records it.

    One of preset and config is set for a job made from a request; all None: not recorded (a job
    made in code).

    Attributes:
        preset: the --preset name; None where a config gives the scenario.
        config: the --config file, as given; None for a preset.
        variant: the --variant the request selects (a name); None: not given.
    """

    preset: str | None = None
    config: str | None = None
    variant: str | None = None

    def to_dict(self) -> dict[str, str]:
        """The set entries in the order preset, config, variant: the keys of gains.json's "scenario"
        entry between its "name" and "t_final"."""
        return {k: v for k, v in (("preset", self.preset), ("config", self.config), ("variant", self.variant))
                if v is not None}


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
    scenario_info: ScenarioInfo = field(default_factory=ScenarioInfo)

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
            # threads and batches per call change how fast, not what (the step has no reduction
            # over paths, and each batch's record is cut from its call's result)
            "verification": {k: v for k, v in dataclasses.asdict(self.verification).items()
                             if k not in ("threads", "batches_per_call")},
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
    """What `run_job` returns: the exit code, the held-out outcome (None when a finished run was
    resumed), the content of gains.json, the printed table, and the recorded held-out paths of
    the table's designs (tuning.trajectories; None when a finished run was resumed)."""

    exit_code: int
    outcome: FinalOutcome | None
    artifact: RunArtifact
    table: str
    recorded: RecordedRun | None = None

    @property
    def payload(self) -> dict[str, Any]:
        """gains.json as written: the artifact's dict form."""
        return self.artifact.to_dict()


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
        tuner: the tuner's state in its checkpoint form (tuning.optimise.TunerState.to_dict), None
            before the first save; read back (TunerState.from_dict) when the tuner resumes, so that a
            finished run whose tuner state is of an older format still reprints its result.
        random_search: the baseline's pick and bookkeeping, None before it ran.
        final: the content of gains.json once done.

    The file's dict carries "format" (tuning.records.CHECKPOINT_FORMAT); one without it is of
    format 0, which holds the same content and loads alike.
    """

    job: dict[str, Any]
    phase: str = "tuning"
    start_choice: StartChoice | None = None
    tuner: dict[str, Any] | None = None
    random_search: RandomSearchState | None = None
    final: RunArtifact | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"format": CHECKPOINT_FORMAT, "job": self.job, "phase": self.phase,
                "start_choice": None if self.start_choice is None else self.start_choice.to_dict(),
                "tuner": self.tuner,
                "random_search": None if self.random_search is None else self.random_search.to_dict(),
                # JSON-like types only: the weights_only loader accepts them
                "final": None if self.final is None else jsonable(self.final.to_dict())}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> JobState:
        file_format(d, CHECKPOINT_FORMAT, "the checkpoint is of format {fmt},",
                    "update the package, or pick a new --out", error=RunError)
        sc, final = d.get("start_choice"), d.get("final")
        return cls(job=d.get("job"), phase=d.get("phase"), tuner=d.get("tuner"),
                   random_search=RandomSearchState.from_dict(d.get("random_search")),
                   final=None if final is None else RunArtifact.from_dict(final),
                   start_choice=None if sc is None else StartChoice.from_dict(sc))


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
    progress: Callable[[IterationRecord, Any], None] | None = None,
    phase_progress: Callable[[str, int, int], None] | None = None,
    notes: Callable[[PhaseNote], None] | None = None,
) -> JobResult:
    """Run (or resume) a job: choose the start, tune, run the baseline, verify, write the files.

    `progress` gets every iteration's record (tuning.optimise.tune's callback), `phase_progress`
    (phase, done, total) the progress of the later phases, `notes` a `tuning.records.PhaseNote`
    before each phase and step: where a resumed run resumes, what each phase does and how long
    it expects to take.

    Returns the exit code (0 verified, 3 not verified) and the artifact. Raises RunError for a
    bad output folder, TuningInterrupted on Ctrl-C (the checkpoint is saved).
    """
    store = _Store(job, resume)

    def note(n: PhaseNote) -> None:
        if notes is not None:
            notes(n)

    if resume:
        note(PhaseNote(phase="resume", doing=_resume_point(job, store)))
    if store.state.phase == "done" and store.state.final is not None:
        art = store.state.final
        return JobResult(exit_code=art.exit_code, outcome=None, artifact=art, table=art.table)

    def bar(name: str) -> Callable[[int, int], None] | None:
        return (lambda d, t: phase_progress(name, d, t)) if phase_progress else None

    space, start_check = _choose_start(job, store, note)
    result = _tune(job, space, start_check, store, progress, notes)
    try:
        rs = _random_search(job, store, bar("random search"), note)
        refs = dict(job.references)
        if rs is not None:
            refs["random search"] = Gains.from_dict(dict(rs.gains))
        note(_verification_note(job, refs, space))
        t0 = time.perf_counter()
        with ledgers_in(store.out / "ledger"):  # finished held-out batches survive an interruption
            outcome = select_and_verify(
                job.scenario, result.gains, source=result.source, start=space.start,
                start_passed_check=result.start_passed_check, references=refs, verification=job.verification,
                weights=job.weights, progress=bar("verification"))
        _timed_verification(job, outcome, time.perf_counter() - t0)
        outcome, recorded = _transients(job, outcome, {"tuned": result.gains, **refs, "start": space.start}, note)
    except KeyboardInterrupt:
        raise store.interrupted(result.state.iteration) from None
    art = _artifact(job, space, result, outcome, refs, store.state)
    _write_results(store, art, result, outcome)
    return JobResult(exit_code=art.exit_code, outcome=outcome, artifact=art, table=art.table, recorded=recorded)


def _resume_point(job: TuneJob, store: _Store) -> str:
    """Where a resumed run resumes, e.g. 'resuming at iteration 13 of 40 from runs/x/checkpoint.pt'."""
    st, where, m = store.state, store.path, job.settings.iterations
    if st.phase == "done" and st.final is not None:
        return f"the run in {where} is finished; its result follows"
    rest = ("the random search and the held-out verification" if job.random_search and st.random_search is None
            else "the held-out verification")
    if st.tuner is None:
        return f"resuming at the start's check (iteration 0 of {m}) from {where}"
    done = st.tuner["iteration"]
    if st.phase == "tuned":
        return f"resuming after the tuning ({done} of {m} iterations) from {where}: {rest}"
    if st.tuner.get("stopped") is not None:
        return f"resuming after iteration {done} of {m} (the loop has ended) from {where}: its last checks, then {rest}"
    return f"resuming at iteration {done + 1} of {m} from {where}"


def _held_out(job: TuneJob, count: int) -> tuple[float, tuple[Any, ...], float]:
    """(the model seconds of a held-out verification of `count` candidates, its compiled shape, its horizon)."""
    v = job.verification
    t_final = v.t_final or job.scenario.t_final
    steps = round(t_final / (v.dt or job.scenario.dt))
    batch = min(v.batch, v.paths)
    dtype = "float32" if v.screened or v.dtype == "float32" else "float64"
    model = eta.model_seconds(batch * count, steps, compiled=v.compile, dtype=dtype,
                              forwards=-(-v.paths // batch))
    return model, ("verify", count, batch, dtype, steps), t_final


def _verification_note(job: TuneJob, refs: dict[str, Gains | Design], space: GainSpace) -> PhaseNote:
    designs = as_designs(job.scenario, [space.start, *refs.values()])
    count = len(refs) + 2 if not any(v is space.start for v in refs.values()) else len(refs) + 1
    groups = len(structure_groups(designs, list(range(len(designs)))))
    model, key, t_final = _held_out(job, count)
    v = job.verification
    return PhaseNote(phase="verification", doing=f"the returned gains and {count - 1} reference"
                     f"{'s' if count != 2 else ''} on {v.paths} held-out paths of {t_final:g} s "
                     f"({_count(-(-v.paths // min(v.batch, v.paths)), 'batch')} of {min(v.batch, v.paths)})",
                     expect_s=eta.expect("forward", model),
                     compiling=any(eta.compiles(v.compile, (*key, g)) for g in range(groups)))


def _transients(job: TuneJob, outcome: FinalOutcome, designs: dict[str, Gains | Design],
                note: Callable[[PhaseNote], None]) -> tuple[FinalOutcome, RecordedRun]:
    """The table's designs on TRANSIENT_PATHS recorded held-out paths (the trajectories figure's), and the
    outcome with the transient of each one's tracking error in its report."""
    names = list(outcome.table)
    v, s = job.verification, job.settings
    t_final, dt = v.t_final or job.scenario.t_final, v.dt or job.scenario.dt
    steps = round(t_final / dt)
    compiled = s.compile or v.compile
    model = eta.model_seconds(TRANSIENT_PATHS * len(names), steps, compiled=compiled)
    note(PhaseNote(phase="trajectories", doing=f"{TRANSIENT_PATHS} held-out paths of {t_final:g} s of the "
                   f"{len(names)} designs of the table, recorded (their transient and the figure)",
                   expect_s=eta.expect("forward", model),
                   compiling=eta.compiles(compiled, ("record", len(names), TRANSIENT_PATHS, steps))))
    run = record_designs(job.scenario, {k: designs[k] for k in names}, paths=TRANSIENT_PATHS,
                         seed=seed_for(s.seed, "verify", 99_999), t_final=t_final, dt=dt, compile=compiled)
    reps = dict(zip(names, with_transients([outcome.table[k] for k in names], run), strict=True))
    own = next((k for k in names if outcome.table[k] is outcome.report), "tuned")  # else the tuned, re-worded
    report = with_transients([outcome.report], _select(run, names.index(own)))[0]
    return dataclasses.replace(outcome, report=report, table=reps), run


def _select(run: RecordedRun, index: int) -> RecordedRun:
    """The recorded run of one of its designs."""
    sl = slice(index, index + 1)
    return dataclasses.replace(run, names=(run.names[index],), x=run.x[:, sl], xi=run.xi[:, sl], u=run.u[:, sl],
                               v=run.v[:, sl], kb=run.kb[:, sl], alive=run.alive[:, sl])


def _count(k: int, what: str) -> str:
    return f"{k} {what}" + ("" if k == 1 else "es" if what.endswith("ch") else "s")


def _timed_verification(job: TuneJob, outcome: FinalOutcome, seconds: float) -> None:
    """Record the verification's speed, the first batch (which may compile) left out."""
    v = job.verification
    batches = -(-v.paths // min(v.batch, v.paths))
    if batches < 2 or v.compile:
        return
    eta.measured("forward", _held_out(job, len(outcome.table))[0], seconds)


def _choose_start(job: TuneJob, store: _Store,
                  note: Callable[[PhaseNote], None]) -> tuple[GainSpace, CheckEntry | None]:
    """The space with the chosen start (checkpointed), and the start's check if it was checked."""
    if not job.start_candidates:
        return job.space, None
    st = store.state
    if st.start_choice is None:
        s, v = job.settings, job.verification
        t_final = v.t_final or job.scenario.t_final
        steps = round(t_final / (v.dt or job.scenario.dt))
        batch = min(s.check_paths, v.batch)
        dtype = "float32" if v.screened or v.dtype == "float32" else "float64"
        count = len(job.start_candidates)
        model = eta.model_seconds(batch * count, steps, compiled=s.compile or v.compile, dtype=dtype,
                                  forwards=-(-s.check_paths // batch))
        note(PhaseNote(phase="start choice", doing=f"checking the start candidates {' / '.join(job.start_candidates)} "
                       f"on {s.check_paths} check paths of {t_final:g} s", expect_s=eta.expect("forward", model),
                       compiling=eta.compiles(s.compile or v.compile, ("check", count, batch, dtype, steps))))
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
          progress: Callable | None, notes: Callable[[PhaseNote], None] | None) -> TuneResult:
    def on_state(state: TunerState) -> None:
        store.state.tuner = state.to_dict()
        store.save()

    resume = None if store.state.tuner is None else TunerState.from_dict(store.state.tuner)
    try:
        result = tune(job.scenario, space, settings=job.settings, weights=job.weights, verification=job.verification,
                      resume=resume, checkpoint=on_state, callback=progress, start_check=start_check,
                      notes=notes)
    except TuningInterrupted as exc:
        raise store.interrupted(exc.iteration) from None
    store.state.phase = "tuned"
    store.save()
    return result


def _random_search(job: TuneJob, store: _Store, progress: Callable | None,
                   note: Callable[[PhaseNote], None]) -> RandomSearchState | None:
    """The baseline's pick (checkpointed), or None without one."""
    if not job.random_search or store.state.random_search is not None:
        return store.state.random_search
    s = job.settings
    horizon, dt = minibatch_horizon(job.scenario, s)
    steps = round(horizon / dt)
    paths_each, _ = baseline_budget(s, steps, job.random_search)
    model = eta.model_seconds(paths_each * min(10, job.random_search), steps, compiled=s.compile, dtype=s.dtype,
                              forwards=-(-job.random_search // 10))
    note(PhaseNote(phase="random search", doing=f"the baseline: {job.random_search} candidates of {paths_each} paths "
                   f"x {horizon:g} s, then the best through the check", expect_s=eta.expect("forward", model),
                   compiling=eta.compiles(s.compile, ("random search", min(10, job.random_search), paths_each, steps))))
    rs = random_search(job.scenario, job.space, candidates=job.random_search, settings=job.settings,
                       weights=job.weights, verification=job.verification, progress=progress)
    store.state.random_search = RandomSearchState.of(rs, gains=gains_payload(rs.gains))
    store.save()
    return store.state.random_search


def _artifact(job: TuneJob, space: GainSpace, result: TuneResult, outcome: FinalOutcome, refs: dict[str, Gains],
              st: JobState) -> RunArtifact:
    """What gains.json holds: the returned gains and their claim, the table, how they were made."""
    # Table: the returned gains first, then the references (the start column only if it differs).
    table_reports = dict(outcome.table)
    if outcome.source.is_start:
        table_reports = {"returned (start)": outcome.report, **table_reports}
    variant = job.scenario.options.variant
    table_gains = {"tuned": result.gains, "returned (start)": outcome.gains, "start": space.start, **refs}
    table = comparison_table(table_reports)
    gains_txt = gains_table({"returned": gains_payload(outcome.gains, variant),
                             **{k: gains_payload(v, variant) for k, v in refs.items()}})
    mb_horizon, mb_dt = minibatch_horizon(job.scenario, job.settings)
    t_final = job.verification.t_final or job.scenario.t_final
    return RunArtifact(
        scenario={"name": job.scenario.name, **job.scenario_info.to_dict(), "t_final": t_final,
                  "dt": job.verification.dt or job.scenario.dt, "feasibility": job.scenario.feasibility(t_final),
                  "notes": job.scenario.notes},
        gains=gains_payload(outcome.gains, variant),
        verified=outcome.report.verified,
        selected=str(outcome.source),
        verification=outcome.report,
        comparison={name: ComparisonColumn(verification=rep, gains=gains_payload(table_gains[name], variant))
                    for name, rep in table_reports.items()},
        table=table,
        gains_table=gains_txt,
        start={"gains": gains_payload(space.start, variant), "check": result.state.start_check.to_dict(),
               "chosen": None if st.start_choice is None else st.start_choice.name,
               "candidates": None if st.start_choice is None else st.start_choice.to_dict()["checks"]},
        tuning={"settings": job.settings.to_dict(), "weights": job.weights.to_dict(), "tune": list(job.space.tune),
                "c_min": job.space.c_min, "box": {k: list(v) for k, v in job.space.box.items()},
                "kb_limit": None if job.space.kb_limit is None else list(job.space.kb_limit),
                "stopped": str(result.stopped), "iterations_run": result.state.iteration,
                "selected_before_verification": str(result.source), "passed_check": result.passed_check,
                "frontier": [r.to_dict() for r in result.frontier],
                "budget_path_steps": result.state.iteration * job.settings.paths * round(mb_horizon / mb_dt),
                "wall_s": result.state.wall_s},
        verification_settings=dataclasses.asdict(job.verification),
        random_search=st.random_search,
        history=tuple(result.history),
        command=" ".join(job.command),
        argv=list(job.command),
        seeds={"seed": job.settings.seed, "tune": list(role_range(job.settings.seed, "tune")),
               "check": list(role_range(job.settings.seed, "check")),
               "verify": outcome.report.seeds, "verify_batch": job.verification.batch},
        versions=versions(),
        exit_code=EXIT_VERIFIED if outcome.report.verified else EXIT_NOT_VERIFIED,
    )


def _write_results(store: _Store, art: RunArtifact, result: TuneResult, outcome: FinalOutcome) -> None:
    """gains.json, history.csv, report.txt (rank 0), then the checkpoint's final phase."""
    if distributed.is_main():
        write_json(store.out / "gains.json", art.to_dict())
        write_csv(store.out / "history.csv", [r.to_dict() for r in result.history])
        atomic_write_text(store.out / "report.txt", art.table + "\n\n" + art.gains_table + "\n\n"
                          + outcome.report.line() + "\n")
    store.state.phase = "done"
    store.state.final = art
    store.save()
