"""Intra-op threads for a long phase, chosen by measuring on the machine it runs on.

Two intra-op threads split a step's loop over the paths; whether that pays depends on the
machine and on what else runs there (measured on the project's 2-core machine, compiled f32
forward of 4,000 paths: faster with two threads on a quiet machine, ten times slower with
another process on the second core, where the OpenMP team waits for a busy core). So a phase
that runs many batches times a short probe with each candidate count and keeps the fastest.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator

import torch

__all__ = ["available_cores", "intra_op_threads", "probe_threads"]


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity API (macOS): the machine's count
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def intra_op_threads(count: int) -> Iterator[None]:
    """torch's intra-op thread count set to `count` inside the block, restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def probe_threads(run: Callable[[], None], counts: tuple[int, ...]) -> tuple[int, dict[int, float]]:
    """(the fastest count, {count: seconds}) for `run` (a short piece of the phase's work).

    `run` is called once first (it may compile), then once per count, timed; the fewest threads
    win ties within 10 % (they leave a core to the rest of the machine).
    """
    run()
    times: dict[int, float] = {}
    for k in counts:
        with intra_op_threads(k):
            t0 = time.perf_counter()
            run()
            times[k] = time.perf_counter() - t0
    best = min(counts)
    for k in sorted(counts):
        if times[k] < 0.9 * times[best]:
            best = k
    return best, times
