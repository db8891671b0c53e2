"""Scale-out over torch.distributed: several processes (ranks), one answer.

Launched by ``torchrun`` (which sets WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR and
MASTER_PORT), `setup` joins the default process group: gloo on CPUs, and gloo for CPU
tensors plus NCCL for CUDA tensors where CUDA is available. Without those variables every
helper here answers as one process would (rank 0 of 1) and nothing is initialised; nothing is
initialised at import time either.

What the rest of `tuning` uses:

    rank(), world_size(), is_main()     who am I (0 of 1 without torchrun)
    batches_of(n, rank, world)          the global batch indices a rank simulates (round robin)
    gather(obj)                         every rank's object, in rank order, on every rank
    broadcast(obj)                      rank 0's object on every rank
    weighted_mean_grad(grad, count)     the gradient of a mean cost over the union of the ranks'
                                        paths (for a minibatch split over ranks)
    path_slice(n)                       this rank's contiguous share of n minibatch paths
    setup(), mute_other_ranks(),        for the command line: join the group, let rank 0 alone
    report_failure(exc), exit_code(c)   print, and exit as torchrun expects

A collective that fails (a rank died, or one is stuck past the timeout) raises `RankFailure`
on the surviving ranks instead of hanging. The timeout is `CFC_DIST_TIMEOUT` seconds
(default 600): the longest a rank may wait for the others in one collective, so it must
exceed the time of one verification batch.

Splitting a tuner's minibatch (tuning.gradient does it under torchrun, docs/scaling.md): every
rank draws the union batch's noise ε (steps, paths, r) from the iteration's seed, simulates
``ε[:, path_slice(paths)]``, back-propagates its own mean cost, then replaces its gradient by
``weighted_mean_grad(theta.grad, count)``. The cost is a mean over paths (tuning.cost), so
the path-count-weighted mean of the ranks' gradients is the gradient of the union's mean
cost (to float rounding), and it is bit-identical on every rank: every rank sums the same
gathered terms in rank order, so the optimiser steps stay in lockstep.
"""

from __future__ import annotations

import atexit
import contextlib
import datetime
import math
import os
import sys
import traceback
from collections.abc import Callable
from typing import Any, TypeVar

import torch

__all__ = [
    "ENV_TIMEOUT",
    "EXIT_RANK_FAILURE",
    "LaunchError",
    "RankFailure",
    "barrier",
    "batches_of",
    "broadcast",
    "exit_code",
    "gather",
    "is_main",
    "launched",
    "mute_other_ranks",
    "path_slice",
    "rank",
    "report_failure",
    "restarted",
    "setup",
    "timeout_s",
    "weighted_mean_grad",
    "world_size",
]

ENV_TIMEOUT = "CFC_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 600.0
EXIT_RANK_FAILURE = 1
_LAUNCH_VARS = ("WORLD_SIZE", "RANK", "MASTER_ADDR", "MASTER_PORT")

T = TypeVar("T")


class LaunchError(ValueError):
    """A torchrun environment that cannot be used (bad variables, a rendezvous that failed)."""


class RankFailure(RuntimeError):
    """The ranks cannot finish together: one died, did not answer within the timeout, or
    computed on other inputs than the others."""


# ---------------------------------------------------------------------------- set-up
def launched() -> bool:
    """True when the environment says torchrun (or an equivalent launcher) started this process."""
    return all(name in os.environ for name in _LAUNCH_VARS)


def timeout_s() -> float:
    """The collective timeout in seconds: $CFC_DIST_TIMEOUT, default 600."""
    raw = os.environ.get(ENV_TIMEOUT)
    if raw is None:
        return DEFAULT_TIMEOUT_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise LaunchError(f"{ENV_TIMEOUT} = {raw!r}; give the collective timeout in seconds, a number > 0 (e.g. 600)")
    return value


def _env_int(name: str) -> int:
    raw = os.environ[name]
    try:
        return int(raw)
    except ValueError:
        raise LaunchError(f"{name} = {raw!r}; torchrun sets it to an int (launch with torchrun)") from None


def _check_incomplete_launch() -> None:
    """Refuse WORLD_SIZE > 1 without the rest of a launcher's environment (the process would run alone)."""
    world = os.environ.get("WORLD_SIZE")
    missing = [name for name in _LAUNCH_VARS if name not in os.environ]
    if world is None or world.strip() == "1" or not missing:
        return
    ranks = world.strip() if world.strip().isdigit() else "N"
    raise LaunchError(f"WORLD_SIZE = {world!r}, but {', '.join(missing)} {'is' if len(missing) == 1 else 'are'} not "
                      "set, so this process would run alone; launch the command with torchrun, which sets them all "
                      f"(torchrun --standalone --nproc_per_node={ranks} --no-python cfc-tune ..., docs/scaling.md), "
                      "or unset WORLD_SIZE to run one process")


