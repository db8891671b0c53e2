"""Importance sampling of the Wiener increments for rare violations, the candidate measured against
the tail estimates in benchmarks/risk_calibration.py (docs/risk_calibration.md).

The simulation's noise is ε of shape (steps, paths, r), standard normal. The proposal shifts its
mean by μ_j in time window j (`window` steps each): ε' = ε + μ. With p the nominal density and
p_μ the shifted one, the likelihood ratio of a path is

    p(ε') / p_μ(ε') = exp(−Σ_k μ_k·ε'_k + ½ Σ_k |μ_k|²)          (Girsanov, discretised)

so mean(w · 1{violation}) is unbiased for P(violation) under any μ. A defensive mixture draws a
share α of the paths from p (μ = 0) and the rest from p_μ; every path then carries
w = 1 / (α + (1 − α) p_μ/p), at most 1/α. The shift is fitted by the cross-entropy method: from
paths drawn with the current μ, the elite set (worst ratio W at or above a level that rises to
the bound) gives the new μ_j as the weighted mean of ε' over the elite paths and window j's
steps. Multilevel splitting, the other candidate the literature offers, needs the simulation
restarted from stored states at arbitrary times, which the fused engine does not expose; it is
not measured.
"""

from __future__ import annotations

import math

import torch

__all__ = ["ce_update", "exponential_tail", "log_likelihood_ratio", "mixture_log_weight", "shift", "is_estimate"]


def shift(eps: torch.Tensor, mu: torch.Tensor, window: int) -> torch.Tensor:
    """ε + μ with μ_j added over window j's steps: eps (steps, M, r), mu (windows, r) -> (steps, M, r)."""
    steps = eps.shape[0]
    per_step = mu.repeat_interleave(window, dim=0)[:steps]  # (steps, r)
    return eps + per_step[:, None, :].to(eps.dtype)


def log_likelihood_ratio(eps_shifted: torch.Tensor, mu: torch.Tensor, window: int) -> torch.Tensor:
    """log p(ε')/p_μ(ε') per path: −Σ_k μ_k·ε'_k + ½ Σ_k |μ_k|², shape (M,) float64."""
    steps = eps_shifted.shape[0]
    m = mu.to(torch.float64).repeat_interleave(window, dim=0)[:steps]  # (steps, r)
    dot = torch.einsum("kmr,kr->m", eps_shifted.to(torch.float64), m)
    return -dot + 0.5 * float((m * m).sum())


def mixture_log_weight(eps_path: torch.Tensor, mu: torch.Tensor, window: int, alpha: float) -> torch.Tensor:
    """log w = −log(α + (1 − α) p_μ/p) per path, for paths drawn from the defensive mixture α p + (1 − α) p_μ."""
    log_ratio_mu = -log_likelihood_ratio(eps_path, mu, window)  # log p_μ/p
    if alpha <= 0.0:
        return -log_ratio_mu
    return -torch.logaddexp(torch.full_like(log_ratio_mu, math.log(alpha)), math.log1p(-alpha) + log_ratio_mu)


def ce_update(eps_path: torch.Tensor, log_w: torch.Tensor, elite: torch.Tensor, window: int) -> torch.Tensor:
    """The cross-entropy step for a Gaussian mean: μ_j = Σ_elite w ε'_(window j) / (Σ_elite w · steps_j), (windows, r)."""
    steps, _, r = eps_path.shape
    windows = math.ceil(steps / window)
    w = torch.where(elite, torch.exp(log_w - log_w[elite].max()), torch.zeros_like(log_w)) if bool(elite.any()) \
        else torch.zeros_like(log_w)
    if float(w.sum()) == 0.0:
        return torch.zeros(windows, r, dtype=torch.float64)
    pad = windows * window - steps
    e = torch.cat([eps_path.to(torch.float64), eps_path.new_zeros(pad, *eps_path.shape[1:]).double()]) if pad else \
        eps_path.to(torch.float64)
    per_window = e.reshape(windows, window, -1, r).sum(1)  # (windows, M, r)
    counts = torch.full((windows,), float(window), dtype=torch.float64)
    counts[-1] = window - pad
    return torch.einsum("jmr,m->jr", per_window, w) / (float(w.sum()) * counts[:, None])


def is_estimate(log_w: torch.Tensor, hit: torch.Tensor) -> tuple[float, float]:
    """(mean of w·1{hit}, its standard error) over the paths."""
    v = torch.where(hit, torch.exp(log_w), torch.zeros_like(log_w))
    n = v.numel()
    return float(v.mean()), float(v.std(unbiased=True) / math.sqrt(n)) if n > 1 else math.inf


def exponential_tail(top: list[float], n: int, *, k: int, level: float = 1.0) -> float:
    """Estimated P(R >= level) for a path's worst ratio R, from the largest ratios of n paths, with an
    exponential tail (the comparison of benchmarks/risk_calibration.py; cfc_torch.tail_exceedance
    fits the shape).

    Peaks-over-threshold with an exponential tail (the generalised Pareto family with shape
    0, the usual domain of attraction of maxima of diffusions): with u the (k+1)-th largest
    ratio and β the mean excess of the k largest over u,

        P(R >= level) ≈ (k / n) · exp(-(level - u) / β)      (level > u),

    and the empirical fraction of ratios >= level when more than k of them are. A few ratios
    beyond the bound enter the mean excess like any other, so candidates that each show one
    violating path are still ranked by the rest of their tail. The default k = n/25 comes from
    example 1 (8 gain sets, 3,000 paths of 30 s each, seeds outside every tuning role):
    with k = n/100 the estimates of one gain set on three batches of 1,000 paths spread over
    up to 6 decades (the top few paths are rare excursions, not an exponential tail); with
    n/25 within about one decade. Sets that violated on 1 and 3 of the 3,000 paths had
    estimates over 1e-4 on their clean batches; sets with none, 6e-7 to 8e-5. Good for
    ranking candidates, not a bound.

    Args:
        top: the largest per-path ratios (any order; at least k + 1 of them, or all n; when
            more than k reach the level, pass all of those, since their count is the answer).
        n: paths the ratios came from.
        k: exceedances used (default `tail_k(n)` = max(10, n // 25)).
        level: the bound, as a ratio (1: the constraint itself).

    Returns:
        the estimate in [0, 1].
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n = {n!r}: the number of paths must be an int >= 1")
    # A non-finite ratio (a diverged path) counts as beyond every bound; mapped before sorting,
    # since NaN has no place in a sort order.
    vals = sorted((v if math.isfinite(v) else math.inf for v in map(float, top)), reverse=True)
    if len(vals) > n:
        raise ValueError(f"tail_exceedance: {len(vals)} ratios for n = {n} paths; give at most n")
    k = min(k, len(vals) - 1)
    if k < 2:
        raise ValueError(f"tail_exceedance needs at least 3 ratios (got {len(vals)}); run more paths")
    u = vals[k]
    if u >= level:  # more than k paths at or beyond the bound: the empirical fraction says it
        return sum(v >= level for v in vals) / n
    beta = sum(v - u for v in vals[:k]) / k
    if beta <= 0.0:
        return 0.0
    return (k / n) * math.exp(-(level - u) / beta)
