"""`simulate`: the closed loop of SPEC §4, batched over paths and gain candidates."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import torch
import torch.utils.checkpoint

from ._errors import GainsError, NoiseError, ScenarioError
from ._step import SIG_COLUMNS, LoopState, Record, StepConfig, step
from ._adjoint import auto_segment, rollout_with_adjoint
from ._engine import eager_twin, get_engine, pack_gains, pack_state, state_layout, unpack_state
from .barrier import BarrierBounds
from .gains import Gains
from .noise import BLOCK, NoiseStream
from .result import EngineInfo, EngineKind, Result
from .scenario import Scenario
from .signals import SumOfSines

__all__ = ["simulate", "ScenarioWarning"]


class ScenarioWarning(UserWarning):
    """Raised (as a warning) when an infeasible scenario is simulated on purpose."""


def _signals(sc: Scenario, steps: int, dt: float, basis: Callable, dtype: torch.dtype, device) -> torch.Tensor:
    """Signal rows for k = 0..steps, shape (steps+1, cols); evaluated once, in float64.

    basis(t) -> (β, β') of the barrier bounds, each (T, n·K) (see _step.SIG_COLUMNS).
    """
    t = torch.arange(steps + 1, dtype=torch.float64) * dt
    w_int = torch.ones(steps + 1, 1, dtype=torch.float64)
    w_int[-1] = 0.0  # left Riemann sums over [0, T): the last index carries no weight
    w_late = (torch.arange(steps + 1) >= steps // 2).to(torch.float64)[:, None]
    beta, beta_rate = basis(t)
    rows = torch.cat(
        [t[:, None], sc.reference.value(t), sc.reference.rate(t), beta, beta_rate, sc.kc.value(t), w_int, w_late],
        dim=1,
    )
    assert rows.shape[1] == SIG_COLUMNS(sc.n, beta.shape[1] // sc.n)["w_late"].stop  # internal layout
    return rows.to(dtype=dtype, device=device)


def _barrier_design(sc: Scenario, gains: Gains, P: int, dtype, device) -> tuple[Callable, torch.Tensor, torch.Tensor]:
    """The barrier bounds of the run as (basis, offsets (n, P, 1), amplitudes (n·K, P, 1)).

    gains.kb when the design carries bounds, else the scenario's kb: a sum of sines gives its
    own table; any other signal is its own basis with offset 0 and amplitude 1.
    """
    n = sc.n
    kb = gains.kb
    if kb is None and isinstance(sc.kb, SumOfSines):
        kb = BarrierBounds.from_signal(sc.kb)
    if kb is None:
        def signal_basis(t):
            return sc.kb.value(t), sc.kb.rate(t)

        ones = torch.ones(n, P, 1, dtype=dtype, device=device)
        return signal_basis, torch.zeros_like(ones), ones
    if kb.n != n:
        raise GainsError(f"Gains.kb has {kb.n} channels; the scenario has n = {n}")
    omega, phase = kb.omega, kb.phase

    def sine_basis(t):
        arg = omega * t[:, None, None] + phase  # (T, n, K)
        return torch.sin(arg).reshape(t.shape[0], -1), (omega * torch.cos(arg)).reshape(t.shape[0], -1)

    off, amp = kb.to(dtype=dtype, device=device)  # (P', n), (P', n, K)
    off = off.expand(P, n).t().unsqueeze(-1)
    amp = amp.expand(P, n, kb.terms).permute(1, 2, 0).reshape(n * kb.terms, P, 1)
    return sine_basis, off, amp


def _check_barrier_design(sc: Scenario, gains: Gains, t_final: float) -> list[str]:
    """Reasons the design's own bounds gains.kb reach <= 0 on [0, t_final] (raised unless allowed)."""
    if gains.kb is None:
        return []
    mins = gains.kb.minimum(t_final).reshape(-1, sc.n)
    reasons = [f"Gains.kb_{i + 1} (candidate {p}) reaches {float(mins[p, i]):.3g} <= 0 on [0, {t_final:g}] s: the "
               "barrier is undefined there" for p in range(mins.shape[0]) for i in range(sc.n) if mins[p, i] <= 0]
    if reasons and not sc.allow_infeasible:
        raise GainsError("; ".join(reasons[:3]) + (f" (and {len(reasons) - 3} more)" if len(reasons) > 3 else "")
                         + ". Give bounds > 0 over the horizon (offset above the sum of |amplitude|)")
    return reasons


def _check_variant(sc: Scenario, gains: Gains) -> list[tuple[str, int]]:
    """The variant parameters' layout [(field, rows)]; GainsError where gains and variant disagree."""
    variant = sc.options.variant
    layout = [] if variant is None else variant.param_rows(sc.n)
    needed = {name for name, _ in layout}
    extra = [name for name in gains.variant_fields() if name not in needed]
    if extra:
        what = "the paper's structure" if variant is None else f"the {variant.name} variant"
        raise GainsError(
            f"Gains.{extra[0]} is set, but the scenario's controller is {what}, which has no such parameter; select "
            "the variant these gains belong to (scenario.with_controller(variant=...); for a gains file, "
            "cfc_torch.load_design(text).scenario(scenario)), or drop the field"
        )
    missing = [name for name in needed if getattr(gains, name) is None]
    if missing:
        start = {p.name: p.start for p in variant.parameters}
        raise GainsError(
            f"Gains.{missing[0]} is None, but the scenario's {variant.name} variant needs it; pass Gains(..., "
            f"{missing[0]}=...) (e.g. {start[missing[0]]:g}, the tuner's start) or variant.with_defaults(gains)"
        )
    return layout


def _initial_state(sc: Scenario, P: int, M: int, dtype, device,
                   variant_params: torch.Tensor | None = None) -> LoopState:
    """The carry at t = 0; variant_params (g, P, 1), the variant's parameters, give its initial
    state where it depends on them (None: the scenario has no variant)."""
    n = sc.n
    ini = sc.initial

    def rep(v: torch.Tensor) -> torch.Tensor:  # (k,) -> (k, P, M), channels first
        return v.to(dtype=dtype, device=device).reshape(-1, 1, 1).expand(v.shape[0], P, M).clone()

    zeros = torch.zeros(P, M, dtype=dtype, device=device)
    inf = torch.full((P, M), math.inf, dtype=dtype, device=device)
    false = torch.zeros(P, M, dtype=torch.bool, device=device)
    zn = torch.zeros(n, P, M, dtype=dtype, device=device)
    variant = sc.options.variant
    if variant is None:
        eta = torch.zeros(0, P, M, dtype=dtype, device=device)
    else:
        params, at = {}, 0
        for name, rows in variant.param_rows(n):
            params[name] = variant_params[at : at + rows, :, 0].t()  # (P, rows)
            at += rows
        eta0 = variant.initial_state(n, sc.fuzzy.rules, ini.x, params)  # (m, P), may carry gradients
        eta = eta0.to(dtype=dtype, device=device)[:, :, None].expand(-1, P, M).clone()
    return LoopState(
        x=rep(ini.x), w=rep(ini.w), z2=rep(ini.zeta2), r=rep(ini.r), theta=rep(ini.theta), eta=eta,
        failed=false, t_failed=inf, status=zeros.clone(), violated=false.clone(), t_violated=inf.clone(),
        int_e2=zeros, int_e2_late=zeros.clone(), int_e_late=zeros.clone(), int_u2=zeros.clone(), int_v2=zeros.clone(),
        barrier_x=zeros.clone(), barrier_xi=zeros.clone(), max_abs_e=zeros.clone(), max_abs_u=zeros.clone(),
        max_abs_v=zeros.clone(), log_survival=zeros.clone(), peak_x=zn, peak_xi=zn.clone(),
        min_margin_x=torch.full_like(zn, math.inf), min_margin_xi=torch.full_like(zn, math.inf),
    )


def _segment(state: LoopState, sig: torch.Tensor, eps: torch.Tensor, gains, cfg: StepConfig,
             record_mask: list[bool], step_fn: Callable) -> tuple[LoopState, list]:
    recs = []
    for j in range(sig.shape[0]):
        state, rec = step_fn(state, sig[j], eps[j], gains, cfg)
        if record_mask[j]:
            recs.append(rec)
    return state, recs


def _check_run(sc, gains, t_final: float | None, dt: float | None, record_every,
               checkpoint_every) -> tuple[float, float, int]:
    """(t_final, dt, steps) of the run (defaults: the scenario's).

    ScenarioError for a scenario or gains of the wrong type, a horizon that is not a whole
    number of steps, or a bad record_every or checkpoint_every.
    """
    if not isinstance(sc, Scenario):
        raise ScenarioError(f"scenario is a {type(sc).__name__}; pass a cfc_torch.Scenario (see cfc_torch.presets)")
    if not isinstance(gains, Gains):
        raise ScenarioError(f"gains is a {type(gains).__name__}; pass cfc_torch.Gains (e.g. scenario.paper_gains)")
    t_final = sc.t_final if t_final is None else t_final
    dt = sc.dt if dt is None else dt
    for name, val in (("t_final", t_final), ("dt", dt)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ScenarioError(f"{name} = {val!r}; it must be a finite number of seconds > 0")
    steps = round(t_final / dt)
    if steps < 1 or abs(steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ScenarioError(f"t_final = {t_final} is not a whole number of steps dt = {dt}; pick t_final = k * dt")
    if record_every is not None and (not isinstance(record_every, int) or record_every < 1):
        raise ScenarioError(f"record_every = {record_every!r}; give an int >= 1, or None to record no trajectory")
    if checkpoint_every is not None and (not isinstance(checkpoint_every, int) or checkpoint_every < 1):
        raise ScenarioError(f"checkpoint_every = {checkpoint_every!r}; give an int >= 1 (e.g. 200) or None")
    return t_final, dt, steps


def _noise(sc: Scenario, noise, *, steps: int, t_final: float, dt: float, n_paths, seed, rng: str, dtype,
           device) -> tuple[torch.Tensor | None, NoiseStream | None, int, torch.dtype, torch.device]:
    """The run's noise, given or drawn from a seed (explicit randomness, nothing seeded globally).

    Returns (noise (steps, M, r) or None, the seeded stream or None, M, dtype, device): given
    noise sets the dtype and device unless they are given (then they must agree). NoiseError
    for noise of the wrong shape, dtype or device, non-finite noise, or missing n_paths/seed.
    """
    if noise is None:
        if n_paths is None or seed is None:
            raise NoiseError("without noise=..., pass both n_paths and seed (randomness is explicit)")
        dtype = torch.float64 if dtype is None else dtype
        device = torch.device("cpu") if device is None else torch.device(device)
        stream = NoiseStream(n_paths, sc.plant.r, seed, dtype=dtype, device=device, rng=rng, steps=steps,
                             prefetch=True)
        return None, stream, n_paths, dtype, device
    if rng != "cpu":
        raise NoiseError(f"rng = {rng!r} applies to seeded noise, but noise=... was given; drop rng or noise")
    if not isinstance(noise, torch.Tensor) or noise.dim() != 3:
        shape = tuple(noise.shape) if isinstance(noise, torch.Tensor) else type(noise).__name__
        raise NoiseError(f"noise has shape {shape}; expected (steps, paths, r) = ({steps}, paths, {sc.plant.r})")
    if noise.shape[0] != steps or noise.shape[2] != sc.plant.r:
        raise NoiseError(
            f"noise has shape {tuple(noise.shape)}; expected ({steps}, paths, {sc.plant.r}) for t_final = {t_final}, "
            f"dt = {dt} and r = {sc.plant.r}"
        )
    if not noise.is_floating_point():
        raise NoiseError(f"noise has dtype {noise.dtype}; pass standard normal floats")
    bad = ~torch.isfinite(noise)
    if bool(bad.any()):
        k, m, j = (int(i) for i in bad.nonzero()[0])
        raise NoiseError(
            f"noise[{k}, {m}, {j}] = {float(noise[k, m, j])} is not finite; ε must be finite standard normal "
            "draws (a non-finite increment would put NaN into every gradient)"
        )
    if dtype is not None and noise.dtype != dtype:
        raise NoiseError(f"noise has dtype {noise.dtype} but dtype = {dtype}; cast the noise or drop dtype")
    noise = noise.contiguous()  # the compiled loop passes rows like its first (contiguous) one
    device = noise.device if device is None else torch.device(device)
    if noise.device != device:
        raise NoiseError(f"noise is on {noise.device} but device = {device}; move the noise or drop device")
    M = noise.shape[1]
    if n_paths is not None and n_paths != M:
        raise NoiseError(f"n_paths = {n_paths} but noise has {M} paths; drop n_paths or match it")
    return noise, None, M, noise.dtype, device


def _check_dtype(sc: Scenario, dtype: torch.dtype, device: torch.device) -> None:
    """ScenarioError unless dtype is float32/float64; the plant checked in the run's dtype and device."""
    if dtype not in (torch.float32, torch.float64):
        raise ScenarioError(f"dtype = {dtype}; use torch.float64 or torch.float32")
    if dtype != torch.float64 or device.type != "cpu":
        # The scenario checked its plant in float64 on the CPU; check it in the run's dtype too.
        sc.plant.check(sc.initial.x.to(dtype=dtype, device=device)[None].expand(2, sc.n).clone())


def _step_setup(sc: Scenario, gains: Gains, P: int, dtype, device, *, dt: float, barrier_onset: float,
                state_limit: float, brownian_bridge: bool) -> tuple[tuple[torch.Tensor, ...], StepConfig, Callable]:
    """(the step's gains tuple, its StepConfig, the barrier bounds' basis) for P candidates.

    The gains tuple: (c, a, gamma, sigma) (n, P, 1), (zeta, zeta_m) (P, 1), the barrier bounds'
    offsets (n, P, 1) and amplitudes (n·K, P, 1), the variant's parameters (g, P, 1).
    """
    layout = _check_variant(sc, gains)
    c_, a_, gam_, sig_, zeta_, zeta_m_ = gains.broadcast(sc.n, dtype=dtype, device=device)
    basis, kb_off, kb_amp = _barrier_design(sc, gains, P, dtype, device)
    var = gains.broadcast_variant(layout, sc.n, dtype=dtype, device=device).unsqueeze(-1)  # (g, P, 1)
    g = (*(t.t().unsqueeze(-1) for t in (c_, a_, gam_, sig_)), zeta_, zeta_m_, kb_off, kb_amp, var)
    cfg = StepConfig(scenario=sc, dt=float(dt), barrier_onset=float(barrier_onset), state_limit=float(state_limit),
                     brownian_bridge=bool(brownian_bridge))
    return g, cfg, basis


def _trajectories(recs: list[Record], P: int | None, recorded: bool) -> dict[str, torch.Tensor | None]:
    """Result's trajectories from the records: (T', [P,] M[, n]) each, None when nothing is recorded."""
    traj = {}
    for name in ("x", "xi", "r", "theta", "w", "v", "u", "eta"):
        if not recorded:
            traj[name] = None
        else:
            stacked = torch.stack([getattr(rr, name) for rr in recs], dim=0)  # (T', [n,] P, M)
            if stacked.dim() == 4:
                stacked = stacked.permute(0, 2, 3, 1)
            traj[name] = stacked if P is not None else stacked.squeeze(1)
    return traj


def _result(state: LoopState, recs: list[Record], rec_rows: list[int], *, P: int | None, steps: int, dt: float,
            dtype, device, record_every: int | None, brownian_bridge: bool, barrier_onset: float,
            reasons: list[str], engine: EngineInfo) -> Result:
    """The Result of a run: the final carry's summaries and the records taken at rec_rows."""

    def out(tensor: torch.Tensor) -> torch.Tensor:  # (P, M) or channels-first (n, P, M) -> ([P], M[, n])
        if tensor.dim() == 3:
            tensor = tensor.permute(1, 2, 0)
        return tensor if P is not None else tensor.squeeze(0)

    traj = _trajectories(recs, P, record_every is not None)
    bridge = None
    if brownian_bridge:
        bridge = out(-torch.expm1(state.log_survival))
    return Result(
        t=(torch.tensor(rec_rows, dtype=torch.float64) * dt).to(dtype=dtype, device=device) if record_every else None,
        **traj,
        status=out(state.status).to(torch.int64), failed=out(state.failed), t_failed=out(state.t_failed),
        violated=out(state.violated), t_violated=out(state.t_violated), int_e2=out(state.int_e2),
        int_e2_late=out(state.int_e2_late), int_e_late=out(state.int_e_late), int_u2=out(state.int_u2),
        int_v2=out(state.int_v2), barrier_x=out(state.barrier_x), barrier_xi=out(state.barrier_xi),
        max_abs_e=out(state.max_abs_e), max_abs_u=out(state.max_abs_u), max_abs_v=out(state.max_abs_v),
        peak_x=out(state.peak_x), peak_xi=out(state.peak_xi), min_margin_x=out(state.min_margin_x),
        min_margin_xi=out(state.min_margin_xi), bridge_crossing=bridge,
        t_final=float(steps * dt), dt=float(dt), steps=steps, barrier_onset=float(barrier_onset),
        warnings=tuple(reasons), engine=engine, final_state=state,
    )


def simulate(
    scenario: Scenario,
    gains: Gains,
    *,
    t_final: float | None = None,
    dt: float | None = None,
    noise: torch.Tensor | None = None,
    n_paths: int | None = None,
    seed: int | None = None,
    rng: str = "cpu",
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    record_every: int | None = 1,
    barrier_onset: float = 0.8,
    state_limit: float = 1e6,
    brownian_bridge: bool = False,
    checkpoint_every: int | None = None,
    compile: bool = False,
) -> Result:
    """Simulate the stochastic closed loop with the reference scheme of SPEC §4.

    Args:
        scenario: plant, bounds, dead zone, reference, initial state, filter and options.
        gains: design gains; a leading population dimension P runs P candidates on the same noise.
        t_final, dt: horizon and step in seconds (default: the scenario's). t_final/dt must be
            an integer number of steps.
        noise: ε of shape (steps, paths, r), standard normal; ΔW_k = sqrt(dt) ε_k. Its dtype and
            device set the simulation's unless ``dtype``/``device`` are given.
        n_paths, seed: without ``noise``, draw ε reproducibly (cfc_torch.noise.make_noise).
        rng: where seeded ε is drawn: "cpu" (default: float64 on the CPU, the same values on
            every device) or "device" (on ``device``: for GPUs, where the CPU stream would cap
            the speed; other values than the CPU's, fixed by the seed). See cfc_torch.noise.
        dtype: torch.float64 (checks) or torch.float32 (speed). Default float64.
        record_every: record every m-th row of the trajectory (plus the last); None records
            none and keeps only per-path summaries (for large Monte Carlo runs).
        barrier_onset: q0 of the barrier integrals ∫ relu(|x|/kc - q0)² dt (for tuning costs).
        state_limit: a state beyond this magnitude counts as a failure (keeps overflow out).
        brownian_bridge: also estimate crossings between grid points (Result.bridge_crossing).
        checkpoint_every: if set, wrap segments of this many steps in activation checkpointing
            (memory O(steps/segment) for gradients, at about one extra forward). None: on the
            compiled gradient path, keep every step's state when they fit in
            `cfc_torch._adjoint.STORE_ALL_BYTES` (3 GiB; no recomputation), else segments of
            100 steps; on the eager path, no checkpointing.
        compile: fuse the step with torch.compile (falls back to eager where no compiler works,
            giving the reason in Result.engine.fallback_reason).

    Returns:
        Result (see its docstring for the shapes). Gradients flow from every float output to
        every gain tensor that requires grad.

    Raises:
        GainsError, ScenarioError, NoiseError, InfeasibleScenarioError (all ValueError).
    """
    t_final, dt, steps = _check_run(scenario, gains, t_final, dt, record_every, checkpoint_every)
    sc = scenario
    reasons = sc.require_feasible(t_final) + _check_barrier_design(sc, gains, t_final)
    for msg in reasons:
        warnings.warn(f"{sc.name}: {msg}", ScenarioWarning, stacklevel=2)
    noise, stream, M, dtype, device = _noise(sc, noise, steps=steps, t_final=t_final, dt=dt, n_paths=n_paths,
                                             seed=seed, rng=rng, dtype=dtype, device=device)
    _check_dtype(sc, dtype, device)

    P = gains.population
    Pn = 1 if P is None else P
    g, cfg, basis = _step_setup(sc, gains, Pn, dtype, device, dt=dt, barrier_onset=barrier_onset,
                                state_limit=state_limit, brownian_bridge=brownian_bridge)
    sig = _signals(sc, steps, dt, basis, dtype, device)
    state = _initial_state(sc, Pn, M, dtype, device, g[8])

    need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in g)
    engine = EngineInfo(kind=EngineKind.EAGER)
    eng = None
    if compile:
        eng, engine = _compiled_engine(cfg, state, sig, g, need_grad, M)

    try:  # the seeded stream's background draw never outlives this call, also when it raises
        take = (lambda k0, k1: noise[k0:k1]) if stream is None else (lambda k0, k1: stream.take(k1 - k0))
        state, recs, rec_rows, engine = _rollout(eng, engine, state, sig, g, cfg, take, steps=steps, M=M,
                                                 need_grad=need_grad, record_every=record_every,
                                                 checkpoint_every=checkpoint_every)
    finally:
        if stream is not None:
            stream.close()
    # Final index: evaluate the controller at s_steps (for v, u, ξ and the checks), no update.
    state, last = step(state, sig[steps], None, g, cfg, final=True)
    if record_every is not None:
        recs.append(last)
        rec_rows.append(steps)
    return _result(state, recs, rec_rows, P=P, steps=steps, dt=dt, dtype=dtype, device=device,
                   record_every=record_every, brownian_bridge=brownian_bridge, barrier_onset=barrier_onset,
                   reasons=reasons, engine=engine)


def _rollout(eng, engine: EngineInfo, state: LoopState, sig, g, cfg: StepConfig, take: Callable, *, steps: int, M: int,
             need_grad: bool, record_every: int | None, checkpoint_every: int | None):
    """Steps 0..steps-1 from `state`: (final state, records, their row indices, the engine that ran).

    take(k0, k1) gives ε for steps k0..k1-1. Three ways: the fused gradient (compiled forward
    without a graph, fused per-step VJPs backward), the compiled forward (no gradient), or the
    eager step (autograd; segments under activation checkpointing if asked).
    """
    rec_rows: list[int] = []
    recs: list = []
    if eng is not None and need_grad and record_every is None:
        segment = checkpoint_every or auto_segment(state, steps)
        state = rollout_with_adjoint(eng, state, sig[:steps], take(0, steps), g, segment=segment)
        # an eager engine (compiling switched off, or a compiler that failed) runs the same adjoint, unfused
        fused = EngineInfo(kind=EngineKind.COMPILED_ADJOINT) if eng.name == "compiled" else engine
        return state, recs, rec_rows, fused
    if eng is not None and need_grad:  # recording trajectories with gradients: autograd through the eager step
        engine = EngineInfo(kind=EngineKind.EAGER, fallback_reason="compiled path has no gradient with recorded "
                            "trajectories; use record_every=None")
        eng = None
    if eng is not None:
        S, Bm = pack_state(state)
        G = pack_gains(g).contiguous()
        eps0 = torch.zeros(M, cfg.scenario.plant.r, dtype=sig.dtype, device=sig.device)
        warm = {"forward": (S, Bm, sig[0], eps0, G)}
        if record_every is not None:
            warm["forward_record"] = warm["forward"]
        with torch.no_grad(), eng.unguarded(warm):
            for k in range(0, steps, BLOCK):
                k1 = min(steps, k + BLOCK)
                eps = take(k, k1)
                for j in range(k, k1):
                    if record_every is not None and j % record_every == 0:
                        S, Bm, *rec = eng.forward_record(S, Bm, sig[j], eps[j - k], G)
                        recs.append(Record(*rec))
                        rec_rows.append(j)
                    else:
                        S, Bm = eng.forward(S, Bm, sig[j], eps[j - k], G)
        return unpack_state(S, Bm, *state_layout(cfg)), recs, rec_rows, engine
    seg = checkpoint_every or BLOCK
    for k in range(0, steps, seg):
        k1 = min(steps, k + seg)
        eps = take(k, k1)
        mask = [record_every is not None and (j % record_every == 0) for j in range(k, k1)]
        rec_rows += [j for j in range(k, k1) if mask[j - k]]
        if checkpoint_every is not None and need_grad:
            state, seg_recs = _checkpointed(state, sig[k:k1], eps, g, cfg, mask, step)
        else:
            state, seg_recs = _segment(state, sig[k:k1], eps, g, cfg, mask, step)
        recs += seg_recs
    return state, recs, rec_rows, engine


def _checkpointed(state, sig, eps, gains, cfg, mask, step_fn):
    """One segment under activation checkpointing (recomputed in backward)."""
    n_state = len(state)

    def run(*flat):
        st = LoopState(*flat[:n_state])
        g = tuple(flat[n_state:])
        st, recs = _segment(st, sig, eps, g, cfg, mask, step_fn)
        flat_recs = [t for rr in recs for t in rr]
        return (*st, *flat_recs)

    outs = torch.utils.checkpoint.checkpoint(run, *state, *gains, use_reentrant=False, preserve_rng_state=False)
    st = LoopState(*outs[:n_state])
    rest = outs[n_state:]
    width = len(Record._fields)
    recs = [Record(*rest[i : i + width]) for i in range(0, len(rest), width)]
    return st, recs


def _compiled_engine(cfg, state, sig, g, need_grad, M) -> tuple:
    """The compiled engine, probed once on the first step; eager (saying why) if compiling fails."""
    eng = get_engine(cfg, True)
    if eng.name != "compiled":  # "eager (why)": compiling is switched off
        return eng, EngineInfo(kind=EngineKind.EAGER, fallback_reason=eng.name.partition("(")[2].rstrip(")") or None)
    S, Bm = pack_state(state)
    G = pack_gains(g).detach().contiguous()
    eps0 = torch.zeros(M, cfg.scenario.plant.r, dtype=sig.dtype, device=sig.device)

    def probe(e):
        with torch.no_grad(), warnings.catch_warnings():
            # torch's compiler stack raises its own DeprecationWarnings while compiling; under
            # `-W error` they would abort the compile.
            warnings.simplefilter("ignore", DeprecationWarning)
            S1, _ = e.forward(S, Bm, sig[0], eps0, G)
            if need_grad:
                e.vjp(S, Bm, sig[0], eps0, G, S1, torch.zeros_like(G))

    def engines():
        yield eng
        if eng.cpp_wrapper:  # the C++ wrapper needs a working C++ toolchain; then try the Python one
            yield get_engine(cfg, True, cpp_wrapper=False)

    first = None
    for e in engines():
        try:
            probe(e)
            return e, EngineInfo(kind=EngineKind.COMPILED)
        except Exception as exc:  # any compiler failure: the next engine, else eager, said in Result.engine
            first = first or exc
    msg = f"{type(first).__name__}: {str(first).splitlines()[0][:200] if str(first) else ''}"
    return eager_twin(eng), EngineInfo(kind=EngineKind.EAGER, fallback_reason=f"compile failed: {msg}")
