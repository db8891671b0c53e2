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
from torch.overrides import TorchFunctionMode

from ._errors import ScenarioError

__all__ = ["Plant", "evaluate_channels_first"]

Drift = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True, eq=False)
class Plant:
    """A stochastic plant in the strict chain form of eq. (1).

    Write drift and diffusion for a batch of states x of shape (paths, n), in torch ops (they
    are differentiated and compiled), taking the states as ``x[..., i]`` or ``x.unbind(-1)`` and
    building outputs with ``torch.stack([...], dim=-1)``::

        def drift(t, x):
            x1, x2, x3 = x.unbind(-1)
            return torch.stack([0.2 * (x2 + x3) + torch.cos(x2), x1 * x3, x2 * x3], dim=-1)

        def diffusion(t, x):  # one Wiener channel: (paths, n, 1)
            x1, x2, x3 = x.unbind(-1)
            return torch.stack([0.3 * torch.sin(x1), 0.3 * x1 * x2, 0.1 * torch.cos(x3)], dim=-1)[..., None]

    The simulator calls them in its own memory layout (see `evaluate_channels_first`), so this
    form runs as fast as any other (benchmarks/plant_layout.py).

    Args:
        drift: ``f(t, x)``; t a 0-dim tensor (time, same dtype as x), x of shape (paths, n);
            returns (paths, n).
        diffusion: ``h(t, x)``; same inputs; returns (paths, n, r), row i is h_i^T.
        n: number of states (>= 2).
        r: number of Wiener channels (>= 1).
        name: for messages.

    The scenario calls both once at the initial state (`check`): a wrong shape, dtype or
    device, a non-finite value or an exception is a ScenarioError naming the function.
    """

    drift: Drift
    diffusion: Drift
    n: int
    r: int = 1
    name: str = "plant"

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or isinstance(self.n, bool) or self.n < 2:
            raise ScenarioError(f"Plant.n = {self.n!r}; the controller needs an int n >= 2 "
                                "(one state: use n = 2 with a trivial chain)")
        if not isinstance(self.r, int) or isinstance(self.r, bool) or self.r < 1:
            raise ScenarioError(f"Plant.r = {self.r!r}; give the number of Wiener channels as an int >= 1")
        for name in ("drift", "diffusion"):
            fn = getattr(self, name)
            if not callable(fn):
                raise ScenarioError(f"Plant.{name} = {fn!r}; Plant.drift and Plant.diffusion must be callables "
                                    f"{name[0]}(t, x) of torch tensors")

    def check(self, x: torch.Tensor) -> None:
        """Call drift and diffusion at the states x (paths, n) and check what comes back.

        The callables get x as the step gives it (a (paths, n) view of channels-first rows) and
        t = 0. Both run twice, on x and on x with one more row, so that a callable written for
        one fixed number of paths is caught here rather than inside a simulation. Raises
        ScenarioError naming the callable when one raises (the exception chained), returns
        something other than a tensor of shape (paths, n) (drift) or (paths, n, r) (diffusion),
        of another dtype or device than x, or a non-finite value.
        """
        t = torch.zeros((), dtype=x.dtype, device=x.device)
        for xs in (x, torch.cat([x, x[:1]])):
            self._check_at(t, xs.t().contiguous().t())

    def _check_at(self, t: torch.Tensor, x: torch.Tensor) -> None:
        paths = x.shape[0]
        for name, fn, shape in (
            ("drift", self.drift, (paths, self.n)),
            ("diffusion", self.diffusion, (paths, self.n, self.r)),
        ):
            where = f"[plant {self.name!r}, {name} = {getattr(fn, '__qualname__', type(fn).__name__)}]"
            try:
                with _ChannelsFirst():
                    out = fn(t, x)
            except Exception as exc:  # a user callable: report what failed, keep the cause
                raise ScenarioError(f"Plant.{name}(t, x) raised {type(exc).__name__}: {exc}, for t of shape () and x "
                                    f"of shape {tuple(x.shape)}; it must return {shape} {where}") from exc
            _check_output(name, out, x, shape, where)


