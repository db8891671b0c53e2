"""One step of the reference scheme (SPEC §4), batched over (P, paths).

Pure function of tensors: the same code runs eagerly, under torch.compile, and inside
torch.utils.checkpoint segments. Failure handling (SPEC §4, NUMERICS.md):
- a path fails at t_k when some K_i <= 0, a state is non-finite or beyond ``state_limit``,
  or v is non-finite; it fails at t_{k+1} when its Euler candidate is non-finite;
- a failed path is frozen (its state is carried by torch.where, whose unselected branch
  was computed from sanitised inputs, so no NaN or inf gradient leaks), its v = u = 0 from
  then on and it stops accumulating integrals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from .laws import control_laws
from .scenario import Scenario

__all__ = ["LoopState", "StepConfig", "step", "SIG_COLUMNS"]


def SIG_COLUMNS(n: int) -> dict[str, slice]:
    """Layout of the per-step signal row: t, x_d, ẋ_d, kb (n), k̇b (n), kc (n), w_int, w_late."""
    cols, at = {}, 0
    for name, width in (("t", 1), ("xd", 1), ("xd_dot", 1), ("kb", n), ("kb_dot", n), ("kc", n),
                        ("w_int", 1), ("w_late", 1)):
        cols[name] = slice(at, at + width)
        at += width
    return cols


class LoopState(NamedTuple):
    """The loop carry. B = (P, paths); channels first, so paths are the innermost axis.

    Dynamics: x (n, *B), w (n-1, *B), z2 (n-1, *B), r (n, *B), theta (n, *B).
    Status: failed, violated (*B,) bool; t_failed, t_violated (*B,) (inf when none).
    Running summaries (*B,): int_e2, int_e2_late, int_u2, int_v2, barrier_x, barrier_xi,
    max_abs_e, max_abs_u, max_abs_v, log_survival (Brownian bridge); (n, *B): peak_x (max |x|/kc),
    peak_xi (max |ξ|/kb), min_margin_x (min kc - |x|), min_margin_xi (min kb - |ξ|).
    """

    x: torch.Tensor
    w: torch.Tensor
    z2: torch.Tensor
    r: torch.Tensor
    theta: torch.Tensor
    failed: torch.Tensor
    t_failed: torch.Tensor
    violated: torch.Tensor
    t_violated: torch.Tensor
    int_e2: torch.Tensor
    int_e2_late: torch.Tensor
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


@dataclass(frozen=True, eq=False)
class StepConfig:
    """Static data of a run (not differentiated)."""

    scenario: Scenario
    dt: float
    barrier_onset: float
    state_limit: float
    brownian_bridge: bool


def _all_finite(*ts: torch.Tensor, limit: float | None = None) -> torch.Tensor:
    ok = None
    for t in ts:
        good = torch.isfinite(t) if limit is None else (t.abs() <= limit)  # NaN fails both
        good = good.all(dim=0)
        ok = good if ok is None else ok & good
    return ok


def step(state: LoopState, sig: torch.Tensor, eps: torch.Tensor | None, gains: tuple[torch.Tensor, ...],
         cfg: StepConfig, final: bool = False) -> tuple[LoopState, Record]:
    """Advance from index k to k+1 (or, with final=True, only evaluate index k).

    Args:
        state: the carry at t_k (channels first).
        sig: signal row at t_k, shape (cols,) (see SIG_COLUMNS).
        eps: standard normal noise ε_k, shape (paths, r); ΔW_k = sqrt(dt) ε_k, shared over P.
            Unused (may be None) when final=True.
        gains: (c, a, gamma, sigma) shaped (n, P, 1), then (zeta, zeta_m) shaped (P, 1).
    """
    sc = cfg.scenario
    n = sc.n
    col = SIG_COLUMNS(n)
    t = sig[col["t"]][0]
    xd, xd_dot = sig[col["xd"]][0], sig[col["xd_dot"]][0]
    kb, kb_dot, kc = (sig[col[k]].reshape(n, 1, 1) for k in ("kb", "kb_dot", "kc"))
    w_int, w_late = sig[col["w_int"]][0], sig[col["w_late"]][0]
    x, w, z2, r, th = state.x, state.w, state.z2, state.r, state.theta

    laws = control_laws(x, w, z2, r, th, xd, xd_dot, kb, kb_dot, gains, sc.command_filter, sc.fuzzy, sc.options)
    alive = ~state.failed
    state_ok = _all_finite(x, w, z2, r, th, limit=cfg.state_limit)
    v_finite = torch.isfinite(laws.v)
    ok_now = laws.barrier_ok & v_finite & state_ok
    bad_now = alive & ~ok_now
    alive_now = alive & ok_now
    zero = torch.zeros_like(laws.v)
    v = torch.where(alive_now, torch.where(v_finite, laws.v, zero), zero)
    u = sc.dead_zone(v)
    e = x[0] - xd

    # Constraint check at t_k (SPEC §6): |x_i| >= kc_i, or a failure at this index.
    ax = x.abs()
    axi = laws.xi.abs()
    q_x = ax / kc
    q_xi = axi / kb
    over = (q_x >= 1.0).any(dim=0)
    hit = over | bad_now

    # Running summaries: integrals over paths alive at t_k, maxima over paths not failed before t_k.
    dt = cfg.dt
    wa = alive_now.to(x.dtype) * (w_int * dt)
    e2, u2, v2 = e * e, u * u, v * v
    onset = cfg.barrier_onset
    bx = (torch.relu(q_x - onset) ** 2).sum(0)
    bxi = (torch.relu(q_xi - onset) ** 2).sum(0)
    new = dict(
        int_e2=state.int_e2 + wa * e2,
        int_e2_late=state.int_e2_late + wa * w_late * e2,
        int_u2=state.int_u2 + wa * u2,
        int_v2=state.int_v2 + wa * v2,
        barrier_x=state.barrier_x + wa * bx,
        barrier_xi=state.barrier_xi + wa * bxi,
        max_abs_e=torch.where(alive, torch.maximum(state.max_abs_e, e.abs()), state.max_abs_e),
        max_abs_u=torch.where(alive, torch.maximum(state.max_abs_u, u.abs()), state.max_abs_u),
        max_abs_v=torch.where(alive, torch.maximum(state.max_abs_v, v.abs()), state.max_abs_v),
        peak_x=torch.where(alive, torch.maximum(state.peak_x, q_x), state.peak_x),
        peak_xi=torch.where(alive, torch.maximum(state.peak_xi, q_xi), state.peak_xi),
        min_margin_x=torch.where(alive, torch.minimum(state.min_margin_x, kc - ax), state.min_margin_x),
        min_margin_xi=torch.where(alive, torch.minimum(state.min_margin_xi, kb - axi), state.min_margin_xi),
    )
    w_full = torch.cat([xd.expand(1, *x.shape[1:]), w], dim=0)
    rec = Record(x=x, xi=laws.xi, r=r, theta=th, w=w_full, v=v, u=u)

    failed = state.failed | bad_now
    t_now = t.expand_as(state.t_failed)
    t_failed = torch.where(bad_now, t_now, state.t_failed)
    if final:
        violated = state.violated | hit
        t_violated = torch.where(hit & ~state.violated, t_now, state.t_violated)
        return state._replace(failed=failed, t_failed=t_failed, violated=violated, t_violated=t_violated,
                              **new), rec

    # Euler / Euler-Maruyama candidate, derivatives at s_k (SPEC §4 step 4).
    zeta, zeta_m = gains[4], gains[5]
    B = x.shape[1:]
    x_rows = x.reshape(n, -1).t()  # (paths, n) view for the user's plant (eq. 1)
    f = sc.plant.drift(t, x_rows).t().reshape(n, *B)
    h = sc.plant.diffusion(t, x_rows)  # (P*M, n, r)
    dW = eps * (dt**0.5)  # (M, r)
    M = dW.shape[0]
    noise = (h.reshape(-1, M, n, sc.plant.r) * dW[None, :, None, :]).sum(-1)  # (P, M, n)
    noise = noise.permute(2, 0, 1)
    chain = torch.cat([x[1:], u[None]], dim=0)
    x_c = x + (chain + f) * dt + noise
    w_c, z2_c = sc.command_filter.update(w, z2, laws.alpha[:-1], laws.wdot[1:], zeta, zeta_m, dt)
    r_c = r + dt * laws.r_dot
    th_c = th + dt * laws.theta_dot
    cand_ok = _all_finite(x_c, w_c, z2_c, r_c, th_c)
    alive_next = alive_now & cand_ok
    late_fail = alive_now & ~cand_ok
    t_failed = torch.where(late_fail, t_now + dt, t_failed)
    failed = failed | late_fail
    t_hit = torch.where(late_fail & ~over, t_now + dt, t_now)
    hit = hit | late_fail
    violated = state.violated | hit
    t_violated = torch.where(hit & ~state.violated, t_hit, state.t_violated)

    log_surv = state.log_survival
    if cfg.brownian_bridge:
        # Probability that x_i crossed ±kc_i between t_k and t_{k+1} given both ends inside
        # (Gobet 2000; NUMERICS.md): p = exp(-2 d_k d_{k+1} / (σ_i² h)), σ_i² = Σ_j h_ij².
        with torch.no_grad():
            var = ((h * h).sum(-1) * dt).reshape(-1, M, n).permute(2, 0, 1)  # (n, P, M)
            var_s = torch.where(var > 0, var, torch.ones_like(var))
            x0d, x1d = x.detach(), x_c.detach()
            p_tot = torch.zeros_like(e)
            for sgn in (1.0, -1.0):
                d0 = kc - sgn * x0d
                d1 = kc - sgn * x1d
                inside = (d0 > 0) & (d1 > 0) & (var > 0)
                arg = torch.where(inside, -2.0 * d0 * d1 / var_s, torch.full_like(d0, -torch.inf))
                p_tot = p_tot + torch.exp(arg).sum(0)
            p_tot = torch.clamp(p_tot, max=1.0 - 1e-12)
            keep = alive_now & ~hit & ~state.violated
            log_surv = torch.where(keep, log_surv + torch.log1p(-p_tot), log_surv)
    new["log_survival"] = log_surv

    nxt = state._replace(
        x=torch.where(alive_next, x_c, x), w=torch.where(alive_next, w_c, w),
        z2=torch.where(alive_next, z2_c, z2), r=torch.where(alive_next, r_c, r),
        theta=torch.where(alive_next, th_c, th),
        failed=failed, t_failed=t_failed, violated=violated, t_violated=t_violated, **new,
    )
    return nxt, rec
