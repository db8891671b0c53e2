"""Sensitivities of the closed loop to every design parameter, with confidence intervals.

For each design parameter p (c_i, a_i, γ_i, σ_i, ζ, ζ_m when the gains fix it, the barrier
bounds' scales kb_i, and a controller variant's k_I, Γ_i, ℓ_i when the gains carry them) and
each metric, over the paths that did not fail (as `cfc_torch.Result.metrics`) but for risk,

    rms_e_late  = sqrt(mean_m ∫_{T/2}^T e_m² dt / (T/2))
    mean_e_late = mean_m ∫_{T/2}^T e_m dt / (T/2)                     (the bias of the tracking error)
    sd_e_late   = sqrt(rms_e_late² − mean_e_late²)                    (its spread about the bias)
    rms_u       = sqrt(mean_m ∫_0^T u_m² dt / T)
    risk        = mean_m τ softplus((W_m - 1)/τ),   W_m = max_i max(peak |x_i|/kc_i, peak |ξ_i|/kb_i)

the report gives d metric / d log p, i.e. the change of the metric per relative change of p
(a 1 % larger p moves the metric by about 0.01 times the value). `risk` is a soft hinge on
the worst constraint ratio of a path: about the mean excess W - 1 over the bound where paths
violate, and τ·exp((W - 1)/τ) (small but smooth, with a non-zero gradient) where they keep
clear of it; W >= 1 is a violation, τ = 0.1 by default.

Two estimates, both on common random numbers (every evaluation of a group sees the same noise):
- pathwise gradients: autodiff through `cfc_torch.simulate` (with compile=True the fused
  adjoint) of the four pooled sums the metrics are made of (∫e², ∫e, ∫u², the hinge), one
  candidate per sum in one population; the metrics' gradients follow by the chain rule;
- central differences (m(p e^h) - m(p e^-h)) / 2h in log p, all 2k shifted candidates in one
  population on the same noise.
Autodiff treats the command filter's sign() switches as constants and misses how the switching
instants move, so it is biased for ζ and ζ_m: for those two the central difference is the
reported estimate (``estimate_from`` says which one each row uses); for the others autodiff
is, and the central difference is the cross-check.

Confidence intervals: the paths run in G groups, group g on its own held-out noise seed
`seed_for(seed, "verify", g)` (never the tuner's noise: on the noise gains were tuned on, their
gradient is biased towards 0). The estimate pools the groups (the metrics are smooth functions
of means over paths); its 95 % interval is a leave-one-group-out jackknife with a Student t
quantile on G - 1 degrees of freedom.

    cfc-sensitivity examples/results/paper_gains_example_1.json --preset paper-example-1 \\
        --paths 512 --horizon 30 --json runs/sens.json --plot runs/sens.png
"""

from __future__ import annotations

import functools
import math
import textwrap
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

import cfc_torch
from cfc_torch import Gains, Scenario, ScenarioWarning

from .params import barrier_base
from .seeds import seed_for

__all__ = [
    "METRICS",
    "MetricSensitivity",
    "MetricValue",
    "ParameterSensitivity",
    "SensitivityError",
    "SensitivityReport",
    "SensitivitySettings",
    "barrier_base",
    "check_inputs",
    "format_table",
    "jackknife",
    "parameters",
    "sensitivity",
    "student_t_quantile",
]

METRICS = ("rms_e_late", "mean_e_late", "sd_e_late", "rms_u", "risk")
#: Gains whose autodiff gradient is biased (the filter's sign() switching): the central
#: difference is their estimate.
SWITCHING = ("zeta", "zeta_m")
#: Design parameters in the tuner's order (tuning.params.GAIN_NAMES); those present are listed.
_FIELDS = ("c", "a", "gamma", "sigma", "zeta", "zeta_m", "kb", "k_I", "Gamma", "ell")
_PER_CHANNEL = ("c", "a", "gamma", "sigma", "kb", "Gamma", "ell")


class SensitivityError(ValueError):
    """Bad sensitivity settings or gains (names the field, the value and the fix)."""


