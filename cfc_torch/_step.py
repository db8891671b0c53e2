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
    """Elementwise: every row finite (or, with ``limit``, |row| <= limit; NaN fails both)."""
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
    channel axis inductor cuts it into ~20 loops writing ~90 buffers).
    """
    sc = cfg.scenario
    n = sc.n
    terms = gains[7].shape[0] // n
    col = SIG_COLUMNS(n, terms)
    t = sig[col["t"]][0]
    xd, xd_dot = sig[col["xd"]][0], sig[col["xd_dot"]][0]
    kc = sig[col["kc"]].unbind(0)
    kb, kb_dot = _barrier_bounds(sig[col["kb_basis"]].unbind(0), sig[col["kb_basis_rate"]].unbind(0),
                                 gains[6].unbind(0), gains[7].unbind(0), n)
    w_int, w_late = sig[col["w_int"]][0], sig[col["w_late"]][0]
    X, W, Z2, R, TH, ETA = (_rows(f) for f in (state.x, state.w, state.z2, state.r, state.theta, state.eta))
    c, a, gamma, sigma = (g.unbind(0) for g in gains[:4])
    zeta, zeta_m = gains[4], gains[5]

    laws = law_rows(X, W, Z2, R, TH, xd, xd_dot, kb, kb_dot, (c, a, gamma, sigma, zeta, zeta_m),
                    sc.command_filter, sc.fuzzy, sc.options, eta=ETA, variant_params=gains[8].unbind(0))
    alive = ~state.failed
    state_ok = _all_ok((*X, *W, *Z2, *R, *TH, *ETA), limit=cfg.state_limit)
    v_finite = torch.isfinite(laws.v)
    ok_now = laws.barrier_ok & v_finite & state_ok
    bad_now = alive & ~ok_now
    alive_now = alive & ok_now
    zero = torch.zeros_like(laws.v)
    v = torch.where(alive_now, torch.where(v_finite, laws.v, zero), zero)
    u = sc.dead_zone(v)
    e = X[0] - xd

    # Constraint check at t_k (SPEC §6): |x_i| >= kc_i, or a failure at this index. Compared as
    # |x_i| >= kc_i, not as the ratio |x_i|/kc_i >= 1, which misses a bound kc_i <= 0 (a scenario
    # simulated with allow_infeasible).
    ax = [xr.abs() for xr in X]
    axi = [xr.abs() for xr in laws.xi]
    q_x = [ax[i] / kc[i] for i in range(n)]
    q_xi = [axi[i] / kb[i] for i in range(n)]
    over = ax[0] >= kc[0]
    for i in range(1, n):
        over = over | (ax[i] >= kc[i])
    hit = over | bad_now

    # Running summaries: integrals over paths alive at t_k, maxima over paths not failed before t_k.
    dt = cfg.dt
    wa = alive_now.to(e.dtype) * (w_int * dt)
    e2, u2, v2 = e * e, u * u, v * v
    onset = cfg.barrier_onset
    bx = _sum([torch.relu(q - onset) ** 2 for q in q_x])
    bxi = _sum([torch.relu(q - onset) ** 2 for q in q_xi])

    def pack(rows):
        return torch.stack(rows, 0) if stack else tuple(rows)

    def running(old: torch.Tensor, rows, fn):  # fn: torch.maximum or torch.minimum
        return pack([torch.where(alive, fn(o, r_), o) for o, r_ in zip(_rows(old), rows, strict=True)])

    new = dict(
        int_e2=state.int_e2 + wa * e2,
        int_e2_late=state.int_e2_late + wa * w_late * e2,
        int_e_late=state.int_e_late + wa * w_late * e,
        int_u2=state.int_u2 + wa * u2,
        int_v2=state.int_v2 + wa * v2,
        barrier_x=state.barrier_x + wa * bx,
        barrier_xi=state.barrier_xi + wa * bxi,
        max_abs_e=torch.where(alive, torch.maximum(state.max_abs_e, e.abs()), state.max_abs_e),
        max_abs_u=torch.where(alive, torch.maximum(state.max_abs_u, u.abs()), state.max_abs_u),
        max_abs_v=torch.where(alive, torch.maximum(state.max_abs_v, v.abs()), state.max_abs_v),
        peak_x=running(state.peak_x, q_x, torch.maximum),
        peak_xi=running(state.peak_xi, q_xi, torch.maximum),
        min_margin_x=running(state.min_margin_x, [kc[i] - ax[i] for i in range(n)], torch.minimum),
        min_margin_xi=running(state.min_margin_xi, [kb[i] - axi[i] for i in range(n)], torch.minimum),
    )
    B = e.shape
    x_whole = _whole(state.x)
    rec = Record(x=x_whole, xi=torch.stack(laws.xi, 0), r=_whole(state.r), theta=_whole(state.theta),
                 w=torch.stack([xd.expand(B), *W], 0), v=v, u=u, eta=_whole(state.eta, e))

    failed = state.failed | bad_now
    status = _stop_reason(state.status, bad_now, state_ok, laws.barrier_ok)
    t_now = t.expand_as(state.t_failed)
    t_failed = torch.where(bad_now, t_now, state.t_failed)
    if final:
        violated = state.violated | hit
        t_violated = torch.where(hit & ~state.violated, t_now, state.t_violated)
        return state._replace(failed=failed, t_failed=t_failed, status=status, violated=violated,
                              t_violated=t_violated, **new), rec

    # Euler / Euler-Maruyama candidate, derivatives at s_k (SPEC §4 step 4).
    nr = sc.plant.r
    # The user's plant (eq. 1) sees x as (paths, n), one transposed view of the channels-first
    # carry per call, and runs in the carry's layout (plant.evaluate_channels_first): its
    # outputs come back channels first, (n, *B) and (n, r, *B), and its gradients stay in rows.
    # A (paths, n) buffer anywhere in the step (a plant's stack(dim=-1), or one view shared by
    # drift and diffusion, whose gradients add up in that layout) makes inductor's loops strided
    # and stops it vectorising them.
    f, h = evaluate_channels_first(sc.plant, t, x_whole.reshape(n, -1))
    f = f.reshape(n, *B).unbind(0)
    h = h.reshape(n, nr, *B)
    dW = eps * (dt**0.5)  # (M, r), shared over P
    x_c = []
    for i in range(n):
        noise = _sum([h[i, j] * dW[:, j] for j in range(nr)])
        chain = X[i + 1] if i < n - 1 else u
        x_c.append(X[i] + (chain + f[i]) * dt + noise)
    w_c, z2_c = [], []
    for j in range(n - 1):
        wj, zj = sc.command_filter.update(W[j], Z2[j], laws.alpha[j], laws.wdot[j + 1], zeta, zeta_m, dt)
        w_c.append(wj)
        z2_c.append(zj)
    r_c = [R[i] + dt * laws.r_dot[i] for i in range(n)]
    th_c = [TH[i] + dt * laws.theta_dot[i] for i in range(n)]
    eta_c = [h_ + dt * d_ for h_, d_ in zip(ETA, laws.eta_dot, strict=True)]
    cand_ok = _all_ok((*x_c, *w_c, *z2_c, *r_c, *th_c, *eta_c))
    alive_next = alive_now & cand_ok
    late_fail = alive_now & ~cand_ok
    t_failed = torch.where(late_fail, t_now + dt, t_failed)
    failed = failed | late_fail
    status = torch.where(late_fail, _NON_FINITE, status)
    t_hit = torch.where(late_fail & ~over, t_now + dt, t_now)
    hit = hit | late_fail
    violated = state.violated | hit
    t_violated = torch.where(hit & ~state.violated, t_hit, state.t_violated)

    log_surv = state.log_survival
    if cfg.brownian_bridge:
        # Probability that x_i crossed ±kc_i between t_k and t_{k+1} given both ends inside
        # (Gobet 2000; NUMERICS.md): p = exp(-2 d_k d_{k+1} / (σ_i² h)), σ_i² = Σ_j h_ij².
        with torch.no_grad():
            p_tot = torch.zeros_like(e)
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
            keep = alive_now & ~hit & ~state.violated
            log_surv = torch.where(keep, log_surv + torch.log1p(-p_tot), log_surv)
    new["log_survival"] = log_surv

    def carry(cand, old):
        return pack([torch.where(alive_next, cr, o) for cr, o in zip(cand, old, strict=True)])

    nxt = state._replace(
        x=carry(x_c, X), w=carry(w_c, W), z2=carry(z2_c, Z2), r=carry(r_c, R), theta=carry(th_c, TH),
        eta=carry(eta_c, ETA) if ETA else (_whole(state.eta, e) if stack else ()),
        failed=failed, t_failed=t_failed, status=status, violated=violated, t_violated=t_violated, **new,
    )
    return nxt, rec
