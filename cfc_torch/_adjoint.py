"""Reverse-mode rollout with fused per-step vector-Jacobian products (the fast gradient).

Forward: run the compiled step without an autograd graph, keeping the packed state every
`segment` steps. Backward: for each segment, from the last to the first, recompute its
states from the stored one (no graph), then walk back through it calling the compiled
`vjp` of the step. Memory is O(steps/segment + segment) states; time is about two forwards
plus one fused VJP per step. With segment = 1 every state goes into one preallocated buffer
and the backward recomputes nothing (one forward plus one VJP per step; `auto_segment`
picks it while the buffer fits in STORE_ALL_BYTES; a finished backward leaves that buffer
for the next gradient of the same shape, see `_take_store`). Both loops run their compiled
calls without dynamo's guard checks after one guarded call (`Engine.unguarded`). The result
equals autograd through `step` (same formulas, traced by torch.func), checked in
tests/test_fast_path.py.
"""

from __future__ import annotations

import threading

import torch

from ._engine import Engine, pack_gains, pack_state, unpack_state
from ._step import LoopState

__all__ = ["STORE_ALL_BYTES", "auto_segment", "rollout_with_adjoint", "release_workspace"]

#: Keep every step's state (segment = 1: the backward recomputes nothing) while the states
#: of the whole rollout take at most this many bytes. Measured on the 2-core CPU, example 1,
#: 256 paths, f64: backward 0.77-0.84 ms/step with segments of 100 against 0.56-0.61 ms/step
#: storing all (the rollout's states then take ~2.3 GB for 30 s, in one buffer zeroed up front).
STORE_ALL_BYTES = 3 * 2**30

# One spare state store, handed from a finished backward to the next forward. A fresh store
# costs its page faults: zeroing 2.3 GB (256 paths, 30 s, f64) took 1.0-1.8 s here, against
# 0.13 s to overwrite mapped memory; the tuner takes hundreds of gradients of one shape.
# A rollout takes the spare (or allocates) in forward and gives it back at the end of its
# backward, so two rollouts alive at once never share memory. At most one spare is kept.
_SPARE: list[tuple[torch.Tensor, torch.Tensor]] = []
_SPARE_LOCK = threading.Lock()


