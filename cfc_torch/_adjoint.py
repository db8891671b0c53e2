"""Reverse-mode rollout with fused per-step vector-Jacobian products (the fast gradient).

Forward: run the compiled step without an autograd graph, keeping the state every
`segment` steps. Backward: for each segment, from the last to the first, recompute its
states from the stored one (no graph), then walk back through it calling the compiled
`vjp` of the step. Memory is O(steps/segment + segment) states; time is about two forwards
plus one fused VJP per step. The result equals autograd through `step` (same formulas,
traced by torch.func), checked in tests/test_fast_path.py.
"""

from __future__ import annotations

import torch

from ._engine import Engine, join, split
from ._step import LoopState

__all__ = ["rollout_with_adjoint"]


class _Rollout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, engine: Engine, bl0, sig, eps, segment: int, n_float: int, *inputs):
        fl0 = tuple(inputs[:n_float])
        g = tuple(inputs[n_float:])
        steps = sig.shape[0]
        checkpoints = []
        fl, bl = fl0, bl0
        with torch.no_grad():
            for k in range(steps):
                if k % segment == 0:
                    checkpoints.append((fl, bl))
                fl, bl = engine.forward(fl, bl, sig[k], eps[k], g)
        ctx.engine, ctx.sig, ctx.eps, ctx.segment = engine, sig, eps, segment
        ctx.checkpoints = checkpoints
        ctx.n_float = n_float
        ctx.save_for_backward(*g)
        ctx.mark_non_differentiable(*bl)
        return (*fl, *bl)

    @staticmethod
    def backward(ctx, *grads):
        engine, sig, eps, segment = ctx.engine, ctx.sig, ctx.eps, ctx.segment
        g = ctx.saved_tensors
        n_float = ctx.n_float
        cot = tuple(torch.zeros_like(t) if gr is None else gr.contiguous()
                    for gr, t in zip(grads[:n_float], ctx.checkpoints[0][0], strict=True))
        gacc = tuple(torch.zeros_like(t) for t in g)
        steps = sig.shape[0]
        with torch.no_grad():
            for s in reversed(range(len(ctx.checkpoints))):
                k0 = s * segment
                k1 = min(steps, k0 + segment)
                fl, bl = ctx.checkpoints[s]
                states = []
                for k in range(k0, k1):
                    states.append((fl, bl))
                    if k + 1 < k1:
                        fl, bl = engine.forward(fl, bl, sig[k], eps[k], g)
                for k in reversed(range(k0, k1)):
                    fl_k, bl_k = states[k - k0]
                    cot, gacc = engine.vjp(fl_k, bl_k, sig[k], eps[k], g, cot, gacc)
        ctx.checkpoints = None
        return (None, None, None, None, None, None, *cot, *gacc)


def rollout_with_adjoint(engine: Engine, state: LoopState, sig: torch.Tensor, eps: torch.Tensor,
                         gains: tuple[torch.Tensor, ...], segment: int) -> LoopState:
    """Run `steps = sig.shape[0]` steps from `state`; differentiable w.r.t. gains and state.

    Args:
        sig: (steps, cols) signal rows.  eps: (steps, paths, r) noise.
        segment: steps between stored states (memory/time trade-off).
    """
    fl, bl = split(state)
    out = _Rollout.apply(engine, bl, sig, eps, segment, len(fl), *fl, *gains)
    return join(tuple(out[: len(fl)]), tuple(out[len(fl):]))
