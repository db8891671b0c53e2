"""One step of the reference scheme (SPEC §4), batched over (P, paths).

Pure function of tensors: the same code runs eagerly, under torch.compile, and inside
torch.utils.checkpoint segments. Failure handling (SPEC §4, NUMERICS.md):
- a path fails at t_k when some K_i <= 0, a state is non-finite or beyond ``state_limit``,
  or v is non-finite; it fails at t_{k+1} when its Euler candidate is non-finite;
- the reason is kept as a PathStatus code (Result.status): at t_k a state beyond
  ``state_limit``, else a barrier crossed (some K_i <= 0), else a non-finite v; at t_{k+1} a
  non-finite candidate;
- a failed path is frozen (its state is carried by torch.where, whose unselected branch
  was computed from sanitised inputs, so no NaN or inf gradient leaks), its v = u = 0 from
  then on and it stops accumulating integrals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from .laws import law_rows
from .plant import evaluate_channels_first
from .result import PathStatus
from .scenario import Scenario

__all__ = ["LoopState", "StepConfig", "step", "SIG_COLUMNS"]


def SIG_COLUMNS(n: int, terms: int = 1) -> dict[str, slice]:
    """Layout of the per-step signal row: t, x_d, ẋ_d, the barrier bounds' basis (n·K values
    β_ik(t) and n·K rates β'_ik(t), channel-major), kc (n), w_int, w_late.

    The step forms kb_i = o_i + Σ_k A_ik β_ik and k̇b_i = Σ_k A_ik β'_ik with the design's offset o
    and amplitudes A from the gains rows (per candidate, differentiable). For a sum of sines
    β = sin(ω t + φ), β' = ω cos(ω t + φ); any other kb signal is its own basis (K = 1,
    β = kb(t), β' = k̇b(t), o = 0, A = 1).
    """
    cols, at = {}, 0
    for name, width in (("t", 1), ("xd", 1), ("xd_dot", 1), ("kb_basis", n * terms), ("kb_basis_rate", n * terms),
                        ("kc", n), ("w_int", 1), ("w_late", 1)):
        cols[name] = slice(at, at + width)
        at += width
    return cols


class LoopState(NamedTuple):
    """The loop carry. B = (P, paths); channels first, so paths are the innermost axis.

    Dynamics: x (n, *B), w (n-1, *B), z2 (n-1, *B), r (n, *B), theta (n, *B), eta (m, *B) the
    controller variant's state (m = 0 for the paper's structure, `cfc_torch.variants`).
    Status: failed, violated (*B,) bool; t_failed, t_violated (*B,) (inf when none); status (*B,)
    the PathStatus code of a failed path (0 while it runs), a float row like the dynamics (the
    engine packs every float field into one tensor; codes 0-3 are exact in float32).
    Running summaries (*B,): int_e2, int_e2_late, int_e_late, int_u2, int_v2, barrier_x, barrier_xi,
    max_abs_e, max_abs_u, max_abs_v, log_survival (Brownian bridge); (n, *B): peak_x (max |x|/kc),
    peak_xi (max |ξ|/kb), min_margin_x (min kc - |x|), min_margin_xi (min kb - |ξ|).
    """

    x: torch.Tensor
    w: torch.Tensor
    z2: torch.Tensor
    r: torch.Tensor
    theta: torch.Tensor
    eta: torch.Tensor
    failed: torch.Tensor
    t_failed: torch.Tensor
    status: torch.Tensor
    violated: torch.Tensor
    t_violated: torch.Tensor
    int_e2: torch.Tensor
    int_e2_late: torch.Tensor
    int_e_late: torch.Tensor
    int_u2: torch.Tensor
    int_v2: torch.Tensor
    barrier_x: torch.Tensor
    barrier_xi: torch.Tensor
    max_abs_e: torch.Tensor
    max_abs_u: torch.Tensor
    max_abs_v: torch.Tensor
    log_survival: torch.Tensor
    peak_x: torch.Tensor
    peak_xi: torch.Tensor
    min_margin_x: torch.Tensor
    min_margin_xi: torch.Tensor


class Record(NamedTuple):
    """What one index k records (values at s_k): shapes (n, *B) or (*B,)."""

    x: torch.Tensor
    xi: torch.Tensor
    r: torch.Tensor
    theta: torch.Tensor
    w: torch.Tensor  # w[0] = x_d
    v: torch.Tensor
    u: torch.Tensor
    eta: torch.Tensor  # (m, *B), the controller variant's state


@dataclass(frozen=True, eq=False)
class StepConfig:
    """Static data of a run (not differentiated)."""

    scenario: Scenario
    dt: float
    barrier_onset: float
    state_limit: float
    brownian_bridge: bool


def _all_ok(rows, limit: float | None = None) -> torch.Tensor:
    """Elementwise: every row finite (or, with ``limit``, |row| <= limit; NaN fails both).

    Row by row under torch.compile (the fused step's one loop); eagerly on the rows stacked, one
    test and one reduction instead of two operations a row (the same booleans)."""
    if not torch.compiler.is_compiling():
        X = torch.stack(torch.broadcast_tensors(*rows))
        return (torch.isfinite(X) if limit is None else X.abs() <= limit).all(0)
    ok = None
    for t in rows:
        good = torch.isfinite(t) if limit is None else (t.abs() <= limit)
        ok = good if ok is None else ok & good
    return ok


def _rows(field) -> tuple[torch.Tensor, ...]:
    """A channel field, given as a (w, *B) tensor or as a tuple of w rows, as rows."""
    return field if isinstance(field, tuple) else field.unbind(0)


def _whole(field, like: torch.Tensor | None = None) -> torch.Tensor:
    """A channel field as one (w, *B) tensor (an empty tuple of rows: (0, *like.shape))."""
    if isinstance(field, tuple):
        return torch.stack(field, 0) if field else like.new_zeros((0, *like.shape))
    return field


def _sum(rows):
    out = rows[0]
    for t in rows[1:]:
        out = out + t
    return out


# PathStatus codes as plain floats: dynamo does not trace float() of an IntEnum member.
_BARRIER_CROSSED, _NON_FINITE, _STATE_LIMIT = (float(int(s)) for s in (PathStatus.BARRIER_CROSSED,
                                                                     PathStatus.NON_FINITE, PathStatus.STATE_LIMIT))


def _stop_reason(old: torch.Tensor, bad_now: torch.Tensor, state_ok: torch.Tensor,
                 barrier_ok: torch.Tensor) -> torch.Tensor:
    """The status after index k: the PathStatus of a path failing at t_k, else the old code.

    Chosen by torch.where (no branch on tensor values: the step stays one fused loop). The carry
    is finite by construction (a non-finite Euler candidate is never carried, see `step`), so a
    state failing |s| <= state_limit at t_k is one beyond the limit; a path with its states in
    range and every K_i > 0 failed because v is non-finite.
    """
    code = torch.where(~state_ok, _STATE_LIMIT, torch.where(~barrier_ok, _BARRIER_CROSSED, _NON_FINITE))
    return torch.where(bad_now, code.to(old.dtype), old)


def _barrier_bounds(basis, basis_rate, offset, amplitude, n: int) -> tuple[list, list]:
    """kb_i = o_i + Σ_k A_ik β_ik and k̇b_i = Σ_k A_ik β'_ik, each (P, 1) (see SIG_COLUMNS)."""
    terms = len(amplitude) // n
    kb, kb_dot = [], []
    for i in range(n):
        ks = range(i * terms, (i + 1) * terms)
        kb.append(offset[i] + _sum([amplitude[j] * basis[j] for j in ks]))
        kb_dot.append(_sum([amplitude[j] * basis_rate[j] for j in ks]))
    return kb, kb_dot


class _Signals(NamedTuple):
    """The signal row at t_k, split by SIG_COLUMNS: scalars of shape () and rows per channel."""

    t: torch.Tensor
    xd: torch.Tensor
    xd_dot: torch.Tensor
    kc: tuple[torch.Tensor, ...]  # n values ()
    kb: list[torch.Tensor]  # n rows (P, 1)
    kb_dot: list[torch.Tensor]  # n rows (P, 1)
    w_int: torch.Tensor
    w_late: torch.Tensor


class _Dyn(NamedTuple):
    """The dynamic fields of the carry (or of its Euler candidate) as rows, each (P, M)."""

    x: tuple | list  # n rows
    w: tuple | list  # n-1 rows
    z2: tuple | list  # n-1 rows
    r: tuple | list  # n rows
    theta: tuple | list  # n rows
    eta: tuple | list  # m rows, the controller variant's state


class _Health(NamedTuple):
    """Which paths run at t_k, each (P, M): alive (not failed before t_k), alive_now (alive and
    healthy at t_k), bad_now (alive and failing at t_k), state_ok (every state within the limit);
    v (P, M): the control, 0 on paths not alive at t_k and where it is non-finite."""

    alive: torch.Tensor
    alive_now: torch.Tensor
    bad_now: torch.Tensor
    state_ok: torch.Tensor
    v: torch.Tensor


class _Ratios(NamedTuple):
    """Constraint ratios at t_k, n rows (P, M) each: |x_i|, |ξ_i|, |x_i|/kc_i, |ξ_i|/kb_i; over
    (P, M): some |x_i| >= kc_i."""

    ax: list[torch.Tensor]
    axi: list[torch.Tensor]
    q_x: list[torch.Tensor]
    q_xi: list[torch.Tensor]
    over: torch.Tensor


class _Stops(NamedTuple):
    """The failure and violation fields of the next carry, each (P, M) (see LoopState)."""

    failed: torch.Tensor
    t_failed: torch.Tensor
    status: torch.Tensor
    violated: torch.Tensor
    t_violated: torch.Tensor


def _flat(fields) -> tuple[torch.Tensor, ...]:
    return tuple(r for f in fields for r in f)


def _pack(rows, stack: bool):
    """A channel field of the next carry: one (w, P, M) tensor, or (stack=False) the tuple of its rows."""
    return torch.stack(rows, 0) if stack else tuple(rows)


def _signals_at(sig: torch.Tensor, gains: tuple[torch.Tensor, ...], n: int) -> _Signals:
    """The signals at t_k from the row ``sig`` (cols,), with kb_i and k̇b_i formed from the gains' table."""
    terms = gains[7].shape[0] // n
    col = SIG_COLUMNS(n, terms)
    t = sig[col["t"]][0]
    xd, xd_dot = sig[col["xd"]][0], sig[col["xd_dot"]][0]
    kc = sig[col["kc"]].unbind(0)
    kb, kb_dot = _barrier_bounds(sig[col["kb_basis"]].unbind(0), sig[col["kb_basis_rate"]].unbind(0),
                                 gains[6].unbind(0), gains[7].unbind(0), n)
    w_int, w_late = sig[col["w_int"]][0], sig[col["w_late"]][0]
    return _Signals(t, xd, xd_dot, kc, kb, kb_dot, w_int, w_late)


def _health(state: LoopState, laws, rows: tuple[torch.Tensor, ...], state_limit: float) -> _Health:
    """Failure at t_k (module docstring): some K_i <= 0, a state row of ``rows`` non-finite or
    beyond ``state_limit``, or v non-finite."""
    alive = ~state.failed
    state_ok = _all_ok(rows, limit=state_limit)
    v_finite = torch.isfinite(laws.v)
    ok_now = laws.barrier_ok & v_finite & state_ok
    bad_now = alive & ~ok_now
    alive_now = alive & ok_now
    zero = torch.zeros_like(laws.v)
    v = torch.where(alive_now, torch.where(v_finite, laws.v, zero), zero)
    return _Health(alive, alive_now, bad_now, state_ok, v)


def _constraint_ratios(X, xi, kc, kb) -> _Ratios:
    """|x_i|/kc_i, |ξ_i|/kb_i and the constraint check at t_k (SPEC §6).

    The check compares |x_i| >= kc_i, not the ratio |x_i|/kc_i >= 1, which misses a bound
    kc_i <= 0 (a scenario simulated with allow_infeasible).
    """
    n = len(X)
    ax = [xr.abs() for xr in X]
    axi = [xr.abs() for xr in xi]
    q_x = [ax[i] / kc[i] for i in range(n)]
    q_xi = [axi[i] / kb[i] for i in range(n)]
    over = ax[0] >= kc[0]
    for i in range(1, n):
        over = over | (ax[i] >= kc[i])
    return _Ratios(ax, axi, q_x, q_xi, over)


def _running_summaries(state: LoopState, hl: _Health, e, u, cr: _Ratios, s: _Signals, cfg: StepConfig,
                       stack: bool) -> dict:
    """The summaries of LoopState after index k: left Riemann sums (weight w_int dt) over paths
    alive at t_k, maxima and minima over paths not failed before t_k. e, u: (P, M)."""
    alive, v, n = hl.alive, hl.v, len(cr.ax)
    wa = hl.alive_now.to(e.dtype) * (s.w_int * cfg.dt)
    e2, u2, v2 = e * e, u * u, v * v
    onset = cfg.barrier_onset
    bx = _sum([torch.relu(q - onset) ** 2 for q in cr.q_x])
    bxi = _sum([torch.relu(q - onset) ** 2 for q in cr.q_xi])

    def running(old: torch.Tensor, rows, fn):  # fn: torch.maximum or torch.minimum
        return _pack([torch.where(alive, fn(o, r_), o) for o, r_ in zip(_rows(old), rows, strict=True)], stack)

    return dict(
        int_e2=state.int_e2 + wa * e2,
        int_e2_late=state.int_e2_late + wa * s.w_late * e2,
        int_e_late=state.int_e_late + wa * s.w_late * e,
        int_u2=state.int_u2 + wa * u2,
        int_v2=state.int_v2 + wa * v2,
        barrier_x=state.barrier_x + wa * bx,
        barrier_xi=state.barrier_xi + wa * bxi,
        max_abs_e=torch.where(alive, torch.maximum(state.max_abs_e, e.abs()), state.max_abs_e),
        max_abs_u=torch.where(alive, torch.maximum(state.max_abs_u, u.abs()), state.max_abs_u),
        max_abs_v=torch.where(alive, torch.maximum(state.max_abs_v, v.abs()), state.max_abs_v),
        peak_x=running(state.peak_x, cr.q_x, torch.maximum),
        peak_xi=running(state.peak_xi, cr.q_xi, torch.maximum),
        min_margin_x=running(state.min_margin_x, [s.kc[i] - cr.ax[i] for i in range(n)], torch.minimum),
        min_margin_xi=running(state.min_margin_xi, [s.kb[i] - cr.axi[i] for i in range(n)], torch.minimum),
    )


def _record(state: LoopState, laws, xd, W, v, u, e) -> Record:
    """The values at s_k: channel fields (w, P, M) (w = [x_d, w_2..w_n]), v, u, e (P, M)."""
    B = e.shape
    return Record(x=_whole(state.x), xi=torch.stack(laws.xi, 0), r=_whole(state.r), theta=_whole(state.theta),
                  w=torch.stack([xd.expand(B), *W], 0), v=v, u=u, eta=_whole(state.eta, e))


def _failures_at_tk(state: LoopState, hl: _Health, barrier_ok, t) -> tuple[torch.Tensor, ...]:
    """(failed, status, t_now, t_failed), each (P, M), after the checks at t_k."""
    failed = state.failed | hl.bad_now
    status = _stop_reason(state.status, hl.bad_now, hl.state_ok, barrier_ok)
    t_now = t.expand_as(state.t_failed)
    t_failed = torch.where(hl.bad_now, t_now, state.t_failed)
    return failed, status, t_now, t_failed


def _violations(state: LoopState, hit, t_hit) -> tuple[torch.Tensor, torch.Tensor]:
    """(violated, t_violated): a path is violated from its first hit on, at that hit's time t_hit."""
    violated = state.violated | hit
    t_violated = torch.where(hit & ~state.violated, t_hit, state.t_violated)
    return violated, t_violated


def _euler_maruyama(plant, t, X, x_whole, u, eps, dt: float) -> tuple[list[torch.Tensor], torch.Tensor]:
    """x_{k+1} = x_k + (x_{i+1} + f_i(x_k)) dt + Σ_j h_ij(x_k) ΔW_j, with x_{n+1} = u (eq. 1).

    Returns the candidate rows (P, M) and h (n, r, P, M). x_whole: the carry's x (n, P, M);
    eps: ε_k (M, r), ΔW_k = sqrt(dt) ε_k shared over P.

    The user's plant sees x as (paths, n), one transposed view of the channels-first carry per
    call, and runs in the carry's layout (plant.evaluate_channels_first): its outputs come back
    channels first, (n, *B) and (n, r, *B), and its gradients stay in rows. A (paths, n) buffer
    anywhere in the step (a plant's stack(dim=-1), or one view shared by drift and diffusion,
    whose gradients add up in that layout) makes inductor's loops strided and stops it
    vectorising them.
    """
    n, nr = plant.n, plant.r
    B = X[0].shape
    f, h = evaluate_channels_first(plant, t, x_whole.reshape(n, -1))
    f = f.reshape(n, *B).unbind(0)
    h = h.reshape(n, nr, *B)
    dW = eps * (dt**0.5)  # (M, r), shared over P
    x_c = []
    for i in range(n):
        noise = _sum([h[i, j] * dW[:, j] for j in range(nr)])
        chain = X[i + 1] if i < n - 1 else u
        x_c.append(X[i] + (chain + f[i]) * dt + noise)
    return x_c, h


def _filter_update(command_filter, W, Z2, laws, zeta, zeta_m, dt: float) -> tuple[list, list]:
    """(w_{k+1}, ζ_{2,k+1}) of the command filter (13) for channels 2..n, n-1 rows (P, M) each."""
    w_c, z2_c = [], []
    for j in range(len(W)):
        wj, zj = command_filter.update(W[j], Z2[j], laws.alpha[j], laws.wdot[j + 1], zeta, zeta_m, dt)
        w_c.append(wj)
        z2_c.append(zj)
    return w_c, z2_c


def _candidate(sc: Scenario, t, rows: _Dyn, x_whole, u, laws, eps, zeta, zeta_m,
               dt: float) -> tuple[_Dyn, torch.Tensor]:
    """The Euler / Euler-Maruyama candidate at t_{k+1}, derivatives at s_k (SPEC §4 step 4), and
    the plant's h (n, r, P, M) at s_k."""
    x_c, h = _euler_maruyama(sc.plant, t, rows.x, x_whole, u, eps, dt)
    w_c, z2_c = _filter_update(sc.command_filter, rows.w, rows.z2, laws, zeta, zeta_m, dt)
    r_c = [rows.r[i] + dt * laws.r_dot[i] for i in range(len(rows.r))]  # (26), (40), (54)
    th_c = [rows.theta[i] + dt * laws.theta_dot[i] for i in range(len(rows.theta))]  # (27), (41), (55)
    eta_c = [y + dt * d_ for y, d_ in zip(rows.eta, laws.eta_dot, strict=True)]
    return _Dyn(x_c, w_c, z2_c, r_c, th_c, eta_c), h


def _failures_at_tk1(state: LoopState, alive_now, cand_ok, over, hit, at_tk, t_now,
                     dt: float) -> tuple[torch.Tensor, torch.Tensor, _Stops]:
    """A path alive at t_k whose candidate is non-finite fails at t_{k+1} (PathStatus.NON_FINITE).

    at_tk: (failed, t_failed, status) after the checks at t_k. Returns alive_next (the paths
    that take their candidate), hit (a hit at t_k or a failure at t_{k+1}) and the stops.
    """
    failed, t_failed, status = at_tk
    alive_next = alive_now & cand_ok
    late_fail = alive_now & ~cand_ok
    t_failed = torch.where(late_fail, t_now + dt, t_failed)
    failed = failed | late_fail
    status = torch.where(late_fail, _NON_FINITE, status)
    t_hit = torch.where(late_fail & ~over, t_now + dt, t_now)
    hit = hit | late_fail
    return alive_next, hit, _Stops(failed, t_failed, status, *_violations(state, hit, t_hit))


def _bridge_log_survival(state: LoopState, keep_alive, hit, X, x_c, h, kc, dt: float, like) -> torch.Tensor:
    """log P(no crossing of ±kc_i between t_k and t_{k+1}), accumulated over the steps (P, M).

    Probability that x_i crossed ±kc_i between t_k and t_{k+1} given both ends inside
    (Gobet 2000; NUMERICS.md): p = exp(-2 d_k d_{k+1} / (σ_i² h)), σ_i² = Σ_j h_ij². Only paths
    alive at t_k (keep_alive), not hit and not violated before add to it; no gradient.
    """
    n, nr = len(X), h.shape[1]
    log_surv = state.log_survival
    with torch.no_grad():
        p_tot = torch.zeros_like(like)
        for i in range(n):
            var = _sum([h[i, j] * h[i, j] for j in range(nr)]) * dt
            var_s = torch.where(var > 0, var, torch.ones_like(var))
            x0d, x1d = X[i].detach(), x_c[i].detach()
            for sgn in (1.0, -1.0):
                d0 = kc[i] - sgn * x0d
                d1 = kc[i] - sgn * x1d
                inside = (d0 > 0) & (d1 > 0) & (var > 0)
                arg = torch.where(inside, -2.0 * d0 * d1 / var_s, torch.full_like(d0, -torch.inf))
                p_tot = p_tot + torch.exp(arg)
        p_tot = torch.clamp(p_tot, max=1.0 - 1e-12)
        keep = keep_alive & ~hit & ~state.violated
        return torch.where(keep, log_surv + torch.log1p(-p_tot), log_surv)


def _next_carry(state: LoopState, rows: _Dyn, cand: _Dyn, alive_next, stops: _Stops, new: dict, like,
                stack: bool) -> LoopState:
    """The carry at t_{k+1}: the candidate where alive_next, else the old rows (frozen)."""

    def carry(c_rows, old):
        return _pack([torch.where(alive_next, cr, o) for cr, o in zip(c_rows, old, strict=True)], stack)

    return state._replace(
        x=carry(cand.x, rows.x), w=carry(cand.w, rows.w), z2=carry(cand.z2, rows.z2), r=carry(cand.r, rows.r),
        theta=carry(cand.theta, rows.theta),
        eta=carry(cand.eta, rows.eta) if rows.eta else (_whole(state.eta, like) if stack else ()),
        failed=stops.failed, t_failed=stops.t_failed, status=stops.status, violated=stops.violated,
        t_violated=stops.t_violated, **new,
    )


def step(state: LoopState, sig: torch.Tensor, eps: torch.Tensor | None, gains: tuple[torch.Tensor, ...],
         cfg: StepConfig, final: bool = False, stack: bool = True) -> tuple[LoopState, Record]:
    """Advance from index k to k+1 (or, with final=True, only evaluate index k).

    Args:
        state: the carry at t_k (channels first; a channel field may also be a tuple of rows).
        sig: signal row at t_k, shape (cols,) (see SIG_COLUMNS).
        eps: standard normal noise ε_k, shape (paths, r); ΔW_k = sqrt(dt) ε_k, shared over P.
            Unused (may be None) when final=True.
        gains: (c, a, gamma, sigma) shaped (n, P, 1), (zeta, zeta_m) shaped (P, 1), then the
            barrier bounds' offsets (n, P, 1) and amplitudes (n·K, P, 1) (see SIG_COLUMNS), then
            the controller variant's parameters (g, P, 1) (g = 0 for the paper's structure).
        stack: False returns the new carry's channel fields as tuples of rows (P, M), for the
            engine to pack all rows with one concatenation (one copy less per row).

    The carry's channel fields are split into rows and every formula is written row by row
    and elementwise (sums and any/all over channels as chains of + and |/&, no channel axis,
    no stack until the new carry is assembled): under torch.compile the forward step is then
    one vectorised loop over the paths whose intermediates never go to a tensor buffer (with a
    channel axis inductor cuts it into ~20 loops writing ~90 buffers). The helpers it calls keep
    that form; under torch.compile they inline into the one loop.
    """
    sc = cfg.scenario
    s = _signals_at(sig, gains, sc.n)
    rows = _Dyn(*(_rows(f) for f in (state.x, state.w, state.z2, state.r, state.theta, state.eta)))
    c, a, gamma, sigma = (g.unbind(0) for g in gains[:4])
    zeta, zeta_m = gains[4], gains[5]

    # the control laws (25)-(27), (39)-(41), (53)-(55) at s_k, channel by channel
    laws = law_rows(rows.x, rows.w, rows.z2, rows.r, rows.theta, s.xd, s.xd_dot, s.kb, s.kb_dot,
                    (c, a, gamma, sigma, zeta, zeta_m), sc.command_filter, sc.fuzzy, sc.options, eta=rows.eta,
                    variant_params=gains[8].unbind(0))
    hl = _health(state, laws, _flat(rows), cfg.state_limit)
    u = sc.dead_zone(hl.v)
    e = rows.x[0] - s.xd
    cr = _constraint_ratios(rows.x, laws.xi, s.kc, s.kb)
    hit = cr.over | hl.bad_now  # a constraint crossed, or a failure, at t_k
    new = _running_summaries(state, hl, e, u, cr, s, cfg, stack)
    rec = _record(state, laws, s.xd, rows.w, hl.v, u, e)
    failed, status, t_now, t_failed = _failures_at_tk(state, hl, laws.barrier_ok, s.t)
    if final:
        violated, t_violated = _violations(state, hit, t_now)
        return state._replace(failed=failed, t_failed=t_failed, status=status, violated=violated,
                              t_violated=t_violated, **new), rec

    cand, h = _candidate(sc, s.t, rows, rec.x, u, laws, eps, zeta, zeta_m, cfg.dt)
    alive_next, hit, stops = _failures_at_tk1(state, hl.alive_now, _all_ok(_flat(cand)), cr.over, hit,
                                              (failed, t_failed, status), t_now, cfg.dt)
    new["log_survival"] = (_bridge_log_survival(state, hl.alive_now, hit, rows.x, cand.x, h, s.kc, cfg.dt, e)
                           if cfg.brownian_bridge else state.log_survival)
    return _next_carry(state, rows, cand, alive_next, stops, new, e, stack), rec
