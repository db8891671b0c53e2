"""The power of a claim: the most violations a verification allows, the probability that a fresh
verification passes at a given rate, and the posterior predictive pass probability after an
observed count, against exact sums (scipy.stats)."""

from __future__ import annotations

import math

import pytest
from scipy import stats

from cfc_torch import clopper_pearson_upper
from cfc_torch.stats import max_violations, pass_probability, pass_probability_at_rate


@pytest.mark.parametrize("n, level, conf", [(12000, 1e-3, 0.95), (3000, 1e-3, 0.95), (20000, 5e-4, 0.99),
                                            (500, 1e-2, 0.9)])
def test_max_violations_is_the_last_count_that_verifies(n, level, conf):
    k = max_violations(n, level, conf)
    assert clopper_pearson_upper(k, n, conf) <= level
    assert clopper_pearson_upper(k + 1, n, conf) > level
    assert k == max(j for j in range(0, 60) if stats.beta.ppf(conf, j + 1, n - j) <= level)


def test_too_few_paths_can_never_verify():
    assert max_violations(2000, 1e-3, 0.95) == -1  # 2,995 clean paths are the least for 1e-3
    assert pass_probability_at_rate(0.0, 2000, 1e-3) == 0.0
    assert pass_probability(0, 5000, 2000, 1e-3) == 0.0


@pytest.mark.parametrize("rate", [1e-5, 1e-4, 2e-4, 2.5e-4, 3e-4, 4.2e-4, 6e-4, 2e-3])
def test_pass_probability_at_rate_is_a_binomial_sum(rate):
    n, level = 12000, 1e-3
    assert pass_probability_at_rate(rate, n, level) == pytest.approx(stats.binom.cdf(6, n, rate), rel=1e-9, abs=1e-15)


def test_pass_probability_at_rate_falls_with_the_rate():
    values = [pass_probability_at_rate(r, 12000, 1e-3) for r in (1e-4, 2e-4, 3e-4, 4.2e-4, 6e-4)]
    assert values == sorted(values, reverse=True)
    assert values[0] > 0.999 and values[-1] < 0.5


@pytest.mark.parametrize("k, n, n_new", [(0, 12000, 12000), (5, 12000, 12000), (10, 24000, 12000), (3, 3000, 12000),
                                         (40, 50000, 3000)])
def test_posterior_predictive_is_a_beta_binomial_sum(k, n, n_new):
    level = 1e-3
    kmax = max_violations(n_new, level)
    want = 0.0 if kmax < 0 else stats.betabinom.cdf(kmax, n_new, k + 0.5, n - k + 0.5)
    assert pass_probability(k, n, n_new, level) == pytest.approx(want, rel=1e-9, abs=1e-15)


def test_posterior_predictive_is_the_rate_formula_averaged_over_the_posterior():
    """P(pass) = E_p[pass_probability_at_rate(p)] with p ~ Beta(k + 1/2, n - k + 1/2), by quadrature."""
    k, n, n_new, level = 5, 12000, 12000, 1e-3
    post = stats.beta(k + 0.5, n - k + 0.5)
    qs = [(i + 0.5) / 4000 for i in range(4000)]
    kmax = max_violations(n_new, level)
    avg = float(stats.binom.cdf(kmax, n_new, post.ppf(qs)).mean())
    assert pass_probability(k, n, n_new, level) == pytest.approx(avg, abs=2e-3)
    assert pass_probability_at_rate(float(post.ppf(0.5)), n_new, level) != pytest.approx(avg, abs=2e-3)


def test_more_evidence_of_a_low_rate_raises_the_pass_probability():
    assert pass_probability(0, 12000, 12000, 1e-3) > pass_probability(2, 12000, 12000, 1e-3) > \
        pass_probability(6, 12000, 12000, 1e-3)
    assert math.isclose(pass_probability(0, 10**7, 12000, 1e-3), 1.0, abs_tol=1e-9)


@pytest.mark.parametrize("bad", [dict(k=-1, n=10, n_new=5), dict(k=11, n=10, n_new=5), dict(k=0, n=10, n_new=0)])
def test_bad_counts_are_refused(bad):
    with pytest.raises(ValueError):
        pass_probability(level=1e-3, **bad)
