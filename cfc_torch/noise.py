"""Reparameterised Wiener noise: ΔW_k = sqrt(dt) ε_k with ε of shape (steps, paths, r).

A seed fixes ε completely: it is drawn on the CPU in float64, in blocks of `BLOCK` steps
from one `torch.Generator`, then cast and moved. Same seed, same paths, on any device and
in either dtype (up to the cast), however the simulation chunks its loop.

A tuple of seeds (s_0, ..., s_{B-1}) splits the paths into B equal blocks of columns, block b
drawn from its own generator seeded s_b: the ε of one simulation of B·m paths is then the ε of
B simulations of m paths with those seeds, side by side. Verification uses this to run several
of its noise batches in one call (tuning.verify, `VerificationSettings.batches_per_call`).

`rng="device"` draws the same way with a generator on the simulation's device instead. On a
GPU that is the only way to feed large path counts: the CPU draws ~50 million float64
normals a second here (`torch.randn` with a generator, one core), so at 10^6 paths the
CPU stream alone would cap a GPU forward near 5·10^7 path-steps a second, and each block of
1,000 steps would be 8 GB to copy. The device's values differ from the CPU stream's (another
generator), but are again fixed by the seed on that kind of device. On the CPU both are the same.
"""

from __future__ import annotations

import threading
from concurrent.futures import CancelledError, Future, ThreadPoolExecutor

import torch

from ._errors import NoiseError

__all__ = ["BLOCK", "RNG_PLACES", "NoiseStream", "block_seeds", "make_noise"]

BLOCK = 1000
RNG_PLACES = ("cpu", "device")


