"""A cfc-tune run killed outright (SIGKILL) at any point resumes to the result of a run left alone.

Each case starts `python -m tuning.cli` through tests/_kill_child.py, which kills the process
at one point (a simulate call of a phase, or a checkpoint write cut short or just completed),
then resumes the folder in this process with --resume (or --resume auto) and compares the
gains, the history, the random search and the verification counts with an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tuning import cli

HERE = Path(__file__).resolve().parent
ARGS = ["--preset", "paper-example-1", "--iterations", "3", "--paths", "4", "--horizon", "0.05", "--check-every", "1",
        "--check-paths", "4", "--verify-paths", "8", "--verify-batch", "4", "--random-search", "2", "--no-progress",
        "--no-compile"]


def _outcome(folder: Path) -> dict:
    """What must not depend on interruptions: gains, history (without timings), checks, counts."""
    data = json.loads((folder / "gains.json").read_text())
    rs = data["random_search"]
    return {
        "gains": data["gains"],
        "selected": data["selected"],
        "history": [{k: v for k, v in h.items() if k != "wall_s"} for h in data["history"]],
        "start": data["start"]["candidates"],
        "random_search": {k: rs[k] for k in ("gains", "passed_check", "candidates", "checks")},
        "verification": {name: (c["verification"]["violations"], c["verification"]["paths"],
                                c["verification"]["failed"]) for name, c in data["comparison"].items()},
        "exit_code": data["exit_code"],
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("reference") / "run"
    assert cli.tune_main([*ARGS, "--out", str(out)]) == 3
    return _outcome(out)


def _killed_then_resumed(tmp_path: Path, kill_at: str, resume: str = "on") -> Path:
    out = tmp_path / "run"
    env = dict(os.environ, CFC_KILL_AT=kill_at, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent)]))
    res = subprocess.run([sys.executable, "-m", "_kill_child", *ARGS, "--out", str(out)], env=env,
                         capture_output=True, text=True, check=False, timeout=600)
    assert res.returncode == -signal.SIGKILL, f"the run was not killed at {kill_at}: rc {res.returncode}\n{res.stderr}"
    if not kill_at.startswith("gains"):
        assert not (out / "gains.json").exists(), "the killed run finished"
    flag = ["--resume"] if resume == "on" else ["--resume", resume]
    assert cli.tune_main([*ARGS, "--out", str(out), *flag]) == 3
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")], "a killed write's temp file is left"
    return out


@pytest.mark.parametrize("kill_at", [
    "ckpt-partial:4",  # while a tuning checkpoint is written: half its bytes in the temp file
    "sim-verify:2",  # in the held-out verification, the second batch
])
@pytest.mark.slow
def test_a_kill_resumes_to_the_same_result(tmp_path, reference, kill_at):
    assert _outcome(_killed_then_resumed(tmp_path, kill_at)) == reference


@pytest.mark.slow
@pytest.mark.parametrize("kill_at,resume", [
    ("sim-check:1", "on"),  # choosing the start (the first check batch)
    ("sim-tune:3", "on"),  # the second iteration's minibatch
    ("ckpt-written:3", "on"),  # just after a checkpoint was renamed into place
    ("sim-random-search:1", "on"),  # in the random search
    ("gains-written:1", "on"),  # after gains.json, before the final checkpoint
    ("ckpt-partial:1", "auto"),  # the very first checkpoint cut short: nothing to resume, auto starts afresh
])
def test_a_kill_anywhere_resumes_to_the_same_result(tmp_path, reference, kill_at, resume):
    assert _outcome(_killed_then_resumed(tmp_path, kill_at, resume)) == reference


@pytest.mark.slow
def test_resume_auto_runs_continues_and_refuses_another_job(tmp_path, capsys):
    out = tmp_path / "run"
    small = ["--preset", "paper-example-1", "--iterations", "1", "--paths", "4", "--horizon", "0.05", "--start",
             "gentle", "--check-paths", "4", "--verify-paths", "4", "--no-progress", "--no-compile"]
    assert cli.tune_main([*small, "--out", str(out), "--resume", "auto"]) == 3  # nothing there: a fresh run
    first = json.loads((out / "gains.json").read_text())
    capsys.readouterr()
    assert cli.tune_main([*small, "--out", str(out), "--resume", "auto"]) == 3  # a finished run: reprinted
    assert json.loads((out / "gains.json").read_text())["gains"] == first["gains"]
    assert "NOT VERIFIED" in capsys.readouterr().out
    assert cli.tune_main([*small, "--paths", "5", "--out", str(out), "--resume", "auto"]) == 2
    err = capsys.readouterr().err
    assert "belongs to another job" in err and "settings.paths (4 -> 5)" in err
    assert cli.tune_main([*small, "--horizon", "0.06", "--out", str(out), "--resume=auto"]) == 2
    err = capsys.readouterr().err
    assert "scenario.t_final (0.05 -> 0.06)" in err


def _job(out: Path):
    import dataclasses

    import cfc_torch
    from tuning.cost import CostWeights
    from tuning.optimise import TunerSettings
    from tuning.params import GainSpace, gentle_start
    from tuning.run import TuneJob
    from tuning.verify import VerificationSettings

    sc = dataclasses.replace(cfc_torch.presets.paper_example_1(), t_final=0.05)
    return TuneJob(
        scenario=sc,
        space=GainSpace(start=gentle_start(sc.paper_gains, sc.n), n=sc.n),
        settings=TunerSettings(iterations=4, paths=4, check_every=1, check_paths=4),
        weights=CostWeights(),
        verification=VerificationSettings(paths=8, batch=4, t_final=sc.t_final, dt=sc.dt),
        references={"paper": sc.paper_gains},
        random_search=3,
        out=out,
    )


def _process_state():
    import warnings

    import torch

    mask = os.umask(0o022)
    os.umask(mask)
    return list(warnings.filters), torch.get_num_threads(), torch.get_default_dtype(), mask


@pytest.mark.slow
def test_a_tune_interrupted_and_resumed_five_times_ends_where_an_uninterrupted_one_does(tmp_path):
    from tuning.optimise import TuningInterrupted
    from tuning.run import run_job

    before = _process_state()
    ref = run_job(_job(tmp_path / "ref"))
    # The first run may import torch._dynamo (torch.optim does, lazily), and sympy then adds its own
    # warning filter: compare the filters from after the first run on, the rest from the start.
    after_first = _process_state()
    assert after_first[1:] == before[1:], "the library left a process-wide setting changed"
    # Ctrl-C after iterations 1, 2 and 3 of 4, in the random search and in the verification.
    stops = [("iteration", 1), ("iteration", 2), ("iteration", 3), ("random search", 3), ("verification", 4)]
    seen: list[tuple[str, int]] = []

    def progress(record, state):
        if stops and stops[0] == ("iteration", record["iteration"]):
            seen.append(stops.pop(0))
            raise KeyboardInterrupt

    def phase(name, done, total):
        if stops and stops[0] == (name, done):
            seen.append(stops.pop(0))
            raise KeyboardInterrupt

    out, resume, interrupted = tmp_path / "run", False, 0
    while True:
        try:
            got = run_job(_job(out), resume=resume, progress=progress, phase_progress=phase)
            break
        except TuningInterrupted:
            interrupted += 1
            resume = True
    assert interrupted == 5 and not stops, seen
    assert _process_state() == after_first, "interrupted and resumed runs left a process-wide setting changed"
    strip = [{k: v for k, v in h.items() if k != "wall_s"} for h in got.payload["history"]]
    assert strip == [{k: v for k, v in h.items() if k != "wall_s"} for h in ref.payload["history"]]
    assert got.payload["gains"] == ref.payload["gains"] and got.exit_code == ref.exit_code
    assert got.payload["random_search"]["gains"] == ref.payload["random_search"]["gains"]
    for name, column in ref.payload["comparison"].items():
        assert got.payload["comparison"][name]["verification"]["violations"] == column["verification"]["violations"]
