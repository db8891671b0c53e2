"""Reparameterised Wiener noise: ΔW_k = sqrt(dt) ε_k with ε of shape (steps, paths, r).

A seed fixes ε completely: it is drawn on the CPU in float64, in blocks of `BLOCK` steps
from one `torch.Generator`, then cast and moved. Same seed, same paths, on any device and
in either dtype (up to the cast), however the simulation chunks its loop.

`rng="device"` draws the same way with a generator on the simulation's device instead. On a
GPU that is the only way to feed large path counts: the CPU draws ~46 million float64
normals a second here (`torch.randn` with a generator, one core), so at 10^6 paths the
CPU stream alone would cap a GPU forward near 5·10^7 path-steps a second, and each block of
1,000 steps would be 8 GB to copy. The device's values differ from the CPU stream's (another
generator), but are again fixed by the seed on that kind of device. On the CPU both are the same.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import torch

from ._errors import NoiseError

__all__ = ["BLOCK", "RNG_PLACES", "NoiseStream", "make_noise"]

BLOCK = 1000
RNG_PLACES = ("cpu", "device")


class NoiseStream:
    """Yields ε in consecutive blocks; `take(k)` returns the next k steps, shape (k, paths, r).

    rng: "cpu" (float64 blocks from a CPU generator: the same ε on every device) or "device"
    (the same construction with a generator on `device`).
    steps: the most steps that will be taken (None: no limit); with it the stream never draws
    a block it will not hand out, and taking more is an error.
    prefetch: draw the next block in a background thread while the caller works on this one
    (CPU generator only). The blocks are the same (one worker draws them in order from the one
    generator); the draw, ~46 million normals a second on one core here and not parallel,
    then overlaps the simulation instead of stalling it: 4,096 paths, f64, one thread, the
    compiled forward ran 3.8 M path-steps/s drawing its noise against 4.6 with the noise given.
    """

    def __init__(self, paths: int, r: int, seed: int, *, dtype: torch.dtype, device: torch.device | str,
                 rng: str = "cpu", steps: int | None = None, prefetch: bool = False) -> None:
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise NoiseError(f"seed = {seed!r}; give a non-negative int")
        if not isinstance(paths, int) or paths < 1:
            raise NoiseError(f"n_paths = {paths!r}; give an int >= 1")
        if rng not in RNG_PLACES:
            raise NoiseError(f"rng = {rng!r}; use 'cpu' (the same noise on every device, the default) or 'device' "
                             "(drawn on the simulation's device: fast on a GPU, other values than the CPU's)")
        self.paths, self.r, self.dtype, self.device = paths, r, dtype, device
        self._where = torch.device("cpu") if rng == "cpu" else torch.device(device)
        self._gen = torch.Generator(device=self._where).manual_seed(seed)
        self._buf = torch.empty(0, paths, r, dtype=torch.float64, device=self._where)
        self._steps = steps
        self._max_blocks = None if steps is None else -(-steps // BLOCK)
        self._issued = 0  # blocks drawn or being drawn
        self._pool: ThreadPoolExecutor | None = None
        self._pending: Future | None = None
        if prefetch and self._where.type == "cpu" and self._may_draw():
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cfc-noise")
            self._issue()

    def _draw(self) -> torch.Tensor:
        return torch.randn(BLOCK, self.paths, self.r, generator=self._gen, dtype=torch.float64, device=self._where)

    def _may_draw(self) -> bool:
        return self._max_blocks is None or self._issued < self._max_blocks

    def _issue(self) -> None:
        self._issued += 1
        self._pending = self._pool.submit(self._draw)

    def _next_block(self) -> torch.Tensor:
        if self._pending is not None:
            block, self._pending = self._pending.result(), None
        else:
            if not self._may_draw():
                raise NoiseError(f"this noise stream was made for {self._steps} steps; more were taken")
            self._issued += 1
            block = self._draw()
        if self._pool is not None:
            if self._may_draw():
                self._issue()  # the next block is drawn while the caller uses this one
            else:
                self.close()
        return block

    def take(self, k: int) -> torch.Tensor:
        short = k - self._buf.shape[0]
        if short > 0:
            # The blocks are drawn in order and joined once (joining each onto the buffer in
            # turn copied O(k^2 / BLOCK) floats: 1.9 GB for 30,000 steps at 256 paths).
            blocks = [self._next_block() for _ in range(-(-short // BLOCK))]
            self._buf = torch.cat([self._buf, *blocks], dim=0)
        out, self._buf = self._buf[:k], self._buf[k:]
        return out.to(dtype=self.dtype, device=self.device)

    def close(self) -> None:
        """Stop the prefetch thread; a block it is drawing is finished and still handed out next."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


def make_noise(steps: int, paths: int, r: int = 1, *, seed: int, dtype: torch.dtype = torch.float64,
               device: torch.device | str = "cpu", rng: str = "cpu") -> torch.Tensor:
    """ε of shape (steps, paths, r), the same that `simulate(..., n_paths=paths, seed=seed, rng=rng)` draws."""
    return NoiseStream(paths, r, seed, dtype=dtype, device=device, rng=rng).take(steps)
