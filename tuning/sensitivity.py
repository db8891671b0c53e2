"""Sensitivities of the closed loop to every design parameter, with confidence intervals.

For each gain p (c_i, a_i, γ_i, σ_i, ζ, and ζ_m when the gains fix it) and each metric

    rms_e_late = sqrt(mean_m ∫_{T/2}^T e_m² dt / (T/2))        (SPEC §6, over paths that did not fail)
    rms_u      = sqrt(mean_m ∫_0^T u_m² dt / T)
    risk       = mean_m τ softplus((W_m - 1)/τ),   W_m = max_i max(peak |x_i|/kc_i, peak |ξ_i|/kb_i)

the report gives d metric / d log p, i.e. the change of the metric per relative change of p
(a 1 % larger p moves the metric by about 0.01 times the value). `risk` is a soft hinge on
the worst constraint ratio of a path: about the mean excess W - 1 over the bound where paths
violate, and τ·exp((W - 1)/τ) (small but smooth, with a non-zero gradient) where they keep
clear of it; W >= 1 is a violation (SPEC §6), τ = 0.1 by default.

Two estimates, both on common random numbers (every evaluation of a group sees the same noise):
- pathwise gradients: autodiff through `cfc_torch.simulate` (with compile=True the fused
  adjoint), one candidate per metric in one population;
- central differences (m(p e^h) - m(p e^-h)) / 2h in log p, all 2k shifted candidates in one
  population on the same noise.
Autodiff ignores how the filter's sign() switching instants move (NUMERICS.md), so it is biased
for ζ and ζ_m: for those two the central difference is the reported estimate (``estimate_from``
says which one each row uses); for the others autodiff is, and the central difference is the
cross-check.

Confidence intervals: the paths run in G groups, group g on its own held-out noise seed
`seed_for(seed, "verify", g)` (never the tuner's noise: on the noise gains were tuned on, their
gradient is biased towards 0). The estimate pools the groups (the metrics are smooth functions
of means over paths); its 95 % interval is a leave-one-group-out jackknife with a Student t
quantile on G - 1 degrees of freedom.

    cfc-sensitivity examples/results/paper_gains_example_1.json --preset paper-example-1 \\
        --paths 512 --horizon 30 --json runs/sens.json --plot runs/sens.png
"""

from __future__ import annotations

import argparse
import functools
import math
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

import cfc_torch
from cfc_torch import Gains, Scenario, ScenarioWarning

from .params import barrier_base
from .seeds import SeedError, seed_for

__all__ = [
    "METRICS",
    "SensitivityError",
    "SensitivitySettings",
    "barrier_base",
    "format_table",
    "jackknife",
    "main",
    "parameters",
    "sensitivity",
    "student_t_quantile",
]

METRICS = ("rms_e_late", "rms_u", "risk")
#: Gains whose autodiff gradient is biased (sign() switching, NUMERICS.md): the central
#: difference is their estimate.
SWITCHING = ("zeta", "zeta_m")
_CHANNEL = ("c", "a", "gamma", "sigma")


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


def parameters(gains: Gains, n: int, kb: cfc_torch.BarrierBounds | None = None) -> list[Parameter]:
    """c_1..c_n, a_*, gamma_*, sigma_*, zeta, zeta_m when the gains fix it (not tied to ζ), and
    kb_1..kb_n (a scale on kb_i(t)'s offset and amplitude together, as the tuner's; value: the
    offset) when the design's bounds are given."""
    out = []
    for name in _CHANNEL:
        vals = getattr(gains, name).detach().to(torch.float64).reshape(-1).expand(n).tolist()
        out += [Parameter(f"{name}_{i + 1}", name, i, float(v)) for i, v in enumerate(vals)]
    out.append(Parameter("zeta", "zeta", None, float(gains.zeta)))
    if gains.zeta_m is not None:
        out.append(Parameter("zeta_m", "zeta_m", None, float(gains.zeta_m)))
    if kb is not None:
        out += [Parameter(f"kb_{i + 1}", "kb", i, float(v)) for i, v in enumerate(kb.offset.tolist())]
    return out


