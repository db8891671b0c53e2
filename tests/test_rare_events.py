"""Rare-event estimators on closed-form cases: the mean shift's likelihood ratio, a tilted Gaussian
tail, Brownian motion against a constant barrier (the reflection principle), and the generalised
Pareto tail estimate (cfc_torch.tail_exceedance) on the same maxima."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
from scipy import stats

from cfc_torch import tail_exceedance

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import rare_events as R  # noqa: E402

F64 = torch.float64


def test_likelihood_ratio_is_the_density_ratio():
    g = torch.Generator().manual_seed(1)
    steps, M, r, window = 25, 6, 2, 10
    mu = torch.randn(3, r, generator=g, dtype=F64)
    eps = R.shift(torch.randn(steps, M, r, generator=g, dtype=F64), mu, window)
    per_step = mu.repeat_interleave(window, 0)[:steps]
    normal = torch.distributions.Normal(0.0, 1.0)
    want = (normal.log_prob(eps) - normal.log_prob(eps - per_step[:, None, :])).sum((0, 2))
    torch.testing.assert_close(R.log_likelihood_ratio(eps, mu, window), want, rtol=1e-12, atol=1e-12)


def test_the_weights_average_to_one_under_the_proposal():
    g = torch.Generator().manual_seed(2)
    mu = torch.full((1, 1), 0.3, dtype=F64)
    eps = R.shift(torch.randn(20, 20000, 1, generator=g, dtype=F64), mu, 20)
    w = torch.exp(R.log_likelihood_ratio(eps, mu, 20))
    assert float(w.mean()) == pytest.approx(1.0, abs=0.05)
    mix = torch.exp(R.mixture_log_weight(eps, mu, 20, alpha=0.2))
    assert float(mix.max()) <= 1 / 0.2 + 1e-12  # the defensive mixture bounds every weight


def _gaussian_tail(paths: int, mu_step: float, seed: int, K: int = 16, a: float = 3.0):
    """The event S = Σ_k ε_k / √K > a (P = 1 − Φ(a)) under a constant shift per step."""
    g = torch.Generator().manual_seed(seed)
    mu = torch.full((1, 1), mu_step, dtype=F64)
    eps = R.shift(torch.randn(K, paths, 1, generator=g, dtype=F64), mu, K)
    hit = eps.sum((0, 2)) / math.sqrt(K) > a
    return eps, hit, R.mixture_log_weight(eps, mu, K, alpha=0.0)


def test_a_tilted_gaussian_tail_is_estimated_without_bias():
    K, a = 16, 3.0
    truth = 1 - stats.norm.cdf(a)
    eps, hit, log_w = _gaussian_tail(4000, a / math.sqrt(K), seed=3, K=K, a=a)  # the exponential tilt
    est, se = R.is_estimate(log_w, hit)
    assert est == pytest.approx(truth, rel=4 * se / truth)
    assert se / truth < 0.05  # 4,000 tilted paths do what ~3e5 plain ones would
    plain_hits = int(_gaussian_tail(4000, 0.0, seed=3, K=K, a=a)[1].sum())
    assert plain_hits < 20


def test_cross_entropy_finds_the_tilt():
    K, a = 16, 3.0
    mu = 0.0
    for it in range(4):
        eps, hit, log_w = _gaussian_tail(4000, mu, seed=10 + it, K=K, a=a)
        S = eps.sum((0, 2)) / math.sqrt(K)
        level = min(a, float(torch.quantile(S, 0.9)))
        mu = float(R.ce_update(eps, log_w, S > level, K)[0, 0])
    # the mean of ε_k given S > a: E[S | S > a] / √K, the inverse Mills ratio
    want = stats.norm.pdf(a) / (1 - stats.norm.cdf(a)) / math.sqrt(K)
    assert mu == pytest.approx(want, rel=0.1)


def _brownian_max(paths: int, steps: int, seed: int, drift: float = 0.0):
    """max_k B(t_k) on [0, 1], with ε shifted by `drift` per step (√h·drift per step in B)."""
    g = torch.Generator().manual_seed(seed)
    mu = torch.full((1, 1), drift, dtype=F64)
    eps = R.shift(torch.randn(steps, paths, 1, generator=g, dtype=F64), mu, steps)
    B = torch.cumsum(eps[:, :, 0], 0) / math.sqrt(steps)
    return eps, B.max(0).values, mu


def test_brownian_motion_against_a_barrier_by_importance_sampling():
    """P(max_{t <= 1} B_t >= b) = 2 (1 − Φ(b)) (reflection principle); on a grid of step h the
    maximum is missed by about 0.5826 √h (Broadie, Glasserman & Kou), so the discrete-grid
    probability is that of the barrier b + 0.5826 √h."""
    steps, b = 400, 3.6
    h = 1.0 / steps
    truth = 2 * (1 - stats.norm.cdf(b + 0.5826 * math.sqrt(h)))
    eps, mx, mu = _brownian_max(4000, steps, seed=4, drift=b * math.sqrt(h))  # drift b over [0, 1]
    est, se = R.is_estimate(R.mixture_log_weight(eps, mu, steps, alpha=0.0), mx >= b)
    assert est == pytest.approx(truth, rel=max(0.1, 4 * se / truth))


@pytest.mark.parametrize("b", [3.2, 3.6])
def test_gpd_tail_of_brownian_maxima_is_near_the_reflection_principle(b):
    """cfc_torch.tail_exceedance (default k = n/10) from 3,000 plain paths: its median over 31
    batches lies within x 2 of the truth, 1.2e-3 and 2.7e-4 (measured x 0.85 and x 0.56: the max of
    B is half-normal, a light tail whose fitted shape goes negative and extrapolates low), while
    single batches scatter over a decade and more."""
    steps, n = 200, 3000
    truth = 2 * (1 - stats.norm.cdf(b + 0.5826 * math.sqrt(1.0 / steps)))
    ratios = []
    for seed in range(31):
        _, mx, _ = _brownian_max(n, steps, seed=100 + seed)
        ratios.append(tail_exceedance(sorted((mx / b).tolist(), reverse=True)[:600], n) / truth)
    assert 1 / 2 <= sorted(ratios)[15] <= 2, sorted(ratios)


def test_gpd_estimate_is_the_empirical_fraction_when_many_violate():
    top = [1.2] * 200 + [0.5] * 100
    assert tail_exceedance(top, 3000, k=120) == pytest.approx(200 / 3000)


def test_gpd_estimate_refuses_too_few_ratios():
    with pytest.raises(ValueError, match="at least 6 ratios"):
        tail_exceedance([0.9, 0.8, 0.7], 3)
