"""Statistics of violation probabilities (SPEC §6).

- `clopper_pearson_upper`, `paths_needed`: the binomial bound that *verification* claims.
- `tail_exceedance`: a peaks-over-threshold estimate of P(worst ratio >= 1) from the largest
  per-path ratios |x|/kc, |ξ|/kb (a generalised Pareto tail with a fitted shape). For
  *selecting* candidates likely to pass a verification (it sees past the paths run, where the
  binomial count cannot); never a claim.
- `pass_probability`, `pass_probability_at_rate`, `max_violations`: how likely a verification of
  n fresh paths passes.
"""

from __future__ import annotations

import functools
import math

import torch

__all__ = ["clopper_pearson_upper", "max_violations", "pass_probability", "pass_probability_at_rate", "paths_needed",
           "tail_exceedance", "tail_k"]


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


@functools.lru_cache(maxsize=256)
def max_violations(n: int, level: float, confidence: float = 0.95) -> int:
    """The most violating paths of n that still verify: the largest k with
    clopper_pearson_upper(k, n, confidence) <= level, or -1 if even k = 0 does not (n too small).

    E.g. 6 for n = 12,000 at level 1e-3 and 95 %; 0 for n = 3,000.
    """
    if clopper_pearson_upper(0, n, confidence) > level:
        return -1
    lo, hi = 0, n  # the bound grows with k: bisect for the last k at or under the level
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if clopper_pearson_upper(mid, n, confidence) <= level:
            lo = mid
        else:
            hi = mid - 1
    return lo


def pass_probability_at_rate(rate: float, n: int, level: float, confidence: float = 0.95) -> float:
    """The probability that a verification of n fresh paths passes when the true violation rate is `rate`.

    Passing means at most `max_violations(n, level, confidence)` violating paths; the count is
    Binomial(n, rate). E.g. 12,000 paths at 1e-3: rate 2e-4 -> 0.988, 4.2e-4 -> 0.756.
    """
    if not (0.0 <= rate <= 1.0):
        raise ValueError(f"rate = {rate!r}: give a probability in [0, 1]")
    kmax = max_violations(n, level, confidence)
    return 0.0 if kmax < 0 else _binom_cdf(kmax, n, rate)


def pass_probability(k: int, n: int, n_new: int, level: float, confidence: float = 0.95) -> float:
    """The estimated probability that a re-verification on n_new fresh paths passes, after k of n paths violated.

    The posterior predictive under the Jeffreys prior: the rate p ~ Beta(k + 1/2, n − k + 1/2)
    given the observed count, the new count X | p ~ Binomial(n_new, p), so X is beta-binomial
    and the answer is P(X <= max_violations(n_new, level, confidence)). It states how likely a
    claim is to survive someone else's run; it is an estimate, not part of the claim.
    """
    if not (isinstance(n, int) and n >= 1 and isinstance(k, int) and 0 <= k <= n):
        raise ValueError(f"k = {k!r}, n = {n!r}: give 0 <= k <= n with n >= 1")
    if not (isinstance(n_new, int) and n_new >= 1):
        raise ValueError(f"n_new = {n_new!r}: give the paths of the re-verification, an int >= 1")
    kmax = max_violations(n_new, level, confidence)
    if kmax < 0:
        return 0.0
    a, b, N = k + 0.5, n - k + 0.5, n_new
    # P(X = 0) = B(a, N + b) / B(a, b) = Π_{i<N} (b + i)/(a + b + i), summed as logs of numbers near 1
    # (a difference of lgammas of ~n loses digits when n is large); then the ratio of successive terms.
    log_p = math.fsum(math.log1p(-a / (a + b + i)) for i in range(N))
    total = 0.0
    for j in range(kmax + 1):
        total += math.exp(log_p)
        log_p += math.log((N - j) / (j + 1) * (j + a) / (N - j - 1 + b)) if j < N else 0.0
    return min(1.0, total)