def _check_output(name: str, out, x: torch.Tensor, shape: tuple[int, ...], where: str) -> None:
    if not isinstance(out, torch.Tensor):
        raise ScenarioError(f"Plant.{name} returned {type(out).__name__}; expected a torch.Tensor of shape {shape} "
                            f"{where}")
    if tuple(out.shape) != shape:
        hint = {"drift": "one column per state: torch.stack([...], dim=-1)",
                "diffusion": "row i is h_i^T, one column per Wiener channel: for r = 1 append [..., None]"}[name]
        raise ScenarioError(f"Plant.{name} returned shape {tuple(out.shape)} for x of shape {tuple(x.shape)}; "
                            f"expected {shape} ({hint}) {where}")
    if out.dtype != x.dtype or out.device != x.device:
        raise ScenarioError(f"Plant.{name} returned dtype {out.dtype} on {out.device} for x of dtype {x.dtype} on "
                            f"{x.device}; build every tensor from x (e.g. torch.stack of functions of x's columns) "
                            f"{where}")
    bad = ~torch.isfinite(out)
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise ScenarioError(f"Plant.{name} returned non-finite values ({float(out[idx])} at index {list(idx)}) at "
                            f"x = {x[idx[0]].tolist()}, the initial state; it must be finite there {where}")


def evaluate_channels_first(plant: Plant, t: torch.Tensor, xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The plant's f and h at states given channels first, returned channels first.

    Args:
        t: time, shape ().
        xs: states, shape (n, N): row i holds x_i of every path.

    Returns:
        f of shape (n, N) and h of shape (n, r, N), as views of the outputs of drift and diffusion
        (each called with its own (N, n) view of xs, under `_ChannelsFirst`).
    """
    with _ChannelsFirst():
        f = plant.drift(t, xs.t())
        h = plant.diffusion(t, xs.t())
    return f.t(), h.permute(1, 2, 0)


class _ChannelsFirst(TorchFunctionMode):
    """Runs a plant written for x (paths, n) with its state axis first in memory.

    The step keeps the states channels first, (n, paths) with the paths innermost, so that its
    fused loop over the paths reads and writes contiguous rows. A plant written the natural way
    builds its outputs with ``torch.stack(..., dim=-1)``, which allocates (paths, n) row-major:
    every row strided by n. Under torch.compile the plant's loop is then not vectorised, and the
    backward of ``x.unbind(-1)`` or ``x[..., i]`` gathers the gradients in that strided layout
    too. This mode does each of those operations along the last axis as the same operation along
    the first axis of ``movedim(-1, 0)`` views: the same values, from the same arithmetic; only
    the layout of the buffers changes (benchmarks/plant_layout.py measures it). Rewritten:
    ``torch.stack`` and ``torch.cat`` along the last axis, ``unbind`` of the last axis, and
    ``x[..., i]`` (``x[:, i]`` on a matrix) with an int i; everything else runs as written.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is torch.stack or func is torch.cat:
            moved = _join_last(func, *args, **kwargs)
            if moved is not None:
                return moved
        elif func is torch.Tensor.unbind or func is torch.unbind:
            x, dim = args[0], (args[1] if len(args) > 1 else kwargs.get("dim", 0))
            if isinstance(dim, int) and x.dim() >= 2 and dim % x.dim() == x.dim() - 1:
                return x.movedim(-1, 0).unbind(0)
        elif func is torch.Tensor.__getitem__:
            i = _last_axis_index(args[1], args[0].dim())
            if i is not None:
                return args[0].movedim(-1, 0)[i]
        return func(*args, **kwargs)


def _join_last(func, tensors, dim=0, **kwargs):
    """torch.stack / torch.cat along the last axis, done along the first (None: not that case)."""
    if kwargs or not isinstance(dim, int) or len(tensors) == 0:
        return None
    nd = tensors[0].dim() + (1 if func is torch.stack else 0)
    if nd < 2 or dim % nd != nd - 1:
        return None
    if func is torch.stack:
        return torch.stack(tensors, 0).movedim(0, -1)
    return torch.cat([t.movedim(-1, 0) for t in tensors], 0).movedim(0, -1)


def _last_axis_index(index, ndim: int) -> int | None:
    """i when ``index`` is (..., i), or (:, i) on a matrix, with an int i; else None."""
    if not (isinstance(index, tuple) and len(index) == 2):
        return None
    head, i = index
    if not isinstance(i, int) or isinstance(i, bool):
        return None
    if head is Ellipsis or (ndim == 2 and head == slice(None)):
        return i
    return None
