"""cfc-tune: tune the gains of a scenario, verify them on held-out noise, print and write the result."""

from __future__ import annotations

import importlib.util
import shlex
import sys
from pathlib import Path
from typing import Any

import torch

import cfc_torch

from .. import distributed, eta
from ..config import ConfigError
from ..io import CheckpointError, remove_stale_temps
from ..job import START_MODES, TuneRequest, tune_job
from ..optimise import TuningInterrupted
from ..params import ParamError
from ..process import allow_recompiles
from ..records import IterationRecord, PhaseNote
from ..run import JobResult, RunError, TuneJob, run_job
from ..seeds import SeedError
from ..settings import minibatch_horizon
from .exits import fail, interrupted
from .parsers import RESUME_MODES, as_request, tune_parser
from .preflight import check_out, check_threads
from .progress import COMPILING_FIRST, Console, Heartbeat, Progress, phase_line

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
    console = Console()
    bar = _Bars(job.settings.iterations, enabled=not args.no_progress, console=console)
    console.line(_banner(job, args.start))
    figures = _figures_wanted(args.plots, console)
    try:
        restart = distributed.restarted() and (job.out / "checkpoint.pt").exists()  # torchrun --max-restarts
        res = run_job(job, resume=resume or restart, progress=bar.iteration, phase_progress=bar.phase,
                      notes=bar.note)
        bar.end_phases()
        _print_result(job, res)
        if figures and distributed.is_main():
            _plots(job, res, bar)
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
        bar.close()
        return fail(str(exc))
    except distributed.RankFailure as exc:
        bar.close()
        return distributed.report_failure(exc)
    bar.close()
    return distributed.exit_code(res.exit_code)


def _figures_wanted(plots: bool | None, console: Console) -> bool:
    """Figures unless --no-plots, where matplotlib is importable (--plots: the same)."""
    if plots is False:
        return False
    if importlib.util.find_spec("matplotlib") is None:
        console.line("figures: matplotlib is not importable, so no trajectories.png and history.png "
                     "(pip install matplotlib; --no-plots says so without this line)")
        return False
    return True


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
    """What cfc-tune says on stderr while it runs: a line per phase (also with --no-progress), the
    tuner's progress bar (one line per iteration), one bar per later phase, and a heartbeat line
    whenever nothing else was written for 25 s."""

    def __init__(self, iterations: int, *, enabled: bool, console: Console) -> None:
        self.enabled, self.console = enabled, console
        self.bar = Progress(iterations, label="tune", enabled=enabled, console=console)
        self.phases: dict[str, Progress] = {}
        self.compiling: dict[str, bool] = {}
        self.heartbeat = Heartbeat(console) if enabled else None

    def note(self, note: PhaseNote) -> None:
        """A phase about to start (a line), or a step within one (the heartbeat's words)."""
        if self.heartbeat is not None:
            self.heartbeat.doing(f"{note.phase}: {note.doing}" + (COMPILING_FIRST if note.compiling else ""))
        if note.inner:
            return
        self.compiling[note.phase] = note.compiling
        if note.phase == "tune":
            self.bar.compiling = note.compiling
        self.console.line(phase_line(note))

    def iteration(self, record: IterationRecord, state: Any) -> None:
        best = record.best_passing_score
        info = (f"cost {record.cost:.4g} viol {record.violation_fraction:.3f} "
                f"best passing check {'-' if best is None else f'{best:.4g}'}")
        self.bar.update(record.iteration, info)
        if self.heartbeat is not None:
            self.heartbeat.compiled()

    def phase(self, name: str, done: int, total: int) -> None:
        if name not in self.phases:
            self.bar.close()
            self.phases[name] = Progress(total, label=name, enabled=self.enabled, console=self.console,
                                         compiling=self.compiling.get(name, False))
        self.phases[name].update(done)
        if done > 0 and self.heartbeat is not None:
            self.heartbeat.compiled()

    def end_phases(self) -> None:
        self.bar.close()
        for p in self.phases.values():
            p.close()

    def close(self) -> None:
        self.end_phases()
        if self.heartbeat is not None:
            self.heartbeat.stop()
            self.heartbeat = None


def _print_result(job: TuneJob, res: JobResult) -> None:
    art = res.artifact
    print(res.table)
    print()
    print(art.gains_table)
    print()
    print(("VERIFIED: " if art.verified else "NOT VERIFIED: ") + art.verification.reason
          + f" [returned: {art.selected}]")
    print(f"wrote {job.out / 'gains.json'}, {job.out / 'history.csv'}, {job.out / 'report.txt'}")


def _plots(job: TuneJob, res: JobResult, bar: _Bars) -> None:
    """The figures: the table's designs on the same held-out paths (the run's recorded ones, else a
    new recorded run on the same noise), and the history."""
    from ..plots import plot_history, plot_trajectories
    from ..seeds import seed_for
    from ..trajectories import TRANSIENT_PATHS

    art, recorded = res.artifact, res.recorded
    names = [k for k in art.comparison if k != "returned (start)"]  # that column is the start's, drawn once
    returned = "tuned"
    if "returned (start)" in art.comparison:
        same = art.comparison["returned (start)"].gains
        returned = next((k for k in names if art.comparison[k].gains == same), "start")
    t_final = job.verification.t_final or job.scenario.t_final
    steps = round(t_final / (job.verification.dt or job.scenario.dt))
    compiled = job.settings.compile or job.verification.compile
    if recorded is None:  # a finished run resumed: draw its designs again on the same noise
        designs = {name: cfc_torch.Design.from_dict(dict(art.comparison[name].gains)) for name in names}
        model = eta.model_seconds(TRANSIENT_PATHS * len(names), steps, compiled=compiled)
        comp = eta.compiles(compiled, ("record", len(names), TRANSIENT_PATHS, steps))
    else:
        designs, model, comp = None, 0.0, False
    bar.note(PhaseNote(phase="figures", doing=f"trajectories.png ({len(names)} designs, {TRANSIENT_PATHS} "
                       f"held-out paths of {t_final:g} s{', simulated again' if recorded is None else ''})"
                       + (" and history.png" if art.history else ""),
                       expect_s=eta.expect("forward", model) + 5.0, compiling=comp))
    plot_trajectories(job.scenario, designs, job.out / "trajectories.png", paths=TRANSIENT_PATHS,
                      seed=seed_for(job.settings.seed, "verify", 99_999), t_final=t_final,
                      dt=job.verification.dt or job.scenario.dt, compile=compiled, recorded=recorded,
                      returned=returned)
    wrote = [job.out / "trajectories.png"]
    if art.history:
        plot_history(art.history, job.out / "history.png")
        wrote.append(job.out / "history.png")
    print("wrote " + ", ".join(str(w) for w in wrote))