def setup() -> bool:
    """Join the default process group if torchrun launched this process; True if distributed.

    Idempotent (a second call, or a group the caller initialised, is kept). Raises LaunchError
    for an unusable environment (WORLD_SIZE > 1 without RANK, MASTER_ADDR and MASTER_PORT among
    them) or a rendezvous that failed.
    """
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return True
    _check_incomplete_launch()
    if not launched():
        return False
    if not dist.is_available():
        raise LaunchError("torchrun launched this process, but this torch build has no torch.distributed; "
                          "install a torch with distributed support or run one process")
    world, me = _env_int("WORLD_SIZE"), _env_int("RANK")
    if not (world >= 1 and 0 <= me < world):
        raise LaunchError(f"RANK = {me} with WORLD_SIZE = {world}; RANK must be in [0, WORLD_SIZE)")
    timeout = datetime.timedelta(seconds=timeout_s())
    backend = "gloo"
    if torch.cuda.is_available():
        # Object collectives and CPU tensors go through gloo, CUDA tensors through NCCL.
        backend = "cpu:gloo,cuda:nccl"
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())
    try:
        dist.init_process_group(backend, timeout=timeout, **_attempt_store(world, me, timeout))
    except (RuntimeError, ValueError) as exc:
        raise LaunchError(f"rank {me} of {world} could not join the process group at "
                          f"{os.environ['MASTER_ADDR']}:{os.environ['MASTER_PORT']} ({_first_line(exc)}); "
                          "check that every rank was started with the same rendezvous") from exc
    atexit.register(_teardown)
    return True


def _attempt_store(world: int, me: int, timeout: datetime.timedelta) -> dict[str, Any]:
    """Under torchrun, init_process_group's arguments for a store of this attempt's own keys.

    torchrun hands its workers the agent's TCPStore, which outlives a restart
    (--max-restarts): a restarted rank may read a peer address the failed attempt left
    there and fail to connect ("Connection refused"; pytorch/pytorch#135712). A prefix per
    attempt (TORCHELASTIC_RESTART_COUNT, the same on every worker of a torchrun group) keeps
    the attempts apart. Elsewhere: {} (env:// as usual).
    """
    import torch.distributed as dist

    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE", "").lower() != "true":
        return {}
    base = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), world, is_master=False,
                         timeout=timeout)
    attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")
    return {"store": dist.PrefixStore(f"cfc_torch/attempt_{attempt}", base), "rank": me, "world_size": world}


def _teardown() -> None:
    import torch.distributed as dist

    if dist.is_initialized():
        with contextlib.suppress(Exception):  # a group broken by a dead rank: the process exits anyway
            dist.destroy_process_group()


def exit_code(code: int) -> int:
    """The exit code to return: under torchrun, "finished, not verified" (3) becomes 0.

    torchrun counts every nonzero exit of a worker as a failure: it would print a failure
    report, exit 1 and, with --max-restarts, start the finished job again. Under torchrun the
    verdict is in the printed line and the JSON; other codes (bad input, Ctrl-C) stay.
    """
    return 0 if code == 3 and "TORCHELASTIC_RUN_ID" in os.environ else code


def restarted() -> bool:
    """True in a process that torchrun restarted (--max-restarts) after a failure."""
    return int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") or 0) > 0


# ---------------------------------------------------------------------------- who am I
def _group(group: Any = None) -> Any:
    """The group to use: the given one, the default one if initialised, else None (one process)."""
    import torch.distributed as dist

    if group is not None:
        if not (dist.is_available() and dist.is_initialized()):
            raise LaunchError("a process group was given but torch.distributed is not initialised; "
                              "call tuning.distributed.setup() (under torchrun) or init_process_group first")
        return group
    if dist.is_available() and dist.is_initialized():
        return dist.group.WORLD
    return None


def rank(group: Any = None) -> int:
    """This process's rank in the group (0 without torchrun)."""
    import torch.distributed as dist

    g = _group(group)
    return 0 if g is None else dist.get_rank(g)


def world_size(group: Any = None) -> int:
    """Ranks in the group (1 without torchrun)."""
    import torch.distributed as dist

    g = _group(group)
    return 1 if g is None else dist.get_world_size(g)


def is_main(group: Any = None) -> bool:
    """True on rank 0 (and in a single process): the rank that prints and writes files."""
    return rank(group) == 0


def batches_of(n_batches: int, rank: int, world: int, start: int = 0) -> range:
    """Global batch indices of `rank` among `world` ranks, from `start` on: start + rank, + world, ...

    Round robin: the ranks' sets are disjoint and together are every index in [start, n_batches),
    for any world >= 1; ranks differ by at most one batch.
    """
    for name, v, lo in (("n_batches", n_batches, 0), ("world", world, 1), ("start", start, 0)):
        if not (isinstance(v, int) and v >= lo):
            raise ValueError(f"batches_of: {name} = {v!r}; give an int >= {lo}")
    if not (isinstance(rank, int) and 0 <= rank < world):
        raise ValueError(f"batches_of: rank = {rank!r}; give an int in [0, world = {world})")
    return range(start + rank, n_batches, world)


