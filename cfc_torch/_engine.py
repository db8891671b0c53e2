"""Step engines: the same `step`, run eagerly or fused by torch.compile.

The fast path (issue 4) compiles two pure functions of tensors, with no autograd graph:
- `forward(state, sig, eps, gains)` -> next state (and optionally the record), and
- `vjp(state, sig, eps, gains, cot_state, cot_gains_acc)` -> cotangents of the state and the
  running sum of the gains' cotangents: the step's vector-Jacobian product (torch.func.vjp),
  recomputing the step inside the fused kernel.
`_adjoint.py` chains them into a reverse-mode rollout. Per-call overhead of an inference-mode
compiled function is ~0.1 ms, against ~1 ms for an autograd-recording compiled call, which
is why the gradient does not simply record through the compiled step.

Compiled functions are cached per (scenario, dt, options) so repeated simulate calls with
the same scenario reuse them (torch.compile guards on the config object's identity).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ._step import LoopState, Record, StepConfig, step

__all__ = ["Engine", "get_engine", "FLOAT_FIELDS", "BOOL_FIELDS"]

FLOAT_FIELDS = tuple(f for f in LoopState._fields if f not in ("failed", "violated"))
BOOL_FIELDS = ("failed", "violated")


def split(state: LoopState) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    return tuple(getattr(state, f) for f in FLOAT_FIELDS), tuple(getattr(state, f) for f in BOOL_FIELDS)


def join(fl: tuple[torch.Tensor, ...], bl: tuple[torch.Tensor, ...]) -> LoopState:
    return LoopState(**dict(zip(FLOAT_FIELDS, fl, strict=True)), **dict(zip(BOOL_FIELDS, bl, strict=True)))


@dataclass(eq=False)
class Engine:
    """Pure step functions over split states (float fields, bool fields)."""

    cfg: StepConfig
    name: str
    forward: Callable
    forward_record: Callable
    vjp: Callable


def _make_pure(cfg: StepConfig):
    def forward(fl, bl, sig, eps, g):
        st, _ = step(join(fl, bl), sig, eps, g, cfg)
        return split(st)

    def forward_record(fl, bl, sig, eps, g):
        st, rec = step(join(fl, bl), sig, eps, g, cfg)
        return split(st), tuple(rec)

    def vjp(fl, bl, sig, eps, g, cot, gacc):
        def f(fl_, g_):
            st, _ = step(join(fl_, bl), sig, eps, g_, cfg)
            return split(st)[0]

        _, pullback = torch.func.vjp(f, fl, g)
        cot_fl, cot_g = pullback(cot)
        return cot_fl, tuple(a + b for a, b in zip(gacc, cot_g, strict=True))

    return forward, forward_record, vjp


_CACHE: dict[tuple, Engine] = {}
_LOCK = threading.Lock()


def get_engine(cfg: StepConfig, compile: bool) -> Engine:
    """The engine for this configuration; compiled ones are cached and shared."""
    fwd, fwd_rec, vjp = _make_pure(cfg)
    if not compile or os.environ.get("CFC_TORCH_NO_COMPILE"):
        why = " (compile disabled by CFC_TORCH_NO_COMPILE)" if compile else ""
        return Engine(cfg, "eager" + why, fwd, fwd_rec, vjp)
    key = (id(cfg.scenario), cfg.dt, cfg.barrier_onset, cfg.state_limit, cfg.brownian_bridge)
    with _LOCK:
        eng = _CACHE.get(key)
        if eng is not None and eng.cfg.scenario is cfg.scenario:
            return eng
        opts = dict(dynamic=False, fullgraph=True)
        eng = Engine(
            cfg, "compiled",
            torch.compile(fwd, **opts), torch.compile(fwd_rec, **opts), torch.compile(vjp, **opts),
        )
        _CACHE[key] = eng
        return eng


def eager_twin(engine: Engine) -> Engine:
    """The same engine without compilation (fallback when a compiler fails)."""
    fwd, fwd_rec, vjp = _make_pure(engine.cfg)
    return Engine(engine.cfg, "eager", fwd, fwd_rec, vjp)


def record_from(tensors: tuple[torch.Tensor, ...]) -> Record:
    return Record(*tensors)
