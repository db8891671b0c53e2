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

__all__ = ["ce_update", "log_likelihood_ratio", "mixture_log_weight", "shift", "is_estimate"]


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
