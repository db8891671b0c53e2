"""One tuning job end to end: tune -> (baseline) -> held-out verification -> files.

The CLI builds a `TuneJob` and calls `run_job`; library users can do the same. Files written
to the output folder (all atomically):

    checkpoint.pt   the resumable state (phase, tuner state, baseline result)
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
from cfc_torch import Gains, Scenario
from cfc_torch.gains import default_zeta_m

from . import __version__, distributed
from .cost import CostWeights
from .fingerprint import content as scenario_content
from .fingerprint import describe_differences
from .io import atomic_write_text, jsonable, load_checkpoint, save_checkpoint, write_csv, write_json
from .checks import CheckEntry, choose_start
from .ledger import ledgers_in
from .optimise import TuningInterrupted, tune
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
    "RunError",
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


def gains_payload(gains: Gains) -> dict[str, Any]:
    """Gains.to_dict() with zeta_m written out (SPEC §3.5's default when it was tied to ζ)."""
    d = gains.to_dict()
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
        references: extra gain sets for the table (e.g. {"paper": scenario.paper_gains}).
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
    references: dict[str, Gains] = field(default_factory=dict)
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
            "verification": dataclasses.asdict(self.verification),
            "tune": list(self.space.tune),
            "c_min": self.space.c_min,
            "box": {k: list(v) for k, v in self.space.box.items()},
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


def run_job(
    job: TuneJob,
    *,
    resume: bool = False,
    progress: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    phase_progress: Callable[[str, int, int], None] | None = None,
) -> JobResult:
    """Run (or resume) a job; returns the exit code (0 verified, 3 not verified) and the payload.

    Raises RunError for a bad output folder, TuningInterrupted on Ctrl-C (checkpoint saved).
    """
    out = Path(job.out)
    ckpt_path = out / "checkpoint.pt"
    fp = job.fingerprint()
    if resume:
        if not ckpt_path.is_file():
            raise RunError(f"--resume: {ckpt_path} does not exist; run without --resume to start this job")
        ckpt = load_checkpoint(ckpt_path)
        if ckpt.get("job") != fp:
            raise RunError(
                f"--resume: {ckpt_path} belongs to another job; it differs in "
                f"{describe_differences(ckpt.get('job'), fp) or 'its format'} (checkpoint -> this command). "
                "Resume with the original scenario, plant and settings, or pick a new --out"
            )
    else:
        if ckpt_path.exists():
            raise RunError(f"{out} already holds a run ({ckpt_path}); pass --resume to continue it, or pick a new --out")
        ckpt = {"job": fp, "phase": "tuning", "tuner": None, "random_search": None, "final": None}
    out.mkdir(parents=True, exist_ok=True)

    def save() -> None:
        if distributed.is_main():  # under torchrun every rank holds the same state; rank 0 writes
            save_checkpoint(ckpt_path, ckpt)

    distributed.barrier()  # every rank has looked at the folder before rank 0 writes to it
    if not resume:
        save()  # from here on the folder belongs to this job, and --resume can continue it

    if ckpt["phase"] == "done" and ckpt.get("final") is not None:
        payload = ckpt["final"]
        return JobResult(exit_code=payload["exit_code"], outcome=None, payload=payload, table=payload["table"])

    def on_state(state: dict[str, Any]) -> None:
        ckpt["tuner"] = state
        save()

    space, start_name, start_check = job.space, None, None
    if job.start_candidates:
        choice = ckpt.get("start_choice")
        if choice is None:
            try:
                name, entries = choose_start(job.scenario, job.start_candidates, settings=job.settings,
                                             weights=job.weights, verification=job.verification)
            except KeyboardInterrupt:
                raise TuningInterrupted(0, str(ckpt_path)) from None
            choice = {"name": name, "gains": gains_payload(job.start_candidates[name]),
                      "checks": {k: e.to_dict() for k, e in entries.items()}}
            ckpt["start_choice"] = choice
            save()
        start_name, start_check = choice["name"], CheckEntry.from_dict(choice["checks"][choice["name"]])
        space = dataclasses.replace(job.space, start=job.start_candidates[start_name])
    try:
        result = tune(job.scenario, space, settings=job.settings, weights=job.weights,
                      verification=job.verification, resume=ckpt["tuner"], checkpoint=on_state, callback=progress,
                      start_check=start_check)
    except TuningInterrupted as exc:
        raise TuningInterrupted(exc.iteration, str(ckpt_path)) from None
    ckpt["phase"] = "tuned"
    save()

    try:
        rs_info = ckpt["random_search"]
        if job.random_search and rs_info is None:
            rs = random_search(job.scenario, job.space, candidates=job.random_search, settings=job.settings,
                               weights=job.weights, verification=job.verification,
                               progress=(lambda d, t: phase_progress("random search", d, t)) if phase_progress else None)
            rs_info = {"gains": gains_payload(rs.gains), "passed_check": rs.passed_check, "source": rs.source,
                       "candidates": rs.candidates, "checks": rs.checks, "paths_each": rs.paths_each,
                       "budget_path_steps": rs.budget_path_steps, "wall_s": rs.wall_s}
            ckpt["random_search"] = rs_info
            save()

        refs = dict(job.references)
        if rs_info is not None:
            refs["random search"] = Gains.from_dict(rs_info["gains"])
        with ledgers_in(out / "ledger"):  # finished held-out batches survive an interruption
            outcome = select_and_verify(
                job.scenario, result.gains, source=result.source, start=space.start,
                start_passed_check=result.start_passed_check, references=refs, verification=job.verification,
                weights=job.weights,
                progress=(lambda d, t: phase_progress("verification", d, t)) if phase_progress else None,
            )
    except KeyboardInterrupt:
        raise TuningInterrupted(result.state.iteration, str(ckpt_path)) from None

    # Table: the returned gains first, then the references (the start column only if it differs).
    table_reports = dict(outcome.table)
    if outcome.source.startswith("start"):
        table_reports = {"returned (start)": outcome.report, **table_reports}
    table_gains = {"tuned": result.gains, "returned (start)": outcome.gains, "start": space.start, **refs}
    table = comparison_table(table_reports)
    gains_txt = gains_table({"returned": gains_payload(outcome.gains),
                             **{k: gains_payload(v) for k, v in refs.items()}})
    mb_horizon, mb_dt = minibatch_horizon(job.scenario, job.settings)
    steps = round(mb_horizon / mb_dt)
    payload: dict[str, Any] = {
        "scenario": {"name": job.scenario.name, **job.scenario_info,
                     "t_final": job.verification.t_final or job.scenario.t_final,
                     "dt": job.verification.dt or job.scenario.dt,
                     "feasibility": job.scenario.feasibility(job.verification.t_final or job.scenario.t_final),
                     "notes": job.scenario.notes},
        "gains": gains_payload(outcome.gains),
        "verified": outcome.report.verified,
        "selected": outcome.source,
        "verification": outcome.report.to_dict(),
        "comparison": {name: {"verification": rep.to_dict(), "gains": gains_payload(table_gains[name])}
                       for name, rep in table_reports.items()},
        "table": table,
        "gains_table": gains_txt,
        "start": {"gains": gains_payload(space.start), "check": result.state.start_check.to_dict(), "chosen": start_name,
                  "candidates": (ckpt.get("start_choice") or {}).get("checks")},
        "tuning": {"settings": job.settings.to_dict(), "weights": job.weights.to_dict(), "tune": list(job.space.tune),
                   "c_min": job.space.c_min, "box": {k: list(v) for k, v in job.space.box.items()},
                   "stopped": result.stopped, "iterations_run": result.state.iteration,
                   "selected_before_verification": result.source, "passed_check": result.passed_check,
                   "budget_path_steps": result.state.iteration * job.settings.paths * steps,
                   "wall_s": result.state.wall_s},
        "verification_settings": dataclasses.asdict(job.verification),
        "random_search": rs_info,
        "history": result.history,
        "command": " ".join(job.command),
        "argv": list(job.command),
        "seeds": {"seed": job.settings.seed, "tune": list(role_range(job.settings.seed, "tune")),
                  "check": list(role_range(job.settings.seed, "check")),
                  "verify": outcome.report.seeds, "verify_batch": job.verification.batch},
        "versions": versions(),
    }
    code = EXIT_VERIFIED if outcome.report.verified else EXIT_NOT_VERIFIED
    payload["exit_code"] = code
    if distributed.is_main():
        write_json(out / "gains.json", payload)
        write_csv(out / "history.csv", result.history)
        atomic_write_text(out / "report.txt", table + "\n\n" + gains_txt + "\n\n" + outcome.report.line() + "\n")
    ckpt["phase"] = "done"
    ckpt["final"] = jsonable(payload)  # JSON-like types only: the weights_only loader accepts them
    save()
    return JobResult(exit_code=code, outcome=outcome, payload=payload, table=table)