def _log_base(gains: Gains, n: int, kb: cfc_torch.BarrierBounds | None = None) -> dict[str, torch.Tensor]:
    """log of every gain field, float64: (n,) for channel gains, () for ζ (and ζ_m if fixed), and
    (n,) zeros for the log-scales of kb when the bounds are given."""
    out = {name: getattr(gains, name).detach().to(torch.float64).reshape(-1).expand(n).log() for name in _CHANNEL}
    out["zeta"] = gains.zeta.detach().to(torch.float64).reshape(()).log()
    if gains.zeta_m is not None:
        out["zeta_m"] = gains.zeta_m.detach().to(torch.float64).reshape(()).log()
    if kb is not None:
        out["kb"] = torch.zeros(n, dtype=torch.float64)
    return out


def _population(logs: dict[str, torch.Tensor], kb: cfc_torch.BarrierBounds | None = None) -> Gains:
    """Gains from log-gains shaped (P, n) / (P,); ζ_m tied to ζ (SPEC §3.5) when absent; with
    bounds, kb_i(t) scaled by exp(logs["kb"]) (P, n), differentiably."""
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


# ---------------------------------------------------------------------------- one group
def _sums(res: cfc_torch.Result, tau: float) -> torch.Tensor:
    """Per candidate: [Σ ∫e² late, Σ ∫u², tracked paths, Σ τ softplus((W-1)/τ), paths], (P, 5).

    Sums over the paths that did not fail for the two integrals (as Result.metrics), over all
    paths for the risk. Differentiable in the gains (the counts are not).
    """
    ok = ~res.failed  # (P, M)
    zero = torch.zeros_like(res.int_e2_late)
    s_late = torch.where(ok, res.int_e2_late, zero).sum(-1)
    s_u = torch.where(ok, res.int_u2, zero).sum(-1)
    W = torch.maximum(res.peak_x.max(-1).values, res.peak_xi.max(-1).values)
    risk = torch.nn.functional.softplus(W - 1.0, beta=1.0 / tau).sum(-1)
    n_ok = ok.sum(-1).to(s_late.dtype)
    n = torch.full_like(s_late, float(ok.shape[-1]))
    return torch.stack([s_late, s_u, n_ok, risk, n], dim=-1)


def _metrics_of(s: torch.Tensor, T: float, Tl: float) -> torch.Tensor:
    """[rms_e_late, rms_u, risk] from pooled sums (..., 5) (NaN where no path was tracked)."""
    return torch.stack([(s[..., 0] / (s[..., 2] * Tl)).sqrt(), (s[..., 1] / (s[..., 2] * T)).sqrt(),
                        s[..., 3] / s[..., 4]], dim=-1)


def _simulate(scenario: Scenario, gains: Gains, m: int, seed: int, s: SensitivitySettings) -> cfc_torch.Result:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioWarning)  # an allowed infeasibility is reported once, by the caller
        return cfc_torch.simulate(scenario, gains, t_final=s.t_final, dt=s.dt, n_paths=m, seed=seed,
                                  dtype=torch.float64, record_every=None, compile=s.compile)


def _autodiff_group(scenario: Scenario, base: dict[str, torch.Tensor], params: Sequence[Parameter], m: int,
                    seed: int, s: SensitivitySettings, kb: cfc_torch.BarrierBounds | None = None) -> tuple[torch.Tensor, torch.Tensor, cfc_torch.Result]:
    """Sums (5,) at the gains and d(sums)/d log p (k, 3) for the three metric sums, on one group.

    Three identical candidates in one population, candidate q carrying metric q's sum in the
    loss: one backward gives the three gradients.
    """
    leaves = {k: v.expand(3, *v.shape).clone().requires_grad_(True) for k, v in base.items()}
    res = _simulate(scenario, _population(leaves, kb), m, seed, s)
    sums = _sums(res, s.risk_tau)  # (3, 5)
    loss = sums[0, 0] + sums[1, 1] + sums[2, 3]
    grads = torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)
    by = dict(zip(leaves, grads, strict=True))
    d = torch.zeros(len(params), 3, dtype=torch.float64)
    for j, p in enumerate(params):
        g = by[p.field]
        if g is not None:
            d[j] = g[:, p.channel] if p.channel is not None else g
    return sums[0].detach(), d, res


def _fd_group(scenario: Scenario, base: dict[str, torch.Tensor], params: Sequence[Parameter], m: int, seed: int,
              s: SensitivitySettings, kb: cfc_torch.BarrierBounds | None = None) -> torch.Tensor:
    """Sums (2k, 5) of the 2k shifted candidates on the group's noise (no gradient)."""
    with torch.no_grad():
        res = _simulate(scenario, _population(_shifted(base, params, s.fd_step), kb), m, seed, s)
        return _sums(res, s.risk_tau)