@dataclass(frozen=True, kw_only=True)
class SensitivitySettings:
    """How to estimate the sensitivities.

    Attributes:
        paths: paths in all (>= 2), split into `groups` groups (sizes differ by at most one).
        groups: G >= 2 groups with their own noise seeds, for the jackknife interval (None:
            min(8, paths)).
        t_final, dt: horizon and step (None: the scenario's).
        fd_step: h of the central differences, in log p (0.05: ±5 %).
        risk_tau: τ of the risk measure's soft hinge (in units of the constraint ratio).
        confidence: of the intervals.
        seed: run seed; group g uses seed_for(seed, "verify", g).
        compile: simulate's fused path (compile=True; the fast adjoint for gradients).
    """

    paths: int = 256
    groups: int | None = None
    t_final: float | None = None
    dt: float | None = None
    fd_step: float = 0.05
    risk_tau: float = 0.1
    confidence: float = 0.95
    seed: int = 0
    compile: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.paths, int) and not isinstance(self.paths, bool) and self.paths >= 2):
            raise SensitivityError(f"paths = {self.paths!r}; give an int >= 2 (the interval needs two groups)")
        g = self.groups
        if g is not None and not (isinstance(g, int) and not isinstance(g, bool) and 2 <= g <= self.paths):
            raise SensitivityError(f"groups = {g!r}; give an int with 2 <= groups <= paths = {self.paths}")
        if not (isinstance(self.fd_step, (int, float)) and 0.0 < self.fd_step <= 0.5):
            raise SensitivityError(f"fd_step = {self.fd_step!r}; give a step in log p in (0, 0.5], e.g. 0.05")
        if not (isinstance(self.risk_tau, (int, float)) and math.isfinite(self.risk_tau) and self.risk_tau > 0):
            raise SensitivityError(f"risk_tau = {self.risk_tau!r}; give a width > 0, e.g. 0.1")
        if not (0.0 < self.confidence < 1.0):
            raise SensitivityError(f"confidence = {self.confidence!r}; give a level in (0, 1), e.g. 0.95")
        for name in ("t_final", "dt"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SensitivityError(f"{name} = {v!r}; give a finite number of seconds > 0, or None")

    @property
    def n_groups(self) -> int:
        return min(8, self.paths) if self.groups is None else self.groups

    def group_sizes(self) -> list[int]:
        G = self.n_groups
        return [self.paths // G + (1 if g < self.paths % G else 0) for g in range(G)]


# ---------------------------------------------------------------------------- statistics
def _t_cdf(t: float, nu: int) -> float:
    """Student t CDF by Simpson's rule on the density over [0, |t|] (smooth; 4,000 panels)."""
    if t == 0.0:
        return 0.5
    a = abs(t)
    lc = math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi)

    def pdf(x: float) -> float:
        return math.exp(lc - (nu + 1) / 2 * math.log1p(x * x / nu))

    m = 4000
    h = a / m
    s = pdf(0.0) + pdf(a) + sum((4 if j % 2 else 2) * pdf(j * h) for j in range(1, m))
    half = s * h / 3
    return 0.5 + half if t > 0 else 0.5 - half


@functools.lru_cache(maxsize=256)
def student_t_quantile(p: float, nu: int) -> float:
    """q with P(T <= q) = p for Student's t with nu >= 1 degrees of freedom (bisection, ~1e-9)."""
    if not (0.0 < p < 1.0):
        raise ValueError(f"p = {p!r}; give a probability in (0, 1)")
    if not (isinstance(nu, int) and nu >= 1):
        raise ValueError(f"nu = {nu!r}; give an int >= 1")
    if p < 0.5:
        return -student_t_quantile(1.0 - p, nu)
    lo, hi = 0.0, 1.0
    while _t_cdf(hi, nu) < p:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _t_cdf(mid, nu) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def jackknife(groups: torch.Tensor, estimator: Callable[[torch.Tensor], torch.Tensor],
              confidence: float = 0.95) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pooled estimate and leave-one-group-out jackknife interval.

    Args:
        groups: per-group sums, shape (G, q) (G >= 2); the estimator sees their sum over groups.
        estimator: pooled sums (q,) -> estimates (k,).
        confidence: two-sided level of the t interval (G - 1 degrees of freedom).

    Returns:
        (estimate, lo, hi), each (k,). A non-finite leave-one-out value makes its interval NaN.
    """
    G = groups.shape[0]
    total = groups.sum(0)
    est = estimator(total)
    loo = torch.stack([estimator(total - groups[g]) for g in range(G)])
    var = (G - 1) / G * ((loo - loo.mean(0)) ** 2).sum(0)
    half = student_t_quantile(0.5 + confidence / 2, G - 1) * var.sqrt()
    return est, est - half, est + half


# ---------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class Parameter:
    """One design parameter: its label (as in the tuner's history), gain field and channel."""

    label: str
    field: str
    channel: int | None
    value: float


def _gain_values(gains: Gains, n: int, kb: cfc_torch.BarrierBounds | None) -> dict[str, torch.Tensor]:
    """The design parameters' values, float64, in the tuner's order: (n,) per channel, () for a
    scalar; kb (its offset) only when the bounds are given, ζ_m and a variant's fields only when set."""
    out = {}
    for name in _FIELDS:
        value = (None if kb is None else kb.offset) if name == "kb" else getattr(gains, name)
        if value is None:
            continue
        v = value.detach().to(torch.float64)
        out[name] = v.reshape(-1).expand(n).clone() if name in _PER_CHANNEL else v.reshape(())
    return out


def parameters(gains: Gains, n: int, kb: cfc_torch.BarrierBounds | None = None) -> list[Parameter]:
    """c_1..c_n, a_*, gamma_*, sigma_*, zeta, zeta_m when the gains fix it (not tied to ζ),
    kb_1..kb_n (a scale on kb_i(t)'s offset and amplitude together, as the tuner's; value: the
    offset) when the design's bounds are given, and the controller variant's parameters the gains
    carry: k_I, Gamma_1..Gamma_n, ell_1..ell_n."""
    out = []
    for name, v in _gain_values(gains, n, kb).items():
        if v.dim() == 0:
            out.append(Parameter(name, name, None, float(v)))
        else:
            out += [Parameter(f"{name}_{i + 1}", name, i, x) for i, x in enumerate(v.tolist())]
    return out


def _log_base(gains: Gains, n: int, kb: cfc_torch.BarrierBounds | None = None) -> dict[str, torch.Tensor]:
    """log of every parameter's gain field, float64: (n,) per channel, () for scalars (ζ, ζ_m if
    fixed, k_I), and (n,) zeros for the log-scales of kb when the bounds are given."""
    return {name: torch.zeros(n, dtype=torch.float64) if name == "kb" else v.log()
            for name, v in _gain_values(gains, n, kb).items()}


def _population(logs: dict[str, torch.Tensor], kb: cfc_torch.BarrierBounds | None = None) -> Gains:
    """Gains from log-gains shaped (P, n) / (P,); ζ_m tied to ζ when absent; with bounds, kb_i(t)
    scaled by exp(logs["kb"]) (P, n), differentiably."""
    gains = Gains(**{k: v.exp() for k, v in logs.items() if k != "kb"})
    if kb is None:
        return gains
    return gains.with_kb(kb.scaled(logs["kb"].exp()))


def _shifted(base: dict[str, torch.Tensor], params: Sequence[Parameter], h: float) -> dict[str, torch.Tensor]:
    """2k candidates: candidate 2j is parameter j shifted by +h in log p, candidate 2j+1 by -h."""
    P = 2 * len(params)
    logs = {k: v.expand(P, *v.shape).clone() for k, v in base.items()}
    for j, p in enumerate(params):
        for row, sgn in ((2 * j, 1.0), (2 * j + 1, -1.0)):
            if p.channel is None:
                logs[p.field][row] += sgn * h
            else:
                logs[p.field][row, p.channel] += sgn * h
    return logs


def check_inputs(scenario: Scenario, gains: Gains) -> None:
    """Refuse gains that `sensitivity` cannot run on the scenario (SensitivityError, before any run):
    a population, the wrong channel count, or parameters of another controller structure."""
    if gains.population is not None:
        raise SensitivityError("gains have a population dimension; give one candidate (Gains.select(i))")
    gains.broadcast(scenario.n, dtype=torch.float64, device="cpu")  # channel count (GainsError)
    variant = scenario.options.variant
    needed = [] if variant is None else [p.name for p in variant.parameters]
    structure = "the paper's structure" if variant is None else f"the {variant.name} variant"
    extra = [name for name in gains.variant_fields() if name not in needed]
    if extra:
        raise SensitivityError(f"the gains set {extra[0]}, but the scenario's controller is {structure}, which has no "
                               f"such parameter; select the variant they belong to ([scenario.options] variant, or a "
                               f"gains file that records gains.controller), or drop {extra[0]}")
    missing = [p for p in (variant.parameters if variant is not None else ()) if getattr(gains, p.name) is None]
    if missing:
        p = missing[0]
        raise SensitivityError(f"{p.name} = None, but the scenario's controller is {structure}, which needs it; give "
                               f"the gains a {p.name} (e.g. {p.start:g}, the tuner's start)")


# ---------------------------------------------------------------------------- one group
#: The pooled sums of a group, per candidate: Σ ∫e² late, Σ ∫u², tracked paths, Σ τ softplus((W-1)/τ),
#: paths, Σ ∫e late. The metrics are functions of these (`_metrics_of`).
SUMS = ("e2_late", "u2", "tracked", "hinge", "paths", "e_late")
#: The sums that depend on the gains (the counts do not): autodiff differentiates these.
_DIFF = (0, 1, 3, 5)


def _sums(res: cfc_torch.Result, tau: float) -> torch.Tensor:
    """Per candidate: the SUMS, shape (P, 6).

    Sums over the paths that did not fail for the integrals (as Result.metrics), over all paths
    for the hinge. Differentiable in the gains (the counts are not).
    """
    ok = ~res.failed  # (P, M)
    zero = torch.zeros_like(res.int_e2_late)

    def tracked(v: torch.Tensor) -> torch.Tensor:
        return torch.where(ok, v, zero).sum(-1)

    W = torch.maximum(res.peak_x.max(-1).values, res.peak_xi.max(-1).values)
    hinge = torch.nn.functional.softplus(W - 1.0, beta=1.0 / tau).sum(-1)
    n_ok = ok.sum(-1).to(zero.dtype)
    n = torch.full_like(n_ok, float(ok.shape[-1]))
    return torch.stack([tracked(res.int_e2_late), tracked(res.int_u2), n_ok, hinge, n, tracked(res.int_e_late)], -1)


def _metrics_of(s: torch.Tensor, T: float, Tl: float) -> torch.Tensor:
    """The METRICS from pooled sums (..., 6) (NaN where no path was tracked)."""
    e2, u2, n_ok, hinge, n, e = s.unbind(-1)
    ms_late, mean_late = e2 / (n_ok * Tl), e / (n_ok * Tl)
    sd_late = (ms_late - mean_late**2).clamp_min(0.0).sqrt()
    return torch.stack([ms_late.sqrt(), mean_late, sd_late, (u2 / (n_ok * T)).sqrt(), hinge / n], dim=-1)


def _simulate(scenario: Scenario, gains: Gains, m: int, seed: int, s: SensitivitySettings) -> cfc_torch.Result:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioWarning)  # an allowed infeasibility is reported once, by the caller
        return cfc_torch.simulate(scenario, gains, t_final=s.t_final, dt=s.dt, n_paths=m, seed=seed,
                                  dtype=torch.float64, record_every=None, compile=s.compile)


def _autodiff_group(scenario: Scenario, base: dict[str, torch.Tensor], params: Sequence[Parameter], m: int,
                    seed: int, s: SensitivitySettings,
                    kb: cfc_torch.BarrierBounds | None = None) -> tuple[torch.Tensor, torch.Tensor, cfc_torch.Result]:
    """Sums (6,) at the gains and d(sums)/d log p (k, 4) for the four sums in _DIFF, on one group.

    Four identical candidates in one population, candidate q carrying sum _DIFF[q] in the loss:
    one backward gives the four gradients.
    """
    leaves = {k: v.expand(len(_DIFF), *v.shape).clone().requires_grad_(True) for k, v in base.items()}
    res = _simulate(scenario, _population(leaves, kb), m, seed, s)
    sums = _sums(res, s.risk_tau)  # (4, 6)
    loss = sum(sums[q, i] for q, i in enumerate(_DIFF))
    grads = torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)
    by = dict(zip(leaves, grads, strict=True))
    d = torch.zeros(len(params), len(_DIFF), dtype=torch.float64)
    for j, p in enumerate(params):
        g = by[p.field]
        if g is not None:
            d[j] = g[:, p.channel] if p.channel is not None else g
    return sums[0].detach(), d, res


