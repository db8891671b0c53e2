"""The one result type of `simulate`, with the metrics of SPEC §6."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from .stats import clopper_pearson_upper

__all__ = ["Result"]


@dataclass(frozen=True, kw_only=True, eq=False)
class Result:
    """Outputs of one `simulate` call.

    Shapes use T' = recorded rows, [P] = the population dimension (absent when the gains have
    none) and M = paths. Trajectories are None when ``record_every`` was None.

    Attributes:
        t: (T',) times of the recorded rows.
        x, xi, r, theta, w: (T', [P], M, n); w[..., 0] is x_d, w[..., 1:] the filter outputs.
        v, u: (T', [P], M) control before / after the dead zone (0 on failed paths).
        failed: ([P], M) bool, the path crossed its barrier (K_i <= 0) or became non-finite.
        t_failed: ([P], M) time of failure (inf if none).
        violated: ([P], M) bool, some |x_i| >= kc_i(t_k), or failed.
        t_violated: ([P], M) first such time (inf if none).
        int_e2, int_e2_late, int_u2, int_v2: ([P], M) ∫ e² dt over [0, T] and [T/2, T], ∫ u², ∫ v².
        barrier_x, barrier_xi: ([P], M) ∫ Σ_i relu(|x_i|/kc_i - q0)² dt and the same for |ξ_i|/kb_i.
        max_abs_e, max_abs_u, max_abs_v: ([P], M).
        peak_x, peak_xi: ([P], M, n) max over time of |x_i|/kc_i and |ξ_i|/kb_i.
        min_margin_x, min_margin_xi: ([P], M, n) min over time of kc_i - |x_i| and kb_i - |ξ_i|.
        bridge_crossing: ([P], M) probability that a path not seen violating crossed ±kc between
            grid points (Brownian bridge), or None if not computed.
        t_final, dt, steps: the horizon.
        barrier_onset: q0 of barrier_x and barrier_xi (simulate's argument); a tuning cost must use
            the same q0 (tuning.cost checks it).
        warnings: messages about the scenario (e.g. infeasible bounds), empty if none.
        engine: which code path ran ("eager", "compiled", "compiled + adjoint", or
            "eager (...)" saying why the compiled path was not used).
        final_state: the loop carry at T (internal layout: channels first, (n, P, M)); for
            inspection and tests, not a stable interface.
    """

    t: torch.Tensor | None
    x: torch.Tensor | None
    xi: torch.Tensor | None
    r: torch.Tensor | None
    theta: torch.Tensor | None
    w: torch.Tensor | None
    v: torch.Tensor | None
    u: torch.Tensor | None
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
    peak_x: torch.Tensor
    peak_xi: torch.Tensor
    min_margin_x: torch.Tensor
    min_margin_xi: torch.Tensor
    bridge_crossing: torch.Tensor | None
    t_final: float
    dt: float
    steps: int
    barrier_onset: float = 0.8
    warnings: tuple[str, ...] = ()
    engine: str = "eager"
    final_state: Any = field(default=None, repr=False)

    @property
    def late_duration(self) -> float:
        """Length of the late window [T/2, T] as integrated (index steps//2 .. steps-1)."""
        return (self.steps - self.steps // 2) * self.dt

    def metrics(self, confidence: float = 0.95) -> dict[str, Any]:
        """SPEC §6 metrics, averaged over paths (lists over candidates when there is a population).

        rms_e = sqrt(mean_paths ∫e²/T); rms_e_late over [T/2, T]; rms_u, rms_v likewise. These
        means are over the paths that did not fail (a failed path's integrals stop at its failure
        time, which would flatter it); they are NaN when every path failed, and
        ``tracked_paths`` says how many entered. max_abs_e = max over paths;
        violation_fraction with its one-sided Clopper-Pearson upper bound; rms/max of u and v;
        failed_fraction; bridge_expected_extra = Σ bridge crossing probabilities of paths not
        seen violating (an estimate of violations missed between grid points).
        """
        with torch.no_grad():
            pop = self.violated.dim() == 2
            def per(fn):
                if pop:
                    return [fn(i) for i in range(self.violated.shape[0])]
                return fn(None)
            def sel(t, i):
                return t if i is None else t[i]
            T, Tl = self.steps * self.dt, self.late_duration

            def rms(t, i, duration):
                ok = ~sel(self.failed, i)
                return math.sqrt(float(sel(t, i)[ok].mean()) / duration) if bool(ok.any()) else math.nan

            def one(i):
                viol = sel(self.violated, i)
                k, m = int(viol.sum()), viol.numel()
                out = {
                    "paths": m,
                    "tracked_paths": int((~sel(self.failed, i)).sum()),
                    "rms_e": rms(self.int_e2, i, T),
                    "rms_e_late": rms(self.int_e2_late, i, Tl),
                    "max_abs_e": float(sel(self.max_abs_e, i).max()),
                    "violations": k,
                    "violation_fraction": k / m,
                    "violation_upper": clopper_pearson_upper(k, m, confidence),
                    "failed_fraction": float(sel(self.failed, i).float().mean()),
                    "rms_u": rms(self.int_u2, i, T),
                    "max_abs_u": float(sel(self.max_abs_u, i).max()),
                    "rms_v": rms(self.int_v2, i, T),
                    "max_abs_v": float(sel(self.max_abs_v, i).max()),
                    "peak_x": sel(self.peak_x, i).max(dim=0).values.tolist(),
                    "peak_xi": sel(self.peak_xi, i).max(dim=0).values.tolist(),
                }
                if self.bridge_crossing is not None:
                    bc = sel(self.bridge_crossing, i)
                    out["bridge_expected_extra"] = float(torch.where(viol, torch.zeros_like(bc), bc).sum())
                return out
            return per(one)
