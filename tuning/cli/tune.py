"""cfc-tune: tune the gains of a scenario, verify them on held-out noise, print and write the result."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any

import torch

import cfc_torch

from .. import distributed
from ..config import ConfigError
from ..io import CheckpointError, remove_stale_temps
from ..job import START_MODES, TuneRequest, tune_job
from ..optimise import TuningInterrupted
from ..params import ParamError
from ..process import allow_recompiles
from ..run import JobResult, RunError, TuneJob, run_job
from ..seeds import SeedError
from ..settings import minibatch_horizon
from .exits import fail, interrupted
from .parsers import RESUME_MODES, as_request, tune_parser
from .preflight import check_out, check_threads
from .progress import Progress

__all__ = ["tune_main"]


def tune_main(argv: list[str] | None = None) -> int:
    """Entry point of `cfc-tune`. Returns the exit code (0 verified, 3 not verified, 2 bad input, 130 Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = tune_parser().parse_args(argv)
    try:
        distributed.setup()  # under torchrun: join the group; rank 0 alone prints and writes
        distributed.mute_other_ranks()
        check_threads(args.threads)
        check_out(args.out)
        job = tune_job(as_request(TuneRequest, args), ["cfc-tune", *argv])
        resume = _resume_flag(job, args.resume)
    except (ValueError, SeedError) as exc:  # ConfigError, ParamError, CFCError, InfeasibleScenarioError ...
        return fail(str(exc))
    except KeyboardInterrupt:  # while reading the config or importing a plant: nothing started
        print("\ninterrupted before the run started; nothing saved", file=sys.stderr)
        return interrupted()
    torch.set_num_threads(args.threads or 1)
    remove_stale_temps(job.out)  # temp files of writes that a kill cut short
    allow_recompiles(job.settings.compile)
    bar = _Bars(job.settings.iterations, enabled=not args.no_progress)
    print(_banner(job, args.start), file=sys.stderr)
    try:
        restart = distributed.restarted() and (job.out / "checkpoint.pt").exists()  # torchrun --max-restarts
        res = run_job(job, resume=resume or restart, progress=bar.iteration, phase_progress=bar.phase)
    except TuningInterrupted as exc:
        bar.close()
        print(f"\ninterrupted after iteration {exc.iteration}; checkpoint saved to {exc.checkpoint}.\n"
              f"continue with: {_continue_with(argv)}", file=sys.stderr)
        return interrupted()
    except KeyboardInterrupt:  # landed outside the tuner's own handlers (e.g. before it started)
        bar.close()
        ckpt = Path(job.out) / "checkpoint.pt"
        saved = ckpt.exists()
        print(f"\ninterrupted; {f'checkpoint at {ckpt}' if saved else 'nothing saved yet'}.\n"
              f"continue with: {_continue_with(argv, resume=saved)}", file=sys.stderr)
        return interrupted()
    except (RunError, ParamError, ConfigError, CheckpointError) as exc:
        return fail(str(exc))
    except distributed.RankFailure as exc:
        return distributed.report_failure(exc)
    _print_result(job, res)
    if args.plots and distributed.is_main():
        _plots(job, res.payload)
    return distributed.exit_code(res.exit_code)


def _resume_flag(job: TuneJob, mode: str | None) -> bool:
    """run_job's resume for --resume MODE: 'on' always, 'auto' where a checkpoint exists, else never."""
    ckpt = Path(job.out) / "checkpoint.pt"
    if mode == "on" and not ckpt.is_file():
        raise RunError(f"--resume: {ckpt} does not exist; run without --resume (or with --resume auto) to start "
                       "this job")
    return mode == "on" or (mode == "auto" and ckpt.exists())


def _without_resume(argv: list[str]) -> list[str]:
    """argv without its --resume / --resume MODE / --resume=MODE."""
    out, skip = [], False
    for a in argv:
        if skip and a in RESUME_MODES:
            skip = False
            continue
        skip = a == "--resume"
        if not skip and not a.startswith("--resume="):
            out.append(a)
    return out


def _continue_with(argv: list[str], resume: bool = True) -> str:
    """The cfc-tune command line that continues an interrupted run (with --resume if it saved one)."""
    return shlex.join(["cfc-tune", *_without_resume(argv), *(["--resume"] if resume else [])])


def _banner(job: TuneJob, start: str) -> str:
    """The line that says what the run does: scenario, tuned gains, start, budget, output."""
    s = job.settings
    if job.start_candidates:
        origin = "the better of " + " / ".join(job.start_candidates) + " on the check batch"
    elif start not in START_MODES:
        origin = f"--start {start}"
    elif start == "gentle":
        origin = f"the gentle start (c_i = {job.space.c_min + 0.1:g})"
    else:
        origin = "the [start] of --config" if job.space.start is not job.scenario.paper_gains else "the paper gains"
    return (f"cfc-tune: {job.scenario.name}, tuning {','.join(job.space.tune)} "
            f"({job.space.dim} parameters) from {origin}; "
            f"{s.iterations} iterations x {s.paths} paths of {minibatch_horizon(job.scenario, s)[0]:g} s; "
            f"checks {s.check_paths} paths, verification {job.verification.paths} paths of "
            f"{job.scenario.t_final:g} s (dt {job.scenario.dt:g}); output {job.out}")


class _Bars:
    """The tuner's progress bar (one line per iteration) and one bar per later phase, on stderr."""

    def __init__(self, iterations: int, *, enabled: bool) -> None:
        self.enabled = enabled
        self.bar = Progress(iterations, label="tune", enabled=enabled)
        self.phases: dict[str, Progress] = {}

    def iteration(self, record: dict[str, Any], state: Any) -> None:
        best = record.get("best_verified_score")
        info = (f"cost {record['cost']:.4g} viol {record['violation_fraction']:.3f} "
                f"best verified {'-' if best is None else f'{best:.4g}'}")
        self.bar.update(record["iteration"], info)

    def phase(self, name: str, done: int, total: int) -> None:
        if name not in self.phases:
            self.phases[name] = Progress(total, label=name, enabled=self.enabled)
        self.phases[name].update(done)

    def close(self) -> None:
        self.bar.close()


def _print_result(job: TuneJob, res: JobResult) -> None:
    payload = res.payload
    print(res.table)
    print()
    print(payload["gains_table"])
    print()
    print(("VERIFIED: " if payload["verified"] else "NOT VERIFIED: ") + payload["verification"]["reason"]
          + f" [returned: {payload['selected']}]")
    print(f"wrote {job.out / 'gains.json'}, {job.out / 'history.csv'}, {job.out / 'report.txt'}")


def _plots(job: TuneJob, payload: dict[str, Any]) -> None:
    """--plots: three held-out paths of the returned gains and the references, and the history."""
    from ..plots import plot_history, plot_trajectories
    from ..seeds import seed_for

    refs = {"returned": cfc_torch.Design.from_dict(payload["gains"]), **job.references}
    plot_trajectories(job.scenario, refs, job.out / "trajectories.png", paths=3,
                      seed=seed_for(job.settings.seed, "verify", 99_999))
    if payload["history"]:
        plot_history(payload["history"], job.out / "history.png")
    print(f"wrote {job.out / 'trajectories.png'}, {job.out / 'history.png'}")
