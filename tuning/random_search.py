"""The baseline: random search over the same box with the same simulation budget.

Candidates are drawn log-uniformly in the tuner's box (GainSpace.sample), each simulated on the
same minibatch noise (common random numbers) with as many paths as give the tuner's budget:
candidates x paths_each x steps = iterations x paths x steps of the tuner's minibatches (path-
steps simulated; the tuner's backward passes come on top of that, so the baseline gets somewhat
*more* wall time, not less). They are ranked by the same cost; the best few (as many as the
tuner had checks) go through the same check batch, and the best passing one is the baseline's
pick, verified on the same held-out noise as the tuned gains.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch

import cfc_torch
from cfc_torch import Gains, Scenario, ScenarioWarning

from . import distributed
from .cost import CostWeights, cost
from .checks import better, check_entries
from .settings import TunerSettings, minibatch_horizon
from .params import GainSpace
from .records import CandidateCheck, RandomSearchRecord, ScreenedCandidate
from .seeds import seed_for
from .verify import VerificationSettings, check_feasible

__all__ = ["RandomSearchResult", "baseline_budget", "random_search"]


@dataclass(frozen=True, kw_only=True)
class RandomSearchResult(RandomSearchRecord[Gains, ScreenedCandidate, CandidateCheck]):
    """The baseline's pick and its bookkeeping (the fields of `tuning.records.RandomSearchRecord`).

    Attributes:
        gains: the best candidate passing the check (else the least violating checked one).
        candidates: one ScreenedCandidate per candidate, in draw order.
        checks: one CandidateCheck per shortlisted candidate.
        passed_check, source, paths_each, budget_path_steps, wall_s: as RandomSearchRecord's.
    """


def baseline_budget(settings: TunerSettings, steps: int, candidates: int) -> tuple[int, int]:
    """(paths per candidate, path-steps) matching the tuner's minibatch budget."""
    total = settings.iterations * settings.paths * steps
    return max(1, round(total / (candidates * steps))), total


def random_search(
    scenario: Scenario,
    space: GainSpace,
    *,
    candidates: int = 100,
    settings: TunerSettings = TunerSettings(),
    weights: CostWeights = CostWeights(),
    verification: VerificationSettings = VerificationSettings(),
    group: int = 10,
    progress: Callable[[int, int], None] | None = None,
) -> RandomSearchResult:
    """Random search with the tuner's box, budget, cost, check batch and seeds.

    Args:
        candidates: how many draws (the main job's baseline: 100).
        settings: the tuner's settings (horizon, dt, dtype, paths, iterations -> budget; seed;
            check_paths and check_every -> how many candidates are checked).
        group: candidates per simulate call (a population on common noise).
    """
    s = settings
    if not (isinstance(candidates, int) and candidates >= 1):
        raise ValueError(f"candidates = {candidates!r}; give an int >= 1")
    horizon, dt = minibatch_horizon(scenario, s)
    v_horizon = scenario.t_final if verification.t_final is None else verification.t_final
    check_feasible(scenario, max(horizon, v_horizon), s.allow_infeasible)
    steps = round(horizon / dt)
    paths_each, _ = baseline_budget(s, steps, candidates)
    dtype = torch.float32 if s.dtype == "float32" else torch.float64
    gen = torch.Generator().manual_seed(seed_for(s.seed, "tune", 99_999))  # draws, not noise
    thetas = space.sample(candidates, gen)
    noise_seed = seed_for(s.seed, "tune", 0)
    t0 = time.perf_counter()
    rows: list[ScreenedCandidate] = []
    if progress is not None:
        progress(0, candidates)
    starts = list(range(0, candidates, group))
    for g in distributed.batches_of(len(starts), distributed.rank(), distributed.world_size()):
        lo = starts[g]  # under torchrun each rank screens its own groups (round robin)
        th = thetas[lo: lo + group]
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", ScenarioWarning)
            res = cfc_torch.simulate(scenario, space.to_gains(th), t_final=horizon, dt=dt, n_paths=paths_each,
                                     seed=noise_seed, dtype=dtype, record_every=None,
                                     barrier_onset=weights.barrier_onset, compile=s.compile)
            cv = cost(res, weights)
        for j in range(th.shape[0]):
            rows.append(ScreenedCandidate(index=lo + j, cost=float(cv.total[j]),
                                          violation_fraction=float(cv.violation_fraction[j]),
                                          gains=space.describe(th[j])))
        if progress is not None:
            progress(min(lo + group, candidates), candidates)
    rows = sorted((r for part in distributed.gather(rows) for r in part), key=lambda r: r.index)
    n_checks = (s.iterations // s.check_every if s.check_every else 0) + 1  # the tuner's checks of iterates
    order = sorted(range(candidates), key=lambda i: (rows[i].cost, i))
    short = order[: max(1, min(n_checks, candidates))]
    entries = check_entries(scenario, [space.to_gains(thetas[i]) for i in short], settings=s, weights=weights,
                            verification=verification)
    checks: list[CandidateCheck] = []
    best, best_i = None, short[0]
    for i, entry in zip(short, entries, strict=True):
        checks.append(CandidateCheck(index=i, check=entry))
        if better(entry, best):
            best, best_i = entry, i
    return RandomSearchResult(
        gains=space.to_gains(thetas[best_i]), passed_check=bool(best.passed),
        source=f"candidate {best_i + 1} of {candidates}", candidates=rows, checks=checks, paths_each=paths_each,
        budget_path_steps=paths_each * candidates * steps, wall_s=time.perf_counter() - t0,
    )

