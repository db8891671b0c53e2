"""The tuning cost: tracking, safety margins to kc_i(t) and kb_i(t), control effort.

Per path (T the horizon, T_l = the late half [T/2, T], q = |x_i|/kc_i or |ξ_i|/kb_i):

    J = (1 - failed) · [ w_late ∫_{T/2}^T e² dt / T_l + w_track ∫_0^T e² dt / T + w_effort ∫_0^T u² dt / T ]
      + w_barrier · (barrier_x + barrier_xi) / (T (1 - q0)²)          smooth time-integrated margin term
      + w_peak · Σ_i [ b(peak_x_i) + b(peak_xi_i) ],  b(q) = (relu(q - q0) / (1 - q0))²
      + w_fail · failed · (1 + (T - t_failed) / T)  +  w_violation · violated

and the cost is its mean over paths (Monte Carlo). barrier_x = ∫ Σ_i relu(|x_i|/kc_i - q0)² dt
and the peaks are `cfc_torch.simulate`'s per-path summaries (simulate must run with
barrier_onset = q0; `CostWeights.barrier_onset` is passed there by the tuner).

Why this shape:
- b is zero while a path stays below the fraction q0 of its bound, grows smoothly (C¹) as the
  path nears the bound, reaches 1 at the bound and keeps growing (quadratically, finitely)
  beyond it, so a violating path still has a gradient pointing back inside.
- The peak term acts on the worst instant of each path (violations are max-over-time events
  that a time integral barely sees); the integral term adds a smoother, denser signal.
- A failed path (barrier K_i <= 0 crossed, or non-finite state) is frozen by simulate. Its
  tracking integrals stop early, which would reward failing early, so they are dropped; it
  pays w_fail (more the earlier it failed) and keeps the gradient of its margin terms:
  peak_xi >= 1 at the failure step with a gradient, so b(peak_xi) >= 1 pulls it back.
  Everything stays finite: the simulator's summaries are finite and frozen after failure.
- w_violation · violated and the failure penalty have no gradient (they are counts); they make
  the reported cost honest about paths that broke their bounds.

Defaults (`CostWeights()`): w_late = 1, w_track = 0.25, w_effort = 1e-6, w_barrier = 1,
w_peak = 1, w_fail = 10, w_violation = 1, q0 = 0.8. Scale: at the paper's gains on example 1
the tracking terms are ~1e-2 (rms_e_late ≈ 0.11) and rms u is ~40, so w_effort = 1e-6 makes
effort a tie-breaker (~2e-3); one path at its bound costs ~1 per channel, a hundred times the
tracking cost, so the optimum keeps nearly every path's peak below q0: q0 is the safety margin
the verification (thousands of paths, tails the minibatch cannot see) relies on.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from cfc_torch import Result

__all__ = ["PART_NAMES", "CostValue", "CostWeights", "augmented_lagrangian", "cost", "performance", "worst_ratio",
           "worst_ratio_cvar"]

PART_NAMES = ("tracking_late", "tracking", "effort", "barrier", "peak", "failure", "violation")


@dataclass(frozen=True, kw_only=True)
class CostWeights:
    """Weights of the cost parts (see the module docstring for the formula and the defaults)."""

    tracking_late: float = 1.0
    tracking: float = 0.25
    effort: float = 1e-6
    barrier: float = 1.0
    peak: float = 1.0
    failure: float = 10.0
    violation: float = 1.0
    barrier_onset: float = 0.8

    def __post_init__(self) -> None:
        for name, val in asdict(self).items():
            if not (isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val) and val >= 0):
                raise ValueError(f"CostWeights.{name} = {val!r}; give a finite number >= 0")
        if not (0.0 <= self.barrier_onset < 1.0):
            raise ValueError(
                f"CostWeights.barrier_onset = {self.barrier_onset!r}; give q0 in [0, 1): the margin term starts "
                "at q0 times the bound"
            )

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class CostValue:
    """A cost and its parts.

    Attributes:
        total: the cost, a tensor of shape () or (P,) (mean over paths), differentiable.
        parts: weighted parts (same shape as total), summing to total; keys PART_NAMES.
        violation_fraction, failed_fraction: shape () or (P,), no gradient.
    """

    total: torch.Tensor
    parts: dict[str, torch.Tensor]
    violation_fraction: torch.Tensor
    failed_fraction: torch.Tensor

    def summary(self) -> dict[str, float]:
        """Plain floats for logs (only for a cost without population)."""
        out = {"cost": float(self.total.detach())}
        out.update({k: float(v.detach()) for k, v in self.parts.items()})
        out["violation_fraction"] = float(self.violation_fraction)
        out["failed_fraction"] = float(self.failed_fraction)
        return out


def _b(q: torch.Tensor, q0: float) -> torch.Tensor:
    return (torch.relu(q - q0) / (1.0 - q0)) ** 2


def cost(result: Result, weights: CostWeights = CostWeights()) -> CostValue:
    """The tuning cost of a simulation (record_every may be None), mean over paths.

    Args:
        result: from `cfc_torch.simulate(..., barrier_onset=weights.barrier_onset)`; per-path
            summaries of shape ([P], M).
        weights: the weights.

    Returns:
        CostValue with total of shape () or (P,). Always finite: the simulator's summaries are
        finite and frozen after a failure; a non-finite per-path cost (which would mean a bug
        upstream) is replaced by the failure penalty so it cannot spread through the mean.
    """
    w = weights
    if result.barrier_onset != w.barrier_onset:
        raise ValueError(
            f"the result's barrier integrals start at q0 = {result.barrier_onset:g} but CostWeights.barrier_onset = "
            f"{w.barrier_onset:g}; simulate with barrier_onset=weights.barrier_onset"
        )
    T = result.steps * result.dt
    Tl = result.late_duration
    f64 = torch.float64
    failed = result.failed.to(f64)
    alive = 1.0 - failed
    q0 = w.barrier_onset
    per = {
        "tracking_late": w.tracking_late * alive * result.int_e2_late.to(f64) / Tl,
        "tracking": w.tracking * alive * result.int_e2.to(f64) / T,
        "effort": w.effort * alive * result.int_u2.to(f64) / T,
        "barrier": w.barrier * (result.barrier_x + result.barrier_xi).to(f64) / (T * (1.0 - q0) ** 2),
        "peak": w.peak * (_b(result.peak_x.to(f64), q0) + _b(result.peak_xi.to(f64), q0)).sum(-1),
        "failure": w.failure * failed * (1.0 + (T - torch.clamp(result.t_failed.to(f64), 0.0, T)) / T),
        "violation": w.violation * result.violated.to(f64),
    }
    fail_pen = w.failure * 2.0 + w.violation
    parts = {}
    for k, v in per.items():
        # Defence in depth only: simulate's summaries are finite by construction.
        parts[k] = torch.where(torch.isfinite(v), v, torch.full_like(v, fail_pen if k == "failure" else 0.0)).mean(-1)
    total = sum(parts.values())
    return CostValue(
        total=total,
        parts=parts,
        violation_fraction=result.violated.to(f64).mean(-1).detach(),
        failed_fraction=failed.mean(-1).detach(),
    )


def performance(result: Result, weights: CostWeights = CostWeights()) -> torch.Tensor:
    """The performance part of the cost (tracking + effort, no safety terms): shape () or (P,).

    Used to rank candidates that passed a violation check ("best verified cost"): safety is
    then decided by the count of violating paths, not by a penalty. Failed paths count with
    their (frozen) integrals; a candidate with failures does not pass the check anyway.
    """
    w = weights
    T = result.steps * result.dt
    Tl = result.late_duration
    f64 = torch.float64
    with torch.no_grad():
        per = (w.tracking_late * result.int_e2_late.to(f64) / Tl + w.tracking * result.int_e2.to(f64) / T
               + w.effort * result.int_u2.to(f64) / T)
        return per.mean(-1)


def worst_ratio(result: Result) -> torch.Tensor:
    """ρ per path: max over channels and time of |x_i|/kc_i and |ξ_i|/kb_i, shape ([P], M), float64.

    ρ >= 1 where a path violated or crossed a barrier; differentiable (through the peaks).
    """
    return torch.maximum(result.peak_x.amax(-1), result.peak_xi.amax(-1)).to(torch.float64)


def worst_ratio_cvar(result: Result, beta: float) -> torch.Tensor:
    """CVaR_β of ρ: the mean of the worst ceil((1 − β) M) paths' worst ratios, shape () or (P,).

    The empirical conditional value at risk (Rockafellar & Uryasev 2000): convex in the per-path
    values, with a gradient through every path of the tail. CVaR_β(ρ) <= 1 implies that at most
    a share 1 − β of the paths violate (the chance constraint's conservative convex bound).
    """
    if not (0.0 < beta < 1.0):
        raise ValueError(f"beta = {beta!r}; give a CVaR level in (0, 1), e.g. 0.9")
    rho = worst_ratio(result)
    m = rho.shape[-1]
    k = max(1, math.ceil((1.0 - beta) * m))
    return torch.topk(rho, k, dim=-1).values.mean(-1)


def augmented_lagrangian(g: torch.Tensor, multiplier: float, penalty: float) -> torch.Tensor:
    """ψ(g; λ, μ) = (max(0, λ + μ g)² − λ²) / (2μ) for the constraint g <= 0.

    The standard augmented Lagrangian term of an inequality constraint (Bertsekas 1982; Nocedal &
    Wright §17.4): its gradient is max(0, λ + μ g) ∇g, the multiplier estimate times ∇g; the
    outer update is λ <- max(0, λ + μ g).
    """
    return (torch.relu(multiplier + penalty * g) ** 2 - multiplier**2) / (2.0 * penalty)