def _fd_group(scenario: Scenario, base: dict[str, torch.Tensor], params: Sequence[Parameter], m: int, seed: int,
              s: SensitivitySettings, kb: cfc_torch.BarrierBounds | None = None) -> torch.Tensor:
    """Sums (2k, 6) of the 2k shifted candidates on the group's noise (no gradient)."""
    with torch.no_grad():
        res = _simulate(scenario, _population(_shifted(base, params, s.fd_step), kb), m, seed, s)
        return _sums(res, s.risk_tau)


# ---------------------------------------------------------------------------- the report
#: ``estimate_from`` of a row: the reported estimate is autodiff's, or the central difference's.
AUTODIFF = "autodiff"
CENTRAL = "central difference"

#: A confidence interval (lo, hi) of an estimate; None for a bound that is not finite.
Interval = tuple[float | None, float | None]


def _interval(value: Sequence[float | None]) -> Interval:
    lo, hi = value
    return lo, hi


@dataclass(frozen=True, kw_only=True)
class MetricValue:
    """One metric at the gains, pooled over the groups.

    Attributes:
        value: the metric (None where it is not finite, e.g. no path tracked).
        ci: its jackknife interval at the report's confidence.
    """

    value: float | None
    ci: Interval

    def to_dict(self) -> dict[str, object]:
        """{"value": value, "ci": [lo, hi]}."""
        return {"value": self.value, "ci": list(self.ci)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MetricValue:
        """{"value": value, "ci": [lo, hi]} as `to_dict` writes it."""
        return cls(value=data["value"], ci=_interval(data["ci"]))


@dataclass(frozen=True, kw_only=True)
class MetricSensitivity:
    """d metric / d log p of one parameter for one metric, by both estimators on the same noise.

    Values are in units of the metric per unit of log p; None where not finite.

    Attributes:
        estimate, ci: the reported estimate and its interval (the central difference's on a row
            estimated from it, else autodiff's).
        autodiff, autodiff_ci: the pathwise gradient and its interval.
        fd, fd_ci: the central difference and its interval.
        agree: whether the two intervals overlap (None where undefined, or where both estimates
            lie below the central difference's resolution).
    """

    estimate: float | None
    ci: Interval
    autodiff: float | None
    autodiff_ci: Interval
    fd: float | None
    fd_ci: Interval
    agree: bool | None

    def to_dict(self, name: str) -> dict[str, object]:
        """The row's entries for metric `name`: name, name_ci, name_autodiff, name_autodiff_ci,
        name_fd, name_fd_ci, name_agree (intervals as [lo, hi])."""
        return {name: self.estimate, f"{name}_ci": list(self.ci),
                f"{name}_autodiff": self.autodiff, f"{name}_autodiff_ci": list(self.autodiff_ci),
                f"{name}_fd": self.fd, f"{name}_fd_ci": list(self.fd_ci), f"{name}_agree": self.agree}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], name: str) -> MetricSensitivity:
        """Metric `name`'s entries of a row as `to_dict` writes them."""
        return cls(estimate=data[name], ci=_interval(data[f"{name}_ci"]),
                   autodiff=data[f"{name}_autodiff"], autodiff_ci=_interval(data[f"{name}_autodiff_ci"]),
                   fd=data[f"{name}_fd"], fd_ci=_interval(data[f"{name}_fd_ci"]), agree=data[f"{name}_agree"])