# ---------------------------------------------------------------------------- the report
def _gradient_estimator(k: int, T: float, Tl: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """Pooled [sums (5), d sums (k*3)] -> d metric / d log p (k*3): chain rule through sqrt and means."""

    def est(v: torch.Tensor) -> torch.Tensor:
        s, d = v[:5], v[5:].reshape(k, 3)
        m = _metrics_of(s, T, Tl)
        out = torch.stack([d[:, 0] / (s[2] * Tl) / (2 * m[0]), d[:, 1] / (s[2] * T) / (2 * m[1]), d[:, 2] / s[4]],
                          dim=-1)
        return out.reshape(-1)

    return est


def _fd_estimator(k: int, h: float, T: float, Tl: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """Pooled sums of the 2k shifted candidates (2k*5) -> central differences (k*3)."""

    def est(v: torch.Tensor) -> torch.Tensor:
        m = _metrics_of(v.reshape(k, 2, 5), T, Tl)  # (k, 2, 3)
        return ((m[:, 0] - m[:, 1]) / (2 * h)).reshape(-1)

    return est


def sensitivity(scenario: Scenario, gains: Gains, settings: SensitivitySettings = SensitivitySettings(), *,
                progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """d metric / d log p for every design parameter, by autodiff and central differences.

    Args:
        scenario: the closed loop (its horizon and step unless the settings give them).
        gains: one candidate (no population dimension).
        settings: see SensitivitySettings.
        progress: called as progress(calls_done, calls_total) after each simulate call (2 per group).

    Returns:
        A JSON-ready dict: ``sensitivity`` maps each label (c_1, ..., zeta[, zeta_m]) to
        {"value": gain, "estimate_from": "autodiff" | "central difference", and per metric M in
        METRICS: M (the estimate), M_ci [lo, hi], M_autodiff, M_autodiff_ci, M_fd, M_fd_ci, and
        M_agree (whether the two intervals overlap)};
        ``metrics`` the three metrics at the gains with intervals; and the settings used.
    """
    s = settings
    if gains.population is not None:
        raise SensitivityError("gains have a population dimension; give one candidate (Gains.select(i))")
    gains.broadcast(scenario.n, dtype=torch.float64, device="cpu")  # channel count (GainsError) before any run
    kb = barrier_base(scenario, gains)
    params = parameters(gains, scenario.n, kb)
    seeds = [seed_for(s.seed, "verify", g) for g in range(s.n_groups)]
    t0 = time.perf_counter()
    grad_groups, fd_groups, res = _run_groups(scenario, gains, params, kb, seeds, s, progress)
    T, Tl = res.steps * res.dt, res.late_duration
    k = len(params)
    ad = [t.reshape(k, 3) for t in jackknife(grad_groups, _gradient_estimator(k, T, Tl), s.confidence)]
    fd = [t.reshape(k, 3) for t in jackknife(fd_groups, _fd_estimator(k, s.fd_step, T, Tl), s.confidence)]
    mets = jackknife(grad_groups[:, :5], lambda v: _metrics_of(v, T, Tl), s.confidence)
    return {
        "scenario": scenario.name, "gains": gains.to_dict(), "paths": s.paths, "groups": len(seeds),
        "group_sizes": s.group_sizes(), "seeds": seeds, "t_final": T, "dt": res.dt, "fd_step": s.fd_step,
        "risk_tau": s.risk_tau, "confidence": s.confidence,
        "failed_paths": int(grad_groups[:, 4].sum() - grad_groups[:, 2].sum()),
        "engine": str(res.engine), "wall_s": time.perf_counter() - t0, "definitions": DEFINITIONS,
        "metrics": {name: {"value": _num(mets[0][q]), "ci": [_num(mets[1][q]), _num(mets[2][q])]}
                    for q, name in enumerate(METRICS)},
        "sensitivity": _table(params, ad, fd, mets[0], s.fd_step),
    }


DEFINITIONS = {
    "rms_e_late": "sqrt(mean over paths that did not fail of the integral of e^2 over [T/2, T], / (T/2))",
    "rms_u": "sqrt(mean over paths that did not fail of the integral of u^2 over [0, T], / T)",
    "risk": "mean over paths of tau*softplus((W - 1)/tau), W = max_i max(peak |x_i|/kc_i, peak |xi_i|/kb_i)",
    "sensitivity": "d metric / d log(parameter); zeta and zeta_m by central difference (autodiff ignores "
                   "the filter's sign() switching), the others by autodiff; intervals: leave-one-group-out "
                   "jackknife, Student t on groups - 1 degrees of freedom",
    "agree": "the 95 % intervals of the autodiff and central-difference estimates overlap (null where "
             "both lie below the central difference's resolution, 1e-12 |metric| / fd_step)",
}


def _run_groups(scenario: Scenario, gains: Gains, params: Sequence[Parameter], kb: cfc_torch.BarrierBounds | None,
                seeds: list[int], s: SensitivitySettings, progress: Callable[[int, int], None] | None):
    """Per group: [sums (5), d sums (k*3)] by autodiff and the 2k shifted candidates' sums.

    Returns (G, 5 + 3k) and (G, 10k) tensors and the last Result (for the horizon and engine).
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
           h: float) -> dict[str, dict[str, Any]]:
    """{label: row} from the (estimate, lo, hi) triples of both estimators, each (k, 3)."""
    table: dict[str, dict[str, Any]] = {}
    for j, p in enumerate(params):
        use_fd = p.field in SWITCHING
        row: dict[str, Any] = {"value": p.value, "estimate_from": "central difference" if use_fd else "autodiff"}
        for q, name in enumerate(METRICS):
            a = (_num(ad[0][j, q]), [_num(ad[1][j, q]), _num(ad[2][j, q])])
            f = (_num(fd[0][j, q]), [_num(fd[1][j, q]), _num(fd[2][j, q])])
            row[name], row[f"{name}_ci"] = f if use_fd else a
            row[f"{name}_autodiff"], row[f"{name}_autodiff_ci"] = a
            row[f"{name}_fd"], row[f"{name}_fd_ci"] = f
            row[f"{name}_agree"] = _agree(a, f, _resolution(metrics[q], h))
        table[p.label] = row
    return table


#: Relative round-off of a metric in float64 after a 30,000-step rollout, generously: a central
#: difference below RESOLUTION·|metric|/h cannot be told from zero.
RESOLUTION = 1e-12


def _resolution(metric: torch.Tensor, h: float) -> float:
    v = abs(float(metric))
    return RESOLUTION * v / h if math.isfinite(v) else math.inf


def _agree(ad: tuple, fd: tuple, resolution: float) -> bool | None:
    """Whether the two 95 % intervals overlap; None when undefined or when both estimates and the
    central difference's interval lie below its resolution (e.g. γ_i, whose effect is below round-off)."""
    (a, a_ci), (f, f_ci) = ad, fd
    if None in (a, f, *a_ci, *f_ci):
        return None
    if max(abs(a), abs(f), *(abs(v) for v in f_ci)) < resolution:
        return None
    return a_ci[0] <= f_ci[1] and f_ci[0] <= a_ci[1]


def format_table(report: dict[str, Any]) -> str:
    """The report as a fixed-width table: estimate [interval] and the other estimate, per metric."""
    def f(x: float | None) -> str:
        return "nan" if x is None else f"{x:+.3e}"

    head = f"{'parameter':<10} {'value':>9}"
    for name in METRICS:
        head += f" | {'d ' + name + ' / d log p':<27} {'[95% interval]':<23} {'other':>11}"
    lines = [head, "-" * len(head)]
    for label, row in report["sensitivity"].items():
        mark = "*" if row["estimate_from"] == "central difference" else " "
        line = f"{label + mark:<10} {row['value']:>9.4g}"
        for name in METRICS:
            other = row[f"{name}_autodiff"] if mark == "*" else row[f"{name}_fd"]
            lo, hi = row[f"{name}_ci"]
            flag = "!" if row[f"{name}_agree"] is False else " "
            line += f" | {f(row[name]):<27} [{f(lo)}, {f(hi)}] {f(other):>10}{flag}"
        lines.append(line)
    mets = ", ".join(f"{k} {v['value']:.4g} [{v['ci'][0]:.4g}, {v['ci'][1]:.4g}]" if v["value"] is not None
                     else f"{k} nan" for k, v in report["metrics"].items())
    lines += [
        "",
        ("estimate: autodiff (pathwise gradient); 'other' is the central difference on the same noise, "
        "except on rows marked * (zeta, zeta_m), where the central difference is the estimate (autodiff "
        "ignores the filter's sign() switching) and 'other' is autodiff. ! after 'other': the 95 % intervals "
        "of the two estimates do not overlap (autodiff misses how switching instants move; the central "
        "difference is then the better estimate)."),
        f"at the gains: {mets}",
        (f"{report['paths']} paths of {report['t_final']:g} s in {report['groups']} groups (one noise seed each), "
        f"central-difference step {report['fd_step']:g} in log p, risk tau {report['risk_tau']:g}; "
        f"{report['failed_paths']} paths failed"),
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- command line
def _parser() -> argparse.ArgumentParser:
    from .cli import _Parser, _scenario_args

    p = _Parser(prog="cfc-sensitivity", description="d metric / d log(gain) for every design parameter, by pathwise "
                "gradients and central differences on common random numbers, with 95 %% intervals.")
    p.add_argument("gains", type=Path, help="a gains JSON file (a cfc-tune gains.json, or {c, a, gamma, sigma, zeta})")
    _scenario_args(p)
    p.add_argument("--paths", type=int, default=256, help="paths in all (default 256)")
    p.add_argument("--groups", type=int, help="groups of paths, one noise seed each, for the intervals "
                   "(default min(8, paths))")
    p.add_argument("--fd-step", type=float, default=0.05, help="central-difference step in log p (default 0.05)")
    p.add_argument("--risk-tau", type=float, default=0.1, help="width tau of the risk measure's soft hinge (default 0.1)")
    p.add_argument("--json", type=Path, required=True, help="write the report to this JSON file")
    p.add_argument("--plot", type=Path, help="also write a bar chart of the estimates (PNG)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of `cfc-sensitivity`. Returns 0, or 2 on bad input (before any simulation)."""
    from .cli import Progress, _allow_recompiles, _fail, _interrupted, load_gains_file, _resolve_scenario
    from .config import load_config
    from .io import write_json
    from .verify import check_feasible

    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    try:
        if args.json.is_dir():
            raise SensitivityError(f"--json {args.json} is a folder; give a file name, e.g. {args.json / 'sens.json'}")
        cfg = load_config(args.config) if args.config else None
        scenario, _ = _resolve_scenario(args, cfg)
        if not args.gains.is_file():
            raise SensitivityError(f"{args.gains}: no such gains file; give a gains JSON (e.g. a cfc-tune gains.json)")
        gains, _ = load_gains_file(args.gains, scenario.n)
        settings = SensitivitySettings(paths=args.paths, groups=args.groups, t_final=scenario.t_final, dt=scenario.dt,
                                       fd_step=args.fd_step, risk_tau=args.risk_tau,
                                       seed=0 if args.seed is None else args.seed,
                                       compile=True if args.compile is None else args.compile)
        seed_for(settings.seed, "verify", settings.n_groups - 1)
        if gains.population is not None:
            raise SensitivityError(f"{args.gains} holds a population of gains; give one candidate")
        gains.broadcast(scenario.n, dtype=torch.float64, device="cpu")
        reasons = check_feasible(scenario, scenario.t_final, args.allow_infeasible)
    except (ValueError, SeedError) as exc:
        return _fail(str(exc))
    _allow_recompiles(settings.compile)
    bar = Progress(2 * settings.n_groups, label="sensitivity", enabled=not args.no_progress)
    print(f"cfc-sensitivity: {args.gains} on {scenario.name}, {settings.paths} paths of {scenario.t_final:g} s "
          f"(dt {scenario.dt:g}) in {settings.n_groups} groups, seed {settings.seed}", file=sys.stderr)
    try:
        report = sensitivity(scenario, gains, settings, progress=lambda d, t: bar.update(d))
    except KeyboardInterrupt:
        bar.close()
        print("\ninterrupted", file=sys.stderr)
        return _interrupted()
    report["gains_file"] = str(args.gains)
    report["command"] = shlex.join(["cfc-sensitivity", *argv])
    report["warnings"] = reasons
    print(format_table(report))
    write_json(args.json, report)
    print(f"wrote {args.json}")
    if args.plot:
        from .plots import plot_sensitivity

        plot_sensitivity(report, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
