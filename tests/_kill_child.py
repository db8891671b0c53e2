"""Run `python -m tuning.cli` and SIGKILL it at a chosen point (a helper of test_crash_safety.py).

    CFC_KILL_AT=EVENT:K python -m _kill_child ARGS...     (this folder on PYTHONPATH)

EVENT is one of
    sim-tune, sim-check, sim-random-search, sim-verify
        the K-th simulate call of that phase (the optimiser's minibatches and finite
        differences; check batches, the start choice's included; the random search;
        held-out verification), killed as it starts;
    ckpt-partial     the K-th write of checkpoint.pt, killed with half its bytes in the temp file;
    ckpt-written     right after the K-th write of checkpoint.pt has completed;
    gains-written    right after gains.json has been written (before the final checkpoint).
Nothing in the package knows about this: the hooks are monkeypatches of this process only.
"""

from __future__ import annotations

import os
import runpy
import signal
import sys
from pathlib import Path

import cfc_torch
from tuning import io as tio
from tuning.seeds import BLOCK_SIZE, ROLES

EVENT, K = os.environ["CFC_KILL_AT"].rsplit(":", 1)
K = int(K)
counts: dict[str, int] = {}


def _die() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _count(event: str) -> bool:
    counts[event] = counts.get(event, 0) + 1
    return event == EVENT and counts[event] == K


def _phase(caller: str, seed: int | None) -> str:
    if caller.endswith("random_search.py"):
        return "random-search"
    if caller.endswith(("optimise.py", "gradient.py")):  # the minibatches and their probes
        return "tune"
    offset = (seed or 0) % BLOCK_SIZE
    return "check" if ROLES["check"][0] <= offset < ROLES["check"][1] else "verify"


real_simulate = cfc_torch.simulate


def simulate(*args, **kwargs):
    if _count("sim-" + _phase(sys._getframe(1).f_code.co_filename, kwargs.get("seed"))):
        _die()
    return real_simulate(*args, **kwargs)


real_write = tio.atomic_write_bytes


def atomic_write_bytes(path, data):
    name = Path(path).name
    if name == "checkpoint.pt" and _count("ckpt-partial"):
        fd, _ = tio._open_temp(Path(path))
        os.write(fd, data[: len(data) // 2])
        _die()
    real_write(path, data)
    if name == "checkpoint.pt" and _count("ckpt-written"):
        _die()
    if name == "gains.json" and _count("gains-written"):
        _die()


cfc_torch.simulate = simulate
tio.atomic_write_bytes = atomic_write_bytes
sys.argv[0] = "tuning.cli"
runpy.run_module("tuning.cli", run_name="__main__", alter_sys=True)
