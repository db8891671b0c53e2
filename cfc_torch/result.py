"""The one result type of `simulate`, with the metrics of SPEC §6, and its vocabulary:
why a path stopped (`PathStatus`) and which code path ran (`EngineInfo`)."""

from __future__ import annotations

import enum
import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import torch

from .stats import clopper_pearson_upper

__all__ = ["Result", "Metrics", "PathStatus", "EngineKind", "EngineInfo"]


def _short(v: Any) -> str:
    """A value rounded for reading: 4 significant digits, lists element-wise, dicts as k=v."""
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_short(x)}" for k, x in v.items() if x) or "-"
    return str(v)


class Metrics(dict):
    """The SPEC §6 metrics of one candidate: a dict of full-precision numbers (``m["rms_e"]``,
    `to_dict`) that prints as a short table, one metric per line, 4 significant digits."""

    def to_dict(self) -> dict[str, Any]:
        """The numbers, as a plain dict."""
        return dict(self)

    def __str__(self) -> str:
        width = max(map(len, self), default=0)
        return "\n".join(f"{k:<{width}}  {_short(v)}" for k, v in self.items())

    def __repr__(self) -> str:
        return str(self)


class PathStatus(enum.IntEnum):
    """Why a path stopped: the integer codes of `Result.status` (like diffrax's RESULTS).

    A path that fails is frozen at its failure time (SPEC §4) and keeps the reason found
    first; at one index a state beyond the limit comes before a crossed barrier, and that
    before a non-finite v (a non-finite Euler candidate is found at the next index). Crossing
    a constraint |x_i| >= kc_i is not a failure: the path runs on and `Result.violated` flags
    it. Compare with the members: ``result.status == PathStatus.BARRIER_CROSSED``.
    """

    OK = 0  #: ran to t_final
    BARRIER_CROSSED = 1  #: some K_i = kb_i⁴ - ξ_i⁴ <= 0: ξ_i reached its barrier ±kb_i
    NON_FINITE = 2  #: v, or the next state (the Euler candidate), is NaN or inf
    STATE_LIMIT = 3  #: some state's magnitude exceeded simulate's ``state_limit``


class EngineKind(enum.Enum):
    """The code path that ran a simulation."""

    EAGER = "eager"  #: the step in plain PyTorch (autograd for gradients)
    COMPILED = "compiled"  #: the step fused by torch.compile, no gradient
    COMPILED_ADJOINT = "compiled + adjoint"  #: the fused step and its fused VJP (the fast gradient)


@dataclass(frozen=True, kw_only=True, eq=False)
class EngineInfo:
    """Which code path ran (`Result.engine`).

    Attributes:
        kind: the engine (EngineKind).
        fallback_reason: why the compiled engine asked for was not used (the compiler failed,
            CFC_TORCH_NO_COMPILE is set, gradients with recorded trajectories); None when the
            engine asked for ran.

    ``str(engine)`` is the kind, followed by the reason in parentheses when there is one, e.g.
    ``"compiled + adjoint"`` or ``"eager (compile failed: RuntimeError: ...)"``.
    """

    kind: EngineKind
    fallback_reason: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.kind, EngineKind):
            raise TypeError(f"EngineInfo.kind = {self.kind!r}; give an EngineKind (e.g. EngineKind.EAGER)")

    def __str__(self) -> str:
        return self.kind.value + (f" ({self.fallback_reason})" if self.fallback_reason else "")

    def __eq__(self, other: object) -> bool:
        if isinstance(other, str):
            _deprecated_text("==")
            return str(self) == other
        if isinstance(other, EngineInfo):
            return (self.kind, self.fallback_reason) == (other.kind, other.fallback_reason)
        return NotImplemented

    def __hash__(self) -> int:
        return hash((self.kind, self.fallback_reason))

    # Result.engine was a str: these keep text checks working for a deprecation period.
    def startswith(self, prefix: str | tuple[str, ...]) -> bool:
        _deprecated_text("startswith")
        return str(self).startswith(prefix)

    def __contains__(self, text: str) -> bool:
        _deprecated_text("in")
        return text in str(self)


def _deprecated_text(op: str) -> None:
    warnings.warn(f"Result.engine is an EngineInfo, not a str; `{op}` on it compares its text and is deprecated: "
                  "test engine.kind (cfc_torch.EngineKind) and engine.fallback_reason, or use str(engine)",
                  DeprecationWarning, stacklevel=3)


