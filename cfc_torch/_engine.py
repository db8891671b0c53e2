"""Step engines: the same `step`, run eagerly or fused by torch.compile.

The fast path compiles pure functions of a few packed tensors, with no autograd
graph:
- `forward(S, Bm, sig, eps, G)` -> next (S, Bm), where S (D, P, M) packs every float field
  of the loop state channels-first, Bm (2, P, M) the failed/violated flags and G (5n+2+n·K, P, 1)
  the gains and the barrier bounds' table; `forward_record` also returns the record of the step;
- `vjp(S, Bm, sig, eps, G, cot_S, acc_G)` -> (cotangent of S, acc_G + cotangent of G): the
  step's vector-Jacobian product (torch.func.vjp), recomputing the step inside the kernel.
`_adjoint.py` chains them into a reverse-mode rollout. Loops call them inside
`Engine.unguarded` (guards checked on the first call only). Packing matters: the per-call cost of
a compiled function grows with its number of tensor arguments and outputs (guards, output
allocation), and at a few hundred paths that cost, not arithmetic, sets the speed.

Compiled engines are cached by content (`_content_key`: the plant's functions, dead zone,
filter, fuzzy basis, options and the run's constants), at most CACHE_SIZE of them, so repeated
simulate calls with equal scenarios reuse them.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch

from ._step import LoopState, Record, StepConfig, step

__all__ = ["Engine", "get_engine", "eager_twin", "pack_state", "unpack_state", "pack_gains", "unpack_gains",
           "state_layout", "variant_param_rows"]

BOOL_FIELDS = ("failed", "violated")
FLOAT_FIELDS = tuple(f for f in LoopState._fields if f not in BOOL_FIELDS)


def _widths(n: int, m: int) -> dict[str, int]:
    """Rows of each float field in the packed state (channels-first fields have n or n-1; the
    controller variant's state eta has m)."""
    width = {"x": n, "w": n - 1, "z2": n - 1, "r": n, "theta": n, "eta": m,
             "peak_x": n, "peak_xi": n, "min_margin_x": n, "min_margin_xi": n}
    return {f: width.get(f, 1) for f in FLOAT_FIELDS}


def state_layout(cfg: StepConfig) -> tuple[int, int]:
    """(n, m): the scenario's channels and the rows of its controller variant's state."""
    sc = cfg.scenario
    variant = sc.options.variant
    return sc.n, 0 if variant is None else variant.state_rows(sc.n, sc.fuzzy.rules)


def _pack_fields(fields) -> torch.Tensor:
    """One (D, P, M) tensor from the fields: (w, P, M) tensors, (P, M) rows or tuples of rows.

    Rows go in with one stack, so that under torch.compile each row is computed straight into
    its slice of the output (a field stacked first would be copied once more).
    """
    fields = list(fields)
    if all(isinstance(f, tuple) or f.dim() == 2 for f in fields):
        return torch.stack(_flat_rows(fields), dim=0)
    return torch.cat([t if t.dim() == 3 else t[None] for t in fields], dim=0)


def _flat_rows(fields) -> tuple[torch.Tensor, ...]:
    """The rows of the fields, in order: a (P, M) row as itself, a tuple of rows as its rows."""
    return tuple(r for f in fields for r in (f if isinstance(f, tuple) else (f,)))


def _unpack_fields(S, n: int, m: int) -> tuple:
    """One item per float field of LoopState, from S (D, P, M) or from the tuple of its D rows.

    From S: views, channels-first (w, P, M) or one row (P, M). From rows: a channel field is
    the tuple of its rows (as `step` accepts them), a one-row field the row itself.
    """
    out, at = [], 0
    for f, wdt in _widths(n, m).items():
        out.append(S[at : at + wdt] if f in _CHANNEL_FIELDS else S[at])
        at += wdt
    return tuple(out)


_CHANNEL_FIELDS = frozenset(("x", "w", "z2", "r", "theta", "eta", "peak_x", "peak_xi", "min_margin_x",
                             "min_margin_xi"))


def pack_state(state: LoopState) -> tuple[torch.Tensor, torch.Tensor]:
    """LoopState -> (S (D, P, M) float, Bm (2, P, M) bool)."""
    S = _pack_fields(getattr(state, f) for f in FLOAT_FIELDS)
    Bm = torch.stack([getattr(state, f) for f in BOOL_FIELDS], dim=0)
    return S, Bm


def _join(fields: tuple[torch.Tensor, ...], Bm: torch.Tensor) -> LoopState:
    return LoopState(**dict(zip(FLOAT_FIELDS, fields, strict=True)), failed=Bm[0], violated=Bm[1])


def unpack_state(S: torch.Tensor, Bm: torch.Tensor, n: int, m: int) -> LoopState:
    return _join(_unpack_fields(S, n, m), Bm)


def pack_gains(g: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """(c, a, gamma, sigma) (n, P, 1), (zeta, zeta_m) (P, 1), kb offsets (n, P, 1), kb
    amplitudes (n·K, P, 1) and the variant's parameters (g, P, 1) -> G (5n + 2 + g + n·K, P, 1),
    packed as c, a, γ, σ, ζ, ζ_m, variant, offsets, amplitudes."""
    return torch.cat([*g[:4], g[4][None], g[5][None], g[8], g[6], g[7]], dim=0)


def unpack_gains(G: torch.Tensor, n: int, g: int) -> tuple[torch.Tensor, ...]:
    """The inverse of pack_gains for g variant rows (K follows from G's length)."""
    k = 4 * n
    o = k + 2 + g
    return (G[0:n], G[n : 2 * n], G[2 * n : 3 * n], G[3 * n : k], G[k], G[k + 1], G[o : o + n], G[o + n :],
            G[k + 2 : o])


def variant_param_rows(cfg: StepConfig) -> int:
    """Rows of the controller variant's parameters in the packed gains (0: the paper's structure)."""
    sc = cfg.scenario
    variant = sc.options.variant
    return 0 if variant is None else sum(rows for _, rows in variant.param_rows(sc.n))


@dataclass(eq=False)
class Engine:
    """Pure step functions over packed tensors (see the module docstring)."""

    cfg: StepConfig
    name: str
    forward: Callable
    forward_record: Callable
    vjp: Callable
    cpp_wrapper: bool = False

    @contextlib.contextmanager
    def unguarded(self, calls: dict[str, tuple]) -> Iterator[None]:
        """Call each named function once with its example arguments, then skip dynamo's guards.

        A compiled call first checks ~100 guards (shapes, strides, dtypes, the config object)
        before it runs the kernel: ~15-35 us of the ~100-240 us a step costs at 256 paths
        (measured on the 2-core CPU, example 1). Inside a rollout every call has the metadata of
        the first one, so after one guarded call per function (which compiles if needed),
        `torch.compiler.set_stance(skip_guard_eval_unsafe=True)` keeps only the guards that tell
        cached graphs apart. The loop must only pass tensors like the examples (same shapes,
        strides, dtypes, devices); eager engines need no warm-up and get a no-op context.
        """
        if self.name != "compiled":
            yield
            return
        for fn, args in calls.items():
            getattr(self, fn)(*args)
        with torch.compiler.set_stance(skip_guard_eval_unsafe=True):
            yield


def _make_pure(cfg: StepConfig):
    n, m = state_layout(cfg)
    gv = variant_param_rows(cfg)

    def forward(S, Bm, sig, eps, G):
        st, _ = step(unpack_state(S, Bm, n, m), sig, eps, unpack_gains(G, n, gv), cfg, stack=False)
        return pack_state(st)

    def forward_record(S, Bm, sig, eps, G):
        st, rec = step(unpack_state(S, Bm, n, m), sig, eps, unpack_gains(G, n, gv), cfg)
        return (*pack_state(st), *rec)

    def vjp(S, Bm, sig, eps, G, cot, acc):
        # Differentiate w.r.t. the rows of S, not S itself: the backward of ~30 slices of one
        # tensor would be that many full-size slice-scatters per step (measured: ~2x slower).
        # Rows in, rows out, so the step's backward stays one loop over the paths, each
        # cotangent row written straight into its slice of the packed output.
        def f(rows, gains_):
            st, _ = step(_join(_unpack_fields(rows, n, m), Bm), sig, eps, gains_, cfg, stack=False)
            return _flat_rows(getattr(st, k) for k in FLOAT_FIELDS)

        _, pullback = torch.func.vjp(f, S.unbind(0), unpack_gains(G, n, gv))
        cot_rows, cot_gains = pullback(cot.unbind(0))
        return torch.stack(cot_rows, 0), acc + pack_gains(cot_gains)

    return forward, forward_record, vjp


_CACHE: OrderedDict[tuple, Engine] = OrderedDict()
_LOCK = threading.Lock()
#: Compiled engines kept (least recently used dropped first): each holds three compiled graphs.
CACHE_SIZE = 8


def _content_key(cfg: StepConfig, cpp: bool) -> tuple:
    """What the compiled step depends on: the plant's functions and sizes, the dead zone, the
    filter, the fuzzy basis, the controller options and the run's constants. Signals, the
    initial state and the horizon enter as data, so scenarios that differ only there (e.g. a
    `dataclasses.replace` of t_final or kb) share one engine."""
    sc = cfg.scenario
    fz = sc.fuzzy
    centres = torch.as_tensor(fz.centres, dtype=torch.float64)
    return (sc.plant.drift, sc.plant.diffusion, sc.plant.n, sc.plant.r, sc.dead_zone, sc.command_filter,
            (tuple(centres.shape), tuple(centres.flatten().tolist()), float(fz.width)), sc.options,
            cfg.dt, cfg.barrier_onset, cfg.state_limit, cfg.brownian_bridge, cpp)


def cpp_wrapper_default() -> bool:
    """Whether compiled engines use inductor's C++ wrapper (CFC_TORCH_CPP_WRAPPER=0 turns it off).

    The Python wrapper that inductor generates around its kernels allocates every buffer and
    view from Python (~80 calls per step here); the C++ wrapper does the same in C++. Measured
    on the 2-core CPU, 1 thread, example 1: forward call 144 -> 85 us at 1 path, vjp 205 -> 129
    us (benchmarks/bench.py reports the effect on whole rollouts).
    """
    return os.environ.get("CFC_TORCH_CPP_WRAPPER", "1") not in ("0", "false", "no")


def vjp_options(cpp_wrapper: bool) -> dict:
    """Inductor options for the compiled VJP (the forward gets inductor's defaults).

    - realize_reads_threshold=1 (default 4): keep every intermediate read more than once in a
      buffer instead of recomputing it in each consumer loop. The step's backward reads its
      forward values many times; recomputation makes the VJP ~7x the forward's arithmetic.
      Measured, 2-core CPU, f64: VJP 342 -> 233 us at 256 paths, 4342 -> 2116 us at 4,096. The
      forward is a little slower with it (115 -> 123 us), so only the VJP gets it.
    - max_fusion_size=16 (default 64): smaller loops. The one big loop body spilled its
      registers (perf: ~65 % of its samples were vector moves to/from the stack).
    - memory_planning (C++ wrapper only): the ~150 intermediate buffers come from one pool
      allocated per call instead of one malloc/free each: 187 -> 151 at 256 paths, no change
      at 4,096 (1,308 -> 1,296). With the Python wrapper it is 2.4x slower (each buffer
      becomes a Python call), so that fallback gets max_fusion_size alone (291 -> 260).

    The last two figures come from `python benchmarks/ab_step.py` (both variants compiled in one
    process and timed alternately; 2-core CPU, 1 thread, f64, VJP median us/step). Both:
    219 -> 148 at 256 paths, 1,929 -> 1,315 at 4,096; f32 about equal (134 -> 136 at 256,
    1,161 -> 1,123 at 4,096). Bit-identical results. The forward (one loop already) gains from
    neither: 795 -> 804 us at 4,096 paths with max_fusion_size, 83 -> 82 at 256 with memory
    planning.
    """
    return {"realize_reads_threshold": 1, "max_fusion_size": 16, **({"memory_planning": True} if cpp_wrapper else {})}


def get_engine(cfg: StepConfig, compile: bool, cpp_wrapper: bool | None = None) -> Engine:
    """The engine for this configuration; compiled ones are cached and shared."""
    if not compile or os.environ.get("CFC_TORCH_NO_COMPILE"):
        why = " (compile disabled by CFC_TORCH_NO_COMPILE)" if compile else ""
        return Engine(cfg, "eager" + why, *_make_pure(cfg))
    cpp = cpp_wrapper_default() if cpp_wrapper is None else cpp_wrapper
    key = _content_key(cfg, cpp)
    with _LOCK:
        eng = _CACHE.get(key)
        if eng is not None:
            _CACHE.move_to_end(key)
            return eng
        fwd, fwd_rec, vjp = _make_pure(cfg)
        base = {"cpp_wrapper": True} if cpp else {}

        def comp(fn, **options):
            return torch.compile(fn, dynamic=False, fullgraph=True, options={**base, **options})

        eng = Engine(cfg, "compiled", comp(fwd), comp(fwd_rec), comp(vjp, **vjp_options(cpp)), cpp_wrapper=cpp)
        _CACHE[key] = eng
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
        return eng


def eager_twin(engine: Engine) -> Engine:
    """The same engine without compilation (fallback when a compiler fails)."""
    return Engine(engine.cfg, "eager", *_make_pure(engine.cfg))


def record_from(tensors: tuple[torch.Tensor, ...]) -> Record:
    return Record(*tensors)