def tail_exceedance(top: list[float], n: int, *, k: int | None = None, level: float = 1.0) -> float:
    """Estimated P(R >= level) for a path's worst ratio R: a generalised Pareto tail with a fitted shape.

    Peaks over threshold with u the (k+1)-th largest of the n ratios: the k exceedances
    y = R - u are fitted by maximum likelihood to the generalised Pareto law
    S(y) = P(Y > y) = (1 + ξ y/σ)^(-1/ξ) (ξ -> 0: exp(-y/σ)), shape ξ in [-0.5, 1] and scale σ,
    with the ratios at or beyond the level right-censored there (they count as "at least the
    level": how far past the bound a violating path goes says nothing about how likely the
    bound is reached), and

        P(R >= level) ≈ (k / n) · S(level - u).

    The fit is a grid search over (ξ, log σ) refined twice around the best point: deterministic,
    no optimiser. More than k ratios at or beyond the level: the empirical fraction. Non-finite
    ratios (failed paths) are beyond every level. An estimate for selection, never a claim.

    Args:
        top: the largest per-path ratios (at least k + 1 of them, any order).
        n: paths they came from.  k: exceedances (default `tail_k(n)`).  level: the bound.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n = {n!r}: the number of paths must be an int >= 1")
    vals = sorted((v if math.isfinite(v) else math.inf for v in map(float, top)), reverse=True)
    if len(vals) > n:
        raise ValueError(f"tail_exceedance: {len(vals)} ratios for n = {n} paths; give at most n")
    k = tail_k(n) if k is None else k
    k = min(k, len(vals) - 1)
    if k < 5:
        raise ValueError(f"tail_exceedance needs at least 6 ratios (got {len(vals)}); run more paths")
    u = vals[k]
    if u >= level:
        return sum(v >= level for v in vals) / n
    c = level - u
    y = torch.tensor([min(v, level) - u for v in vals[:k]], dtype=torch.float64)
    cens = torch.tensor([v >= level for v in vals[:k]])
    xi, sigma = _gpd_fit(y, cens, c)
    return (k / n) * _gpd_survival(c, xi, sigma)


def _gpd_survival(y: float, xi: float, sigma: float) -> float:
    if abs(xi) < 1e-9:
        return math.exp(-y / sigma)
    base = 1.0 + xi * y / sigma
    return 0.0 if base <= 0.0 else base ** (-1.0 / xi)


def _gpd_loglik(y: torch.Tensor, cens: torch.Tensor, xi: torch.Tensor, log_sigma: torch.Tensor) -> torch.Tensor:
    """Censored GPD log-likelihood on a grid: xi, log_sigma broadcast against each other; y, cens (k,)."""
    sigma = torch.exp(log_sigma)[..., None]
    x = xi[..., None]
    z = x * y / sigma
    base = 1.0 + z
    ok = (base > 0).all(-1)
    safe = torch.where(base > 0, base, torch.ones_like(base))
    small = x.abs() < 1e-9
    x_safe = torch.where(small, torch.ones_like(x), x)
    log_s = torch.where(small, -y / sigma, -torch.log(safe) / x_safe)  # log S(y)
    log_f = torch.where(small, -y / sigma, -(1.0 + 1.0 / x_safe) * torch.log(safe)) - torch.log(sigma)
    ll = torch.where(cens, log_s, log_f).sum(-1)
    return torch.where(ok, ll, torch.full_like(ll, -math.inf))


def _gpd_fit(y: torch.Tensor, cens: torch.Tensor, c: float) -> tuple[float, float]:
    """(ξ, σ) maximising the censored likelihood: a (ξ, log σ) grid, refined twice around its best point."""
    scale = float(y.mean()) if float(y.mean()) > 0 else max(c, 1e-12)
    xi_lo, xi_hi = -0.5, 1.0
    ls_lo, ls_hi = math.log(scale) - 6.0, math.log(scale) + 4.0
    best = (0.0, math.log(scale))
    for _ in range(3):
        xis = torch.linspace(xi_lo, xi_hi, 61, dtype=torch.float64)
        lss = torch.linspace(ls_lo, ls_hi, 61, dtype=torch.float64)
        ll = _gpd_loglik(y, cens, xis[:, None], lss[None, :])
        i = int(torch.argmax(ll))
        best = (float(xis[i // 61]), float(lss[i % 61]))
        dxi, dls = (xi_hi - xi_lo) / 60 * 3, (ls_hi - ls_lo) / 60 * 3
        xi_lo, xi_hi = max(-0.5, best[0] - dxi), min(1.0, best[0] + dxi)
        ls_lo, ls_hi = best[1] - dls, best[1] + dls
    return best[0], math.exp(best[1])


#: The scatter of the in-loop estimate: the standard deviation of log10(estimate / truth) over
#: 3,000-path check batches at a rate of 1.5e-4 (the widest of the designs with rates in
#: 1e-4 .. 1e-3) on ten batches of benchmarks/risk_calibration.py; twenty batches give 0.39 there
#: and 0.23 at 5e-4 (docs/risk_calibration.md).
TAIL_LOG10_SPREAD = 0.35


def tail_k(n: int) -> int:
    """Exceedances `tail_exceedance` uses by default for n paths: max(10, n // 10).

    Measured on example 1 (benchmarks/risk_calibration.py, docs/risk_calibration.md, 20 check
    batches of 3,000 paths per design): over rates 1e-4 to 1e-3 the median estimate is × 1.04 to
    × 1.30 of the truth, with the narrowest scatter of k = n/25, n/20, n/15 and n/10 where the
    tuner decides (0.39 decades at 1.5e-4, against 0.44-0.49 for the smaller k)."""
    return max(10, n // 10)
