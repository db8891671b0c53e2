"""The plant class of eq. (1): a chain of integrators with unknown drift and diffusion.

    dx_i = (x_{i+1} + f_i(t, x)) dt + h_i(t, x)^T dω,   i = 1..n-1
    dx_n = (u       + f_n(t, x)) dt + h_n(t, x)^T dω

`f` collects everything but the chain term x_{i+1} and the input u (in the paper's
notation f_i + d_i). The controller never sees f or h; only the simulator calls them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from ._errors import ScenarioError

__all__ = ["Plant"]

Drift = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True, eq=False)
class Plant:
    """A stochastic plant in the strict chain form of eq. (1).

    Args:
        drift: ``f(t, x)``; t a 0-dim tensor (time, same dtype as x), x of shape (paths, n);
            returns (paths, n). Must be written in torch ops (it is differentiated).
            Speed under torch.compile: x is a transposed view of the channels-first state, so
            take its columns as ``x1, x2, x3 = x.T`` and return ``torch.stack([...], dim=0).T``
            (as the presets do): the fused step and its VJP then stay in contiguous rows.
            ``x.unbind(-1)`` and ``torch.stack(..., dim=-1)`` give the same results
            (tests/test_plant_layout.py) with strided buffers, measured 5-25 % slower
            forward at 4,096 paths.
        diffusion: ``h(t, x)``; same inputs; returns (paths, n, r), row i is h_i^T.
        n: number of states (>= 2).
        r: number of Wiener channels (>= 1).
        name: for messages.
    """

    drift: Drift
    diffusion: Drift
    n: int
    r: int = 1
    name: str = "plant"

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or isinstance(self.n, bool) or self.n < 2:
            raise ScenarioError(f"Plant.n = {self.n!r}; the controller needs an int n >= 2 (one state: use n = 2 with a trivial chain)")
        if not isinstance(self.r, int) or isinstance(self.r, bool) or self.r < 1:
            raise ScenarioError(f"Plant.r = {self.r!r}; give the number of Wiener channels as an int >= 1")
        if not callable(self.drift) or not callable(self.diffusion):
            raise ScenarioError("Plant.drift and Plant.diffusion must be callables f(t, x) and h(t, x)")

    def check(self, x: torch.Tensor) -> None:
        """Call drift and diffusion on x (paths, n) and check shape, dtype, device and finiteness.

        Both run twice, on x and on x with one more row, so that a callable written for one
        fixed number of paths is caught here rather than inside a simulation.
        Raises ScenarioError naming the callable, what came back and what was expected.
        """
        t = torch.zeros((), dtype=x.dtype, device=x.device)
        for xs in (x, torch.cat([x, x[:1]])):
            for name, fn in (("drift", self.drift), ("diffusion", self.diffusion)):
                self._check_output(name, fn, t, xs)

    def _check_output(self, name: str, fn: Drift, t: torch.Tensor, x: torch.Tensor) -> None:
        paths = x.shape[0]
        shape = (paths, self.n) if name == "drift" else (paths, self.n, self.r)
        try:
            out = fn(t, x)
        except Exception as exc:  # a user callable: report what failed, keep the cause
            raise ScenarioError(f"Plant.{name}(t, x) raised {type(exc).__name__}: {exc} for x of shape {tuple(x.shape)}; "
                                f"it must map t (0-dim) and x (paths, n) to a tensor of shape {shape}") from exc
        if not isinstance(out, torch.Tensor):
            raise ScenarioError(f"Plant.{name} returned {type(out).__name__}; expected a torch.Tensor of shape {shape}")
        if tuple(out.shape) != shape:
            raise ScenarioError(
                f"Plant.{name} returned shape {tuple(out.shape)} for x of shape {tuple(x.shape)}; expected {shape}"
                + (" (row i is h_i^T, r noise channels)" if name == "diffusion" else "")
                + "; build the output from x's columns so that it has one row per path"
            )
        if out.dtype != x.dtype or out.device != x.device:
            raise ScenarioError(
                f"Plant.{name} returned dtype {out.dtype} on {out.device} for x of dtype {x.dtype} on {x.device}; "
                "build every tensor from x (e.g. torch.stack of functions of x's columns)"
            )
        if not bool(torch.isfinite(out).all()):
            raise ScenarioError(f"Plant.{name} returned non-finite values at the initial state "
                                f"({out.detach().reshape(-1)[:6].tolist()} ...); make it finite there")