class NoiseStream:
    """Yields ε in consecutive blocks; `take(k)` returns the next k steps, shape (k, paths, r).

    rng: "cpu" (float64 blocks from a CPU generator: the same ε on every device) or "device"
    (the same construction with a generator on `device`).
    steps: the most steps that will be taken (None: no limit); with it the stream never draws
    a block past the end, and taking more is an error.
    prefetch: from the first `take` on, draw the next block in a background thread while the
    caller works on this one (CPU generator only; one block more in memory). The blocks are
    the same: every draw, in either thread, holds one lock and appends the generator's next
    block under its index. An error in the background draw is raised in the caller, by the
    `take` that needs that block (the stream is unusable afterwards). The draw (~50 million normals a second on one core here, not
    parallel) then overlaps the simulation instead of stalling it, where a core is free: 4,096
    paths, f64, one intra-op thread, 6,000 steps, median 4.43 -> 4.63 M path-steps/s (noise
    given: 4.54; benchmarks/ab_noise.py, docs/performance.md). Where the interpreter is
    shutting down (no new threads), the caller draws.

    A context manager: ``with NoiseStream(...) as s:`` stops the background thread on the way
    out, also when the body raises (`close`).
    """

    def __init__(self, paths: int, r: int, seed: int | tuple[int, ...], *, dtype: torch.dtype,
                 device: torch.device | str, rng: str = "cpu", steps: int | None = None,
                 prefetch: bool = False) -> None:
        seeds = block_seeds(seed)
        if not isinstance(paths, int) or isinstance(paths, bool) or paths < 1:
            raise NoiseError(f"n_paths = {paths!r}; give an int >= 1")
        if paths % len(seeds):
            raise NoiseError(f"n_paths = {paths} with {len(seeds)} seeds: one equal block of paths per seed, so give "
                             f"a multiple of {len(seeds)} paths (or one seed)")
        if not isinstance(r, int) or isinstance(r, bool) or r < 1:
            raise NoiseError(f"r = {r!r}; give the number of Wiener channels, an int >= 1")
        if rng not in RNG_PLACES:
            raise NoiseError(f"rng = {rng!r}; use 'cpu' (the same noise on every device, the default) or 'device' "
                             "(drawn on the simulation's device: fast on a GPU, other values than the CPU's)")
        if steps is not None and (not isinstance(steps, int) or steps < 0):
            raise NoiseError(f"steps = {steps!r}; give the number of steps to be taken (an int >= 0) or None")
        self.paths, self.r, self.dtype, self.device = paths, r, dtype, device
        where = torch.device(device)
        if rng == "cpu":
            where = torch.device("cpu")
        elif where.type == "cuda" and where.index is None:
            where = torch.device("cuda", torch.cuda.current_device())  # pin the GPU the generator lives on
        self._where = where
        self._gens = [torch.Generator(device=where).manual_seed(b) for b in seeds]  # one per block of columns
        self._buf = torch.empty(0, paths, r, dtype=torch.float64, device=where)
        self._steps, self._taken = steps, 0
        self._lock = threading.Lock()  # held by whoever draws: the generator's blocks go out in order
        self._drawn = 0  # blocks drawn from the generator so far
        self._ready: dict[int, torch.Tensor] = {}  # drawn blocks not yet handed out, by index
        self._handed = 0  # blocks handed out
        self._prefetch = prefetch and where.type == "cpu"
        self._pool: ThreadPoolExecutor | None = None
        self._pending: Future | None = None  # the background draw of block self._handed, if any
        self._broken: BaseException | None = None  # the error of a failed background draw

    def __enter__(self) -> NoiseStream:  # noqa: PYI034 - typing.Self needs Python 3.11
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _fill(self, upto: int) -> None:
        """Draw the generator's blocks up to index `upto` (in whichever thread calls it)."""
        with self._lock:
            while self._drawn <= upto:
                cols = self.paths // len(self._gens)
                parts = [torch.randn(BLOCK, cols, self.r, generator=g, dtype=torch.float64, device=self._where)
                         for g in self._gens]
                self._ready[self._drawn] = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
                self._drawn += 1

    def _next_block(self) -> torch.Tensor:
        i = self._handed
        pending, self._pending = self._pending, None
        if pending is not None:
            try:
                pending.result()  # the background draw of block i: its error, if any, is raised here
            except CancelledError:
                pass  # closed before it started: drawn below
            except BaseException as exc:
                if pending.done() and pending.exception() is exc:  # the worker's error (not a Ctrl-C here)
                    self._broken = exc
                    self.close()
                raise
        self._fill(i)  # returns at once if the background thread has drawn it
        block = self._ready.pop(i)
        self._handed += 1
        ahead = i + 1
        if self._prefetch and (self._steps is None or ahead * BLOCK < self._steps):  # block `ahead` is needed
            try:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cfc-noise")
                self._pending = self._pool.submit(self._fill, ahead)  # the next block, drawn while the caller works
            except RuntimeError:  # interpreter shutting down: no new threads; draw in the caller
                self._prefetch = False
        elif self._pool is not None:
            self.close()
        return block

    def take(self, k: int) -> torch.Tensor:
        if self._broken is not None:
            raise NoiseError(f"this noise stream failed while drawing a block ({type(self._broken).__name__}: "
                             f"{self._broken}); make a new one") from self._broken
        if self._steps is not None and self._taken + k > self._steps:
            raise NoiseError(f"take({k}) after {self._taken} steps: this noise stream was made for steps = "
                             f"{self._steps}; make it with more steps (or steps=None)")
        self._taken += k
        short = k - self._buf.shape[0]
        if short > 0:
            # The blocks are drawn in order and joined once (joining each onto the buffer in
            # turn copied O(k^2 / BLOCK) floats: 1.9 GB for 30,000 steps at 256 paths).
            parts = [self._buf] if self._buf.shape[0] else []
            parts += [self._next_block() for _ in range(-(-short // BLOCK))]
            self._buf = parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)
        out, self._buf = self._buf[:k], self._buf[k:]
        return out.to(dtype=self.dtype, device=self.device)

    def close(self) -> None:
        """Stop the background thread and wait for it; a block it was drawing is kept and handed
        out in turn, one it had not started is drawn by the caller if the stream is used again."""
        self._prefetch = False
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=True, cancel_futures=True)

    def __del__(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


def block_seeds(seed: int | tuple[int, ...] | list[int]) -> tuple[int, ...]:
    """The seeds of a stream's blocks of columns: (seed,) for one int, the tuple for several."""
    seeds = (seed,) if isinstance(seed, int) and not isinstance(seed, bool) else seed
    if not isinstance(seeds, (tuple, list)) or not seeds or not all(
            isinstance(b, int) and not isinstance(b, bool) and b >= 0 for b in seeds):
        raise NoiseError(f"seed = {seed!r}; give a non-negative int (or a non-empty tuple of them, one per "
                         "equal block of paths)")
    return tuple(seeds)


def make_noise(steps: int, paths: int, r: int = 1, *, seed: int | tuple[int, ...], dtype: torch.dtype = torch.float64,
               device: torch.device | str = "cpu", rng: str = "cpu") -> torch.Tensor:
    """ε of shape (steps, paths, r), the same that `simulate(..., n_paths=paths, seed=seed, rng=rng)` draws."""
    return NoiseStream(paths, r, seed, dtype=dtype, device=device, rng=rng).take(steps)