def _take_store(steps: int, S: torch.Tensor, Bm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(steps, *S.shape) and (steps, *Bm.shape) buffers, from the spare when it is large enough."""
    with _SPARE_LOCK:
        spare = _SPARE.pop() if _SPARE else None
    if spare is not None:
        buf, bbuf = spare
        if (buf.shape[1:] == S.shape and buf.dtype == S.dtype and buf.device == S.device
                and bbuf.shape[1:] == Bm.shape and buf.shape[0] >= steps):
            return buf[:steps], bbuf[:steps]
        del spare, buf, bbuf  # wrong shape: free it before allocating the new one
    # Zeroed up front so its pages are mapped before the loop: keeping each step's freshly
    # allocated output instead page-faulted on new memory every step (measured 462 against
    # 240 us/step at 256 paths, f64).
    return (torch.zeros((steps, *S.shape), dtype=S.dtype, device=S.device),
            torch.zeros((steps, *Bm.shape), dtype=Bm.dtype, device=Bm.device))


ROW_BLOCK = 1000


def _row_blocks(tensors, steps: int, reverse: bool = False):
    """Yield the tuple (tensors[0][k], tensors[1][k], ...) for k = 0..steps-1 (or back).

    The row views are made by one unbind per block of ROW_BLOCK steps (indexing each row in the
    loop costs ~1 us a row) and only one block's views are alive at a time: with a whole
    rollout's views alive (4 x 30,000 tensors) the same compiled VJP call is slower (measured,
    256 paths, f64: ~155 us, 220-280 us with 30,000 live views of another tensor; disabling
    Python's GC does not help, and the cause is not pinned down). Whole 30 s gradients, 256
    paths, f64: median 10.73 s with every view made up front, 9.36 s in blocks
    (benchmarks/compare_commits.sh).
    """
    starts = range(0, steps, ROW_BLOCK)
    for k0 in (reversed(starts) if reverse else starts):
        blocks = [t[k0 : min(steps, k0 + ROW_BLOCK)].unbind(0) for t in tensors]
        yield from zip(*(reversed(b) for b in blocks)) if reverse else zip(*blocks)


def _give_back(store: tuple[torch.Tensor, torch.Tensor]) -> None:
    buf, bbuf = store
    base = (buf._base if buf._base is not None else buf, bbuf._base if bbuf._base is not None else bbuf)
    with _SPARE_LOCK:
        _SPARE[:] = [base]


def release_workspace() -> None:
    """Free the spare state store kept for the next gradient (up to STORE_ALL_BYTES)."""
    with _SPARE_LOCK:
        _SPARE.clear()


class _Rollout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, engine: Engine, Bm0, sig, eps, segment: int, S0, G):
        steps = sig.shape[0]
        checkpoints = []
        # Detached inputs: the compiled functions were built (and are guarded) for tensors
        # that do not require grad; this also keeps dynamo from touching .grad of non-leaves.
        G = G.detach()
        S, Bm = S0.detach(), Bm0
        store = None
        with torch.no_grad():
            if segment == 1:
                store = _take_store(steps, S, Bm)
            with engine.unguarded({"forward": (S, Bm, sig[0], eps[0], G)}):
                if store is not None:
                    for sig_k, eps_k, S_k, B_k in _row_blocks((sig, eps, *store), steps):
                        S_k.copy_(S)
                        B_k.copy_(Bm)
                        S, Bm = engine.forward(S, Bm, sig_k, eps_k, G)
                else:
                    for k, (sig_k, eps_k) in enumerate(_row_blocks((sig, eps), steps)):
                        if k % segment == 0:
                            checkpoints.append((S, Bm))
                        S, Bm = engine.forward(S, Bm, sig_k, eps_k, G)
        ctx.engine, ctx.sig, ctx.eps, ctx.segment = engine, sig, eps, segment
        ctx.checkpoints, ctx.store = checkpoints, store
        ctx.G = G
        ctx.mark_non_differentiable(Bm)
        return S, Bm

    @staticmethod
    def backward(ctx, grad_S, grad_Bm):
        if ctx.G is None:
            raise RuntimeError(
                "the fused adjoint of this simulate call has already run its backward (its stored states are "
                "released then); a second backward (retain_graph=True) is not supported: simulate again for another "
                "gradient, or use compile=False for autograd through the plain loop"
            )
        engine, sig, eps, segment = ctx.engine, ctx.sig, ctx.eps, ctx.segment
        G = ctx.G
        steps = sig.shape[0]
        if ctx.store is not None:
            buf, bbuf = ctx.store
            cot = torch.zeros_like(buf[0]) if grad_S is None else grad_S.contiguous()
            acc = torch.zeros_like(G)
            with torch.no_grad(), engine.unguarded({"vjp": (buf[0], bbuf[0], sig[0], eps[0], G, cot, acc)}):
                for S_k, B_k, sig_k, eps_k in _row_blocks((buf, bbuf, sig, eps), steps, reverse=True):
                    cot, acc = engine.vjp(S_k, B_k, sig_k, eps_k, G, cot, acc)
            _give_back(ctx.store)
            ctx.store = ctx.G = None
            return None, None, None, None, None, cot, acc
        S0 = ctx.checkpoints[0][0]
        cot = torch.zeros_like(S0) if grad_S is None else grad_S.contiguous()
        acc = torch.zeros_like(G)
        warm = {"forward": (S0, ctx.checkpoints[0][1], sig[0], eps[0], G),
                "vjp": (S0, ctx.checkpoints[0][1], sig[0], eps[0], G, cot, acc)}
        with torch.no_grad(), engine.unguarded(warm):
            for s in reversed(range(len(ctx.checkpoints))):
                k0 = s * segment
                k1 = min(steps, k0 + segment)
                S, Bm = ctx.checkpoints[s]
                states = []
                for k in range(k0, k1):
                    states.append((S, Bm))
                    if k + 1 < k1:
                        S, Bm = engine.forward(S, Bm, sig[k], eps[k], G)
                for k in reversed(range(k0, k1)):
                    S_k, Bm_k = states[k - k0]
                    cot, acc = engine.vjp(S_k, Bm_k, sig[k], eps[k], G, cot, acc)
        ctx.checkpoints = ctx.G = None
        return None, None, None, None, None, cot, acc


def auto_segment(state: LoopState, steps: int) -> int:
    """1 (store every state) if the rollout's states fit in STORE_ALL_BYTES, else 100."""
    per_step = sum(t.numel() * t.element_size() for t in state)
    return 1 if per_step * steps <= STORE_ALL_BYTES else 100


def rollout_with_adjoint(engine: Engine, state: LoopState, sig: torch.Tensor, eps: torch.Tensor,
                         gains: tuple[torch.Tensor, ...], segment: int) -> LoopState:
    """Run `steps = sig.shape[0]` steps from `state`; differentiable w.r.t. gains and state.

    Args:
        sig: (steps, cols) signal rows.  eps: (steps, paths, r) noise.
        gains: the step's gains tuple (see `cfc_torch._step.step`).
        segment: steps between stored states (memory/time trade-off).
    """
    S0, Bm0 = pack_state(state)
    G = pack_gains(gains).contiguous()
    S, Bm = _Rollout.apply(engine, Bm0, sig, eps, segment, S0.contiguous(), G)
    return unpack_state(S, Bm, state.x.shape[0], state.eta.shape[0])
