"""Binomial confidence bounds for violation probabilities (SPEC §6)."""

from __future__ import annotations

import math

__all__ = ["clopper_pearson_upper", "paths_needed"]


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p), summed in log space (exact enough for n <= 1e7)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    lp, lq = math.log(p), math.log1p(-p)
    lg_n = math.lgamma(n + 1)
    terms = [lg_n - math.lgamma(j + 1) - math.lgamma(n - j + 1) + j * lp + (n - j) * lq for j in range(k + 1)]
    m = max(terms)
    return min(1.0, math.exp(m) * sum(math.exp(t - m) for t in terms))


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound on p after k violations in n paths.

    The p with P(X <= k | p) = 1 - confidence (= beta.ppf(confidence, k+1, n-k)). For k = 0 it
    is 1 - (1 - confidence)^(1/n) ≈ 3/n at 95%.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n = {n!r}: the number of paths must be an int >= 1")
    if not (isinstance(k, int) and 0 <= k <= n):
        raise ValueError(f"k = {k!r}: the number of violating paths must be an int in [0, n = {n}]")
    if not (0.0 < confidence < 1.0):
        raise ValueError(f"confidence = {confidence!r}: give a level in (0, 1), e.g. 0.95")
    if k == n:
        return 1.0
    alpha = 1.0 - confidence
    if k == 0:
        return 1.0 - alpha ** (1.0 / n)
    lo, hi = k / n, 1.0
    for _ in range(200):  # bisection: the CDF falls monotonically in p
        mid = 0.5 * (lo + hi)
        if _binom_cdf(k, n, mid) > alpha:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-15:
            break
    return hi


def paths_needed(p_max: float, confidence: float = 0.95) -> int:
    """Smallest n such that 0 violations in n paths bound p <= p_max (e.g. 2,995 for 1e-3 at 95%)."""
    if not (0.0 < p_max < 1.0):
        raise ValueError(f"p_max = {p_max!r}: give a probability in (0, 1)")
    return math.ceil(math.log(1.0 - confidence) / math.log1p(-p_max))