def path_slice(n_paths: int, group: Any = None) -> slice:
    """This rank's contiguous share of n_paths minibatch paths (sizes differ by at most one)."""
    if not (isinstance(n_paths, int) and n_paths >= 1):
        raise ValueError(f"path_slice: n_paths = {n_paths!r}; give an int >= 1")
    k, r = world_size(group), rank(group)
    if n_paths < k:
        raise ValueError(f"path_slice: {n_paths} paths cannot be shared by {k} ranks; give at least {k} paths")
    base, extra = divmod(n_paths, k)
    lo = r * base + min(r, extra)
    return slice(lo, lo + base + (1 if r < extra else 0))


# ---------------------------------------------------------------------------- collectives
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _collective(what: str, group: Any, fn: Callable[[], T]) -> T:
    """Run a collective; turn its failure into one clear RankFailure."""
    import torch.distributed as dist

    me, k = dist.get_rank(group), dist.get_world_size(group)
    try:
        return fn()
    except RuntimeError as exc:  # DistBackendError, DistNetworkError, gloo's "Connection reset" ...
        raise RankFailure(
            f"rank {me} of the {k}-rank job: the {what} failed ({_first_line(exc)}). Most likely another rank "
            f"died (see its log, or torchrun's summary of the failed rank) or did not answer within the "
            f"{timeout_s():g} s timeout (set {ENV_TIMEOUT} to more seconds if one batch takes longer). The job "
            "stopped; rerun it (with its --ledger / --resume it continues where it stopped)"
        ) from exc


def gather(obj: Any, group: Any = None) -> list[Any]:
    """Every rank's picklable `obj`, in rank order, on every rank ([obj] without torchrun)."""
    import torch.distributed as dist

    g = _group(group)
    if g is None:
        return [obj]
    out: list[Any] = [None] * dist.get_world_size(g)
    _collective("gather of per-batch results", g, lambda: dist.all_gather_object(out, obj, group=g))
    return out


def broadcast(obj: Any, group: Any = None) -> Any:
    """Rank 0's picklable `obj` on every rank (obj itself without torchrun)."""
    import torch.distributed as dist

    g = _group(group)
    if g is None:
        return obj
    box = [obj]
    _collective("broadcast from rank 0", g, lambda: dist.broadcast_object_list(box, group=g, group_src=0))
    return box[0]


def barrier(group: Any = None) -> None:
    """Wait for every rank (nothing without torchrun)."""
    import torch.distributed as dist

    g = _group(group)
    if g is not None:
        _collective("barrier", g, lambda: dist.barrier(group=g))


def weighted_mean_grad(grad: torch.Tensor, count: int, group: Any = None) -> torch.Tensor:
    """Σ_r count_r · grad_r / Σ_r count_r over the ranks: the union batch's mean-cost gradient.

    Args:
        grad: this rank's gradient of its mean cost over its `count` paths, any shape.
        count: paths behind `grad` (>= 0; a rank with 0 paths contributes nothing).
    Returns:
        a new tensor of grad's shape, dtype and device, bit-identical on every rank (the terms
        are gathered and summed in rank order in float64 on every rank). Without torchrun: grad.
    """
    if not (isinstance(count, int) and count >= 0):
        raise ValueError(f"weighted_mean_grad: count = {count!r}; give the number of paths (an int >= 0)")
    g = _group(group)
    if g is None:
        return grad.clone()
    term = (grad.detach().to(torch.float64) * count).cpu() if count else torch.zeros(grad.shape, dtype=torch.float64)
    parts = gather((count, term), g)
    total = sum(c for c, _ in parts)
    if total == 0:
        raise ValueError("weighted_mean_grad: every rank reported 0 paths; give each rank's path count")
    acc = torch.zeros(grad.shape, dtype=torch.float64)
    for _, t in parts:  # rank order: the same sum on every rank
        acc = acc + t
    return (acc / total).to(dtype=grad.dtype, device=grad.device)


# ---------------------------------------------------------------------------- output
def mute_other_ranks() -> None:
    """On ranks > 0, send stdout and stderr to /dev/null (rank 0 prints for the job).

    Uncaught exceptions still print, with the rank, on the real stderr, and so does
    `report_failure`. A no-op on rank 0 and without torchrun.
    """
    if is_main() or _muted:
        return
    me, real = rank(), sys.stderr
    _muted.append(real)
    sink = open(os.devnull, "w", encoding="utf-8")  # noqa: SIM115 - for the process's lifetime
    sys.stdout = sink
    sys.stderr = sink

    def hook(kind: type[BaseException], exc: BaseException, tb: Any) -> None:
        real.write(f"[rank {me}] " + "".join(traceback.format_exception(kind, exc, tb)))
        real.flush()

    sys.excepthook = hook


_muted: list[Any] = []  # the real stderr, once mute_other_ranks has run


def report_failure(exc: RankFailure) -> int:
    """Print `error: ...` on the stderr of whichever rank survived (muted or not); EXIT_RANK_FAILURE."""
    stream = _muted[0] if _muted else sys.stderr
    stream.write(f"error: {exc}\n")
    stream.flush()
    return EXIT_RANK_FAILURE
