"""Statistics of violation probabilities (SPEC §6).

- `clopper_pearson_upper`, `paths_needed`: the binomial bound that *verification* claims.
- `tail_exceedance`: a peaks-over-threshold estimate of P(worst ratio >= 1) from the largest
  per-path ratios |x|/kc, |ξ|/kb. A heuristic for *selecting* candidates likely to pass a
  verification (it sees past the paths run, where the binomial count cannot); never a claim.
"""

from __future__ import annotations

import math

__all__ = ["clopper_pearson_upper", "paths_needed", "tail_exceedance", "tail_k"]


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


def tail_k(n: int) -> int:
    """Exceedances `tail_exceedance` uses by default for n paths: max(10, n // 25)."""
    return max(10, n // 25)


def tail_exceedance(top: list[float], n: int, *, k: int | None = None, level: float = 1.0) -> float:
    """Estimated P(R >= level) for a path's worst ratio R, from the largest ratios of n paths.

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
    k = tail_k(n) if k is None else k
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