@dataclass(frozen=True, kw_only=True)
class ParameterSensitivity:
    """One design parameter's row of the report.

    Attributes:
        value: the parameter's value at the gains (kb_i: the offset of its bound).
        estimate_from: AUTODIFF or CENTRAL (ζ, ζ_m): whose estimate each metric reports.
        metrics: per metric, in METRICS order (a report read back may hold fewer), its estimates.
    """

    value: float
    estimate_from: str
    metrics: Mapping[str, MetricSensitivity]

    def to_dict(self) -> dict[str, object]:
        """{"value", "estimate_from", then per metric M: M, M_ci, M_autodiff, M_autodiff_ci, M_fd,
        M_fd_ci, M_agree}."""
        out: dict[str, object] = {"value": self.value, "estimate_from": self.estimate_from}
        for name, cell in self.metrics.items():
            out.update(cell.to_dict(name))
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ParameterSensitivity:
        """A row as `to_dict` writes it; the metrics of METRICS it has entries for."""
        return cls(value=data["value"], estimate_from=data["estimate_from"],
                   metrics={m: MetricSensitivity.from_dict(data, m) for m in METRICS if m in data})


@dataclass(frozen=True, kw_only=True)
class SensitivityReport:
    """What `sensitivity` returns and cfc-sensitivity writes (`to_dict`: the JSON).

    Attributes:
        scenario: the scenario's name.
        gains: the gains the sensitivities are taken at.
        paths, groups: paths in all, and G, the groups they ran in.
        group_sizes: paths per group, (G,).
        seeds: each group's noise seed, (G,).
        t_final, dt: horizon and step, s.
        fd_step: h of the central differences, in log p.
        risk_tau: τ of the risk measure's soft hinge.
        confidence: the intervals' level.
        failed_paths: paths that failed (left out of the integral metrics).
        engine: the simulation engine that ran.
        wall_s: seconds the estimation took.
        definitions: the metrics', the sensitivities' and the agreement flag's definitions, in words.
        metrics: per metric, in METRICS order, its value at the gains.
        sensitivity: per parameter label (c_1, ..., zeta[, zeta_m], kb_1, ..., k_I, ...), its row.
        gains_file, command, warnings: the gains file, the command line and the infeasibility
            notes of a cfc-sensitivity run (None: not a command's report; not written).
    """

    scenario: str
    gains: Gains
    paths: int
    groups: int
    group_sizes: tuple[int, ...]
    seeds: tuple[int, ...]
    t_final: float
    dt: float
    fd_step: float
    risk_tau: float
    confidence: float
    failed_paths: int
    engine: str
    wall_s: float
    definitions: Mapping[str, str]
    metrics: Mapping[str, MetricValue]
    sensitivity: Mapping[str, ParameterSensitivity]
    gains_file: str | None = None
    command: str | None = None
    warnings: tuple[str, ...] | None = None

    def to_dict(self) -> dict[str, object]:
        """The JSON object: the fields in order (gains as `Gains.to_dict`, tuples as lists), the
        last three only where set."""
        out: dict[str, object] = {
            "scenario": self.scenario, "gains": self.gains.to_dict(), "paths": self.paths, "groups": self.groups,
            "group_sizes": list(self.group_sizes), "seeds": list(self.seeds), "t_final": self.t_final,
            "dt": self.dt, "fd_step": self.fd_step, "risk_tau": self.risk_tau, "confidence": self.confidence,
            "failed_paths": self.failed_paths, "engine": self.engine, "wall_s": self.wall_s,
            "definitions": dict(self.definitions),
            "metrics": {name: v.to_dict() for name, v in self.metrics.items()},
            "sensitivity": {label: row.to_dict() for label, row in self.sensitivity.items()},
        }
        for key in ("gains_file", "command"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.warnings is not None:
            out["warnings"] = list(self.warnings)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SensitivityReport:
        """A report from its JSON object (`to_dict`, or a cfc-sensitivity JSON file read back)."""
        warnings = d.get("warnings")
        return cls(
            scenario=d["scenario"], gains=Gains.from_dict(d["gains"]), paths=d["paths"], groups=d["groups"],
            group_sizes=tuple(d["group_sizes"]), seeds=tuple(d["seeds"]), t_final=d["t_final"], dt=d["dt"],
            fd_step=d["fd_step"], risk_tau=d["risk_tau"], confidence=d["confidence"],
            failed_paths=d["failed_paths"], engine=d["engine"], wall_s=d["wall_s"],
            definitions=dict(d["definitions"]),
            metrics={name: MetricValue.from_dict(v) for name, v in d["metrics"].items()},
            sensitivity={label: ParameterSensitivity.from_dict(row) for label, row in d["sensitivity"].items()},
            gains_file=d.get("gains_file"), command=d.get("command"),
            warnings=None if warnings is None else tuple(warnings))


def _gradient_estimator(k: int, T: float, Tl: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """Pooled [sums (6), d sums (k*4)] -> d metric / d log p (k*5): the chain rule through the
    metrics as functions of the pooled sums (their Jacobian, by autodiff of `_metrics_of`)."""
    ns = len(SUMS)

    def est(v: torch.Tensor) -> torch.Tensor:
        s, d = v[:ns], v[ns:].reshape(k, len(_DIFF))
        J = torch.func.jacrev(lambda x: _metrics_of(x, T, Tl))(s)  # (5, 6)
        return (d @ J[:, list(_DIFF)].T).reshape(-1)

    return est


def _fd_estimator(k: int, h: float, T: float, Tl: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """Pooled sums of the 2k shifted candidates (2k*6) -> central differences (k*5)."""

    def est(v: torch.Tensor) -> torch.Tensor:
        m = _metrics_of(v.reshape(k, 2, len(SUMS)), T, Tl)  # (k, 2, 5)
        return ((m[:, 0] - m[:, 1]) / (2 * h)).reshape(-1)

    return est


def sensitivity(scenario: Scenario, gains: Gains, settings: SensitivitySettings = SensitivitySettings(), *,
                progress: Callable[[int, int], None] | None = None) -> SensitivityReport:
    """d metric / d log p for every design parameter, by autodiff and central differences.

    Args:
        scenario: the closed loop (its horizon and step unless the settings give them), in the
            controller structure the gains belong to.
        gains: one candidate (no population dimension).
        settings: see SensitivitySettings.
        progress: called as progress(calls_done, calls_total) after each simulate call (2 per group).

    Returns:
        The SensitivityReport: ``sensitivity`` maps each label (c_1, ..., zeta[, zeta_m], kb_1,
        ..., k_I, ...) to its ParameterSensitivity (the gain, which estimator it reports and, per
        metric in METRICS, both estimates with their intervals and whether these overlap);
        ``metrics`` the METRICS at the gains with intervals; and the settings used. Its
        ``to_dict()`` is the JSON that cfc-sensitivity writes.
    """
    s = settings
    check_inputs(scenario, gains)
    kb = barrier_base(scenario, gains)
    params = parameters(gains, scenario.n, kb)
    seeds = [seed_for(s.seed, "verify", g) for g in range(s.n_groups)]
    t0 = time.perf_counter()
    grad_groups, fd_groups, res = _run_groups(scenario, gains, params, kb, seeds, s, progress)
    T, Tl = res.steps * res.dt, res.late_duration
    k, q = len(params), len(METRICS)
    ad = [t.reshape(k, q) for t in jackknife(grad_groups, _gradient_estimator(k, T, Tl), s.confidence)]
    fd = [t.reshape(k, q) for t in jackknife(fd_groups, _fd_estimator(k, s.fd_step, T, Tl), s.confidence)]
    mets = jackknife(grad_groups[:, :len(SUMS)], lambda v: _metrics_of(v, T, Tl), s.confidence)
    n_ok, n = (float(grad_groups[:, SUMS.index(name)].sum()) for name in ("tracked", "paths"))
    return SensitivityReport(
        scenario=scenario.name, gains=gains, paths=s.paths, groups=len(seeds), group_sizes=tuple(s.group_sizes()),
        seeds=tuple(seeds), t_final=T, dt=res.dt, fd_step=s.fd_step, risk_tau=s.risk_tau, confidence=s.confidence,
        failed_paths=int(n - n_ok), engine=str(res.engine), wall_s=time.perf_counter() - t0, definitions=DEFINITIONS,
        metrics={name: MetricValue(value=_num(mets[0][j]), ci=(_num(mets[1][j]), _num(mets[2][j])))
                 for j, name in enumerate(METRICS)},
        sensitivity=_table(params, ad, fd, mets[0], s.fd_step),
    )


DEFINITIONS = {
    "rms_e_late": "sqrt(mean over paths that did not fail of the integral of e^2 over [T/2, T], / (T/2))",
    "mean_e_late": "mean over paths that did not fail of the integral of e over [T/2, T], / (T/2): the bias of e",
    "sd_e_late": "sqrt(rms_e_late^2 - mean_e_late^2): the spread of e about its bias over [T/2, T] and the paths",
    "rms_u": "sqrt(mean over paths that did not fail of the integral of u^2 over [0, T], / T)",
    "risk": "mean over paths of tau*softplus((W - 1)/tau), W = max_i max(peak |x_i|/kc_i, peak |xi_i|/kb_i)",
    "sensitivity": "d metric / d log(parameter); zeta and zeta_m by central difference (autodiff ignores "
                   "the filter's sign() switching), the others by autodiff; intervals: leave-one-group-out "
                   "jackknife, Student t on groups - 1 degrees of freedom",
    "agree": "the 95 % intervals of the autodiff and central-difference estimates overlap (null where "
             "both lie below the central difference's resolution, 1e-12 |scale| / fd_step, the scale being "
             "the metric, or rms_e_late for mean_e_late and sd_e_late)",
}


def _run_groups(scenario: Scenario, gains: Gains, params: Sequence[Parameter], kb: cfc_torch.BarrierBounds | None,
                seeds: list[int], s: SensitivitySettings, progress: Callable[[int, int], None] | None):
    """Per group: [sums (6), d sums (k*4)] by autodiff and the 2k shifted candidates' sums.

    Returns (G, 6 + 4k) and (G, 12k) tensors and the last Result (for the horizon and engine).
    """
    base = _log_base(gains, scenario.n, kb)
    grad_rows, fd_rows = [], []
    total = 2 * len(seeds)
    if progress is not None:
        progress(0, total)
    for g, (m, seed) in enumerate(zip(s.group_sizes(), seeds, strict=True)):
        sums, d, res = _autodiff_group(scenario, base, params, m, seed, s, kb)
        grad_rows.append(torch.cat([sums, d.reshape(-1)]))
        if progress is not None:
            progress(2 * g + 1, total)
        fd_rows.append(_fd_group(scenario, base, params, m, seed, s, kb).reshape(-1))
        if progress is not None:
            progress(2 * g + 2, total)
    return torch.stack(grad_rows), torch.stack(fd_rows), res


def _num(x: torch.Tensor) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _table(params: Sequence[Parameter], ad: list[torch.Tensor], fd: list[torch.Tensor], metrics: torch.Tensor,
           h: float) -> dict[str, ParameterSensitivity]:
    """{label: row} from the (estimate, lo, hi) triples of both estimators, each (k, len(METRICS))."""
    table: dict[str, ParameterSensitivity] = {}
    for j, p in enumerate(params):
        use_fd = p.field in SWITCHING
        cells: dict[str, MetricSensitivity] = {}
        for q, name in enumerate(METRICS):
            a = (_num(ad[0][j, q]), (_num(ad[1][j, q]), _num(ad[2][j, q])))
            f = (_num(fd[0][j, q]), (_num(fd[1][j, q]), _num(fd[2][j, q])))
            estimate, ci = f if use_fd else a
            cells[name] = MetricSensitivity(
                estimate=estimate, ci=ci, autodiff=a[0], autodiff_ci=a[1], fd=f[0], fd_ci=f[1],
                agree=_agree(a, f, _resolution(metrics[METRICS.index(_SCALE.get(name, name))], h)))
        table[p.label] = ParameterSensitivity(value=p.value, estimate_from=CENTRAL if use_fd else AUTODIFF,
                                              metrics=cells)
    return table


#: Relative round-off of a metric in float64 after a 30,000-step rollout, generously: a central
#: difference below RESOLUTION·|scale|/h cannot be told from zero.
RESOLUTION = 1e-12
#: The scale of a metric's round-off where it is not the metric itself: the bias and the spread of
#: e are differences of sums of the size of rms_e_late (and may be far smaller than it).
_SCALE = {"mean_e_late": "rms_e_late", "sd_e_late": "rms_e_late"}


def _resolution(metric: torch.Tensor, h: float) -> float:
    v = abs(float(metric))
    return RESOLUTION * v / h if math.isfinite(v) else math.inf


def _agree(ad: tuple[float | None, Interval], fd: tuple[float | None, Interval], resolution: float) -> bool | None:
    """Whether the two 95 % intervals overlap; None when undefined or when both estimates and the
    central difference's interval lie below its resolution (e.g. γ_i, whose effect is below round-off)."""
    (a, a_ci), (f, f_ci) = ad, fd
    if None in (a, f, *a_ci, *f_ci):
        return None
    if max(abs(a), abs(f), *(abs(v) for v in f_ci)) < resolution:
        return None
    return a_ci[0] <= f_ci[1] and f_ci[0] <= a_ci[1]


#: Width of the printed table and of its notes.
WIDTH = 100


def _sci(x: float | None, digits: int, sign: bool = False) -> str:
    """x in scientific notation with `digits` significant digits and a short exponent: -1.01e-1."""
    if x is None or not math.isfinite(x):
        return "nan"
    if x == 0:
        return "+0" if sign else "0"
    mantissa, exponent = f"{x:{'+' if sign else ''}.{digits - 1}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _value(v: float | None) -> str:
    if v is None:
        return "nan"
    text = f"{v:.4g}"
    if "e" not in text:
        return text
    mantissa, exponent = text.split("e")
    return f"{mantissa}e{int(exponent)}"


def _cell(cell: MetricSensitivity) -> str:
    """'estimate±half-width' of the 95 % interval, then '!' where the two estimates disagree (else ' ')."""
    lo, hi = cell.ci
    half = None if lo is None or hi is None else (hi - lo) / 2
    mark = "!" if cell.agree is False else " "
    return f"{_sci(cell.estimate, 3, sign=True)}±{_sci(half, 1)}{mark}"


def format_table(report: SensitivityReport) -> str:
    """The report as a table of at most WIDTH columns: per parameter its value and, per metric, the
    estimate ± the half-width of its interval, marked '!' where the two estimators disagree; then the
    metrics at the gains. Both estimates and their intervals are in the report (the JSON)."""
    names = [m for m in METRICS if m in report.metrics]  # a report of fewer metrics prints those
    rows = report.sensitivity
    labels = {k: k + ("*" if r.estimate_from == CENTRAL else "") for k, r in rows.items()}
    cells = {k: [_cell(r.metrics[m]) for m in names] for k, r in rows.items()}
    heads = [f"d {m}" for m in names]
    wl = max(len("param"), *(len(v) for v in labels.values()))
    wv = max(len("value"), *(len(_value(r.value)) for r in rows.values()))
    wc = [max(len(heads[q]), *(len(c[q]) for c in cells.values())) for q in range(len(names))]
    head = f"{'param':<{wl}} {'value':>{wv}}  " + " ".join(f"{h:<{w}}" for h, w in zip(heads, wc, strict=True))
    lines = [head.rstrip(), "-" * len(head.rstrip())]
    for k, r in rows.items():
        line = f"{labels[k]:<{wl}} {_value(r.value):>{wv}}  " + " ".join(
            f"{c:<{w}}" for c, w in zip(cells[k], wc, strict=True))
        lines.append(line.rstrip())
    return "\n".join(lines + ["", *_notes(report, names)])


def _notes(report: SensitivityReport, names: list[str]) -> list[str]:
    legend = ("d M: d M / d log p, the estimate ± the half-width of its 95 % interval; by autodiff (pathwise "
              "gradient), but on rows marked * (zeta, zeta_m) by central difference (autodiff ignores the filter's "
              "sign() switching). ! after an entry: the intervals of autodiff and of the central difference on "
              "the same noise do not overlap (autodiff misses how switching instants move; the central difference "
              "is then the better estimate). Both estimates and their intervals are in the JSON.")
    run = (f"{report.paths} paths of {report.t_final:g} s in {report.groups} groups (one noise seed each), "
           f"central-difference step {report.fd_step:g} in log p, risk tau {report.risk_tau:g}; "
           f"{report.failed_paths} paths failed")
    at = [f"  {name} {_value(v.value)} [{_value(v.ci[0])}, {_value(v.ci[1])}]"
          for name, v in ((m, report.metrics[m]) for m in names)]
    return [*textwrap.wrap(legend, WIDTH), "at the gains:", *at, *textwrap.wrap(run, WIDTH)]


if __name__ == "__main__":  # pragma: no cover
    import sys

    print("error: tuning.sensitivity is the library; run the command as cfc-sensitivity ARGS, or "
          "python -m tuning.cli.sensitivity ARGS", file=sys.stderr)
    sys.exit(2)