@dataclass(frozen=True, kw_only=True, eq=False)
class Result:
    """Outputs of one `simulate` call.

    Shapes: T' = recorded rows, [P] = the population dimension (absent when the gains have
    none), M = paths, n = states. Trajectories are None when ``record_every`` was None.

    ==============================  ================  =============================================
    field                           shape             meaning
    ==============================  ================  =============================================
    t                               (T',)             times of the recorded rows
    x, xi, r, theta                 (T', [P], M, n)   states x_i, ξ_i, compensation r_i, θ̂_i
    w                               (T', [P], M, n)   w[..., 0] = x_d, w[..., 1:] the filter outputs
    v, u                            (T', [P], M)      control before / after the dead zone (0 once
                                                      failed)
    status                          ([P], M) int64    PathStatus code: why the path stopped (0: ran
                                                      to t_final)
    failed                          ([P], M) bool     status != PathStatus.OK
    t_failed                        ([P], M)          time of failure (inf if none)
    violated                        ([P], M) bool     some |x_i| >= kc_i(t_k), or failed
    t_violated                      ([P], M)          first such time (inf if none)
    eta                             (T', [P], M, m)   the controller variant's state (m = 0 for the
                                                      paper's structure; cfc_torch.variants)
    int_e2, int_e2_late             ([P], M)          ∫ e² dt over [0, T] and over [T/2, T]
    int_e_late                      ([P], M)          ∫ e dt over [T/2, T] (see mean_e_late)
    int_u2, int_v2                  ([P], M)          ∫ u² dt, ∫ v² dt
    barrier_x                       ([P], M)          ∫ Σ_i relu(|x_i|/kc_i - q0)² dt
    barrier_xi                      ([P], M)          the same for |ξ_i|/kb_i
    max_abs_e, max_abs_u, max_abs_v ([P], M)          max over time of |e|, |u|, |v|
    peak_x, peak_xi                 ([P], M, n)       max over time of |x_i|/kc_i and |ξ_i|/kb_i
    min_margin_x, min_margin_xi     ([P], M, n)       min over time of kc_i - |x_i| and kb_i - |ξ_i|
    bridge_crossing                 ([P], M) or None  probability that a path not seen violating
                                                      crossed ±kc between grid points (Brownian
                                                      bridge; None unless asked for)
    t_final, dt, steps              float, int        the horizon
    barrier_onset                   float             q0 of barrier_x and barrier_xi
    warnings                        tuple[str]        messages about the scenario (e.g. infeasible
                                                      bounds), empty if none
    engine                          EngineInfo        which code path ran; str() gives it as text
    final_state                     internal          the loop carry at T (channels first,
                                                      (n, P, M)); for tests, not a stable interface
    ==============================  ================  =============================================

    Integrals and maxima run over the time a path is alive (a failed path's stop at its failure).
    Float outputs carry gradients to every gain tensor that requires grad; status and the flags
    carry none. A tuning cost must use the same q0 as ``barrier_onset`` (tuning.cost checks it).
    """

    t: torch.Tensor | None
    x: torch.Tensor | None
    xi: torch.Tensor | None
    r: torch.Tensor | None
    theta: torch.Tensor | None
    w: torch.Tensor | None
    v: torch.Tensor | None
    u: torch.Tensor | None
    status: torch.Tensor
    failed: torch.Tensor
    t_failed: torch.Tensor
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
    engine: EngineInfo = field(default_factory=lambda: EngineInfo(kind=EngineKind.EAGER))
    final_state: Any = field(default=None, repr=False)
    eta: torch.Tensor | None = None

    @property
    def late_duration(self) -> float:
        """Length of the late window [T/2, T] as integrated (index steps//2 .. steps-1)."""
        return (self.steps - self.steps // 2) * self.dt

    @property
    def mean_e_late(self) -> torch.Tensor:
        """Per path, the time mean of e over [T/2, T]: ∫ e dt / (T/2), shape ([P], M). The bias of
        the tracking error (differentiable)."""
        return self.int_e_late / self.late_duration

    @property
    def sd_e_late(self) -> torch.Tensor:
        """Per path, the standard deviation of e over time in [T/2, T]: sqrt(mean e² − (mean e)²),
        shape ([P], M); rms_e_late² = mean_e_late² + sd_e_late² path by path (differentiable)."""
        Tl = self.late_duration
        var = self.int_e2_late / Tl - self.mean_e_late**2
        return torch.sqrt(torch.clamp(var, min=torch.finfo(var.dtype).tiny))

    @property
    def population(self) -> int | None:
        """P, the number of gain candidates, or None when the gains had no population dimension."""
        return self.failed.shape[0] if self.failed.dim() == 2 else None

    def metrics(self, confidence: float = 0.95) -> Metrics:
        """SPEC §6 metrics of a one-candidate result (see `metrics_per_candidate`): a `Metrics`,
        a dict that prints as a short rounded table; ``.to_dict()`` gives the plain numbers.

        A result with a population gives the list of `metrics_per_candidate` and a
        DeprecationWarning: use `metrics_per_candidate()`, whose type does not depend on P.
        """
        if self.population is not None:
            warnings.warn(f"Result.metrics() on a population of {self.population} candidates returns a list; this is "
                          "deprecated: call metrics_per_candidate(), one dict per candidate whatever P",
                          DeprecationWarning, stacklevel=2)
            return self.metrics_per_candidate(confidence)
        return self.metrics_per_candidate(confidence)[0]

    def metrics_per_candidate(self, confidence: float = 0.95) -> list[Metrics]:
        """SPEC §6 metrics over the paths, one dict per candidate (one entry without a population).

        Keys: paths; tracked_paths (paths that did not fail); rms_e = sqrt(mean ∫e² dt / T),
        rms_e_late over [T/2, T], rms_u, rms_v likewise, each a mean over the tracked paths (a
        failed path's integrals stop at its failure, which would flatter it; NaN when every path
        failed); mean_e_late, the mean of e over [T/2, T] and the tracked paths (the bias), and
        sd_e_late = sqrt(rms_e_late² − mean_e_late²), the spread about it (over paths and time); max_abs_e, max_abs_u, max_abs_v (max over paths); violations, violation_fraction
        and violation_upper (its one-sided Clopper-Pearson bound at ``confidence``);
        failed_fraction; stopped ({PathStatus name: paths}, the failed ones by reason); peak_x,
        peak_xi (n floats, max over paths); with the Brownian bridge, bridge_expected_extra = Σ
        crossing probabilities of the paths not seen violating (violations missed between grid
        points, expected).
        """
        with torch.no_grad():
            if self.population is None:
                return [self._metrics_of(None, confidence)]
            return [self._metrics_of(p, confidence) for p in range(self.population)]

    def _metrics_of(self, p: int | None, confidence: float) -> Metrics:
        def sel(t: torch.Tensor) -> torch.Tensor:
            return t if p is None else t[p]

        failed, viol = sel(self.failed), sel(self.violated)
        ok = ~failed

        def rms(t: torch.Tensor, duration: float) -> float:
            return math.sqrt(float(sel(t)[ok].mean()) / duration) if bool(ok.any()) else math.nan

        T = self.steps * self.dt
        k, m = int(viol.sum()), viol.numel()
        status = sel(self.status)
        rms_late = rms(self.int_e2_late, self.late_duration)
        mean_late = float(sel(self.int_e_late)[ok].mean()) / self.late_duration if bool(ok.any()) else math.nan
        out = {
            "paths": m,
            "tracked_paths": int(ok.sum()),
            "rms_e": rms(self.int_e2, T),
            "rms_e_late": rms_late,
            "mean_e_late": mean_late,
            "sd_e_late": math.sqrt(max(rms_late**2 - mean_late**2, 0.0)) if bool(ok.any()) else math.nan,
            "max_abs_e": float(sel(self.max_abs_e).max()),
            "violations": k,
            "violation_fraction": k / m,
            "violation_upper": clopper_pearson_upper(k, m, confidence),
            "failed_fraction": float(failed.float().mean()),
            "stopped": {s.name: int((status == s).sum()) for s in PathStatus if s is not PathStatus.OK},
            "rms_u": rms(self.int_u2, T),
            "max_abs_u": float(sel(self.max_abs_u).max()),
            "rms_v": rms(self.int_v2, T),
            "max_abs_v": float(sel(self.max_abs_v).max()),
            "peak_x": sel(self.peak_x).max(dim=0).values.tolist(),
            "peak_xi": sel(self.peak_xi).max(dim=0).values.tolist(),
        }
        if self.bridge_crossing is not None:
            bc = sel(self.bridge_crossing)
            out["bridge_expected_extra"] = float(torch.where(viol, torch.zeros_like(bc), bc).sum())
        return Metrics(out)
