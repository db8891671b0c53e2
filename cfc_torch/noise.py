"""Reparameterised Wiener noise: ΔW_k = sqrt(dt) ε_k with ε of shape (steps, paths, r).

A seed fixes ε completely: it is drawn on the CPU in float64, in blocks of `BLOCK` steps
from one `torch.Generator`, then cast and moved. Same seed, same paths, on any device and
in either dtype (up to the cast), however the simulation chunks its loop.
"""

from __future__ import annotations

import torch

from ._errors import NoiseError

__all__ = ["BLOCK", "NoiseStream", "make_noise"]

BLOCK = 1000


class NoiseStream:
    """Yields ε in consecutive blocks; `take(k)` returns the next k steps, shape (k, paths, r)."""

    def __init__(self, paths: int, r: int, seed: int, *, dtype: torch.dtype, device: torch.device | str) -> None:
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise NoiseError(f"seed = {seed!r}; give a non-negative int")
        if not isinstance(paths, int) or paths < 1:
            raise NoiseError(f"n_paths = {paths!r}; give an int >= 1")
        self.paths, self.r, self.dtype, self.device = paths, r, dtype, device
        self._gen = torch.Generator(device="cpu").manual_seed(seed)
        self._buf = torch.empty(0, paths, r, dtype=torch.float64)

    def take(self, k: int) -> torch.Tensor:
        short = k - self._buf.shape[0]
        if short > 0:
            # The blocks are drawn in order and joined once (joining each onto the buffer in
            # turn copied O(k^2 / BLOCK) floats: 1.9 GB for 30,000 steps at 256 paths).
            blocks = [torch.randn(BLOCK, self.paths, self.r, generator=self._gen, dtype=torch.float64)
                      for _ in range(-(-short // BLOCK))]
            self._buf = torch.cat([self._buf, *blocks], dim=0)
        out, self._buf = self._buf[:k], self._buf[k:]
        return out.to(dtype=self.dtype, device=self.device)


def make_noise(steps: int, paths: int, r: int = 1, *, seed: int, dtype: torch.dtype = torch.float64,
               device: torch.device | str = "cpu") -> torch.Tensor:
    """ε of shape (steps, paths, r), the same that `simulate(..., n_paths=paths, seed=seed)` draws."""
    return NoiseStream(paths, r, seed, dtype=dtype, device=device).take(steps)
