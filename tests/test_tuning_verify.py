"""tuning.verify and tuning.seeds: statistics, disjoint seeds, counts, refusal of infeasible scenarios."""

import dataclasses
import math

import pytest

import cfc_torch
from tuning.seeds import ROLES, SeedError, role_range, seed_for
from tuning.verify import VerificationSettings, verify, verify_population

# scipy.stats.beta.ppf(0.95, k + 1, n - k), the one-sided 95% Clopper-Pearson upper bound.
KNOWN = [(0, 3000, 0.0009980790119965865), (1, 100, 0.046559811453538935), (5, 1000, 0.010484076911415651),
         (17, 100, 0.24401675622436267), (2941, 3000, 0.9843179634495456)]

SAFE = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)  # SPEC §7: c_i = 2 is safe


@pytest.mark.parametrize("k,n,expected", KNOWN)
def test_clopper_pearson_known_values(k, n, expected):
    assert cfc_torch.clopper_pearson_upper(k, n, 0.95) == pytest.approx(expected, rel=1e-9)


def test_clopper_pearson_against_scipy():
    beta = pytest.importorskip("scipy.stats").beta
    for k, n in [(0, 1), (0, 50), (3, 40), (10, 2_000), (99, 100)]:
        assert cfc_torch.clopper_pearson_upper(k, n, 0.99) == pytest.approx(beta.ppf(0.99, k + 1, n - k), rel=1e-9)


def test_default_request_is_zero_in_3000():
    s = VerificationSettings()
    assert s.paths == 3000 and s.level == 1e-3 and s.confidence == 0.95
    assert cfc_torch.paths_needed(s.level, s.confidence) == 2995 <= s.paths
    assert cfc_torch.clopper_pearson_upper(0, s.paths) <= s.level < cfc_torch.clopper_pearson_upper(1, s.paths)
    two = dataclasses.replace(s, looks=2)
    assert two.effective_confidence == pytest.approx(0.975)
    assert cfc_torch.clopper_pearson_upper(0, 3000, two.effective_confidence) == pytest.approx(0.0012288708038255115)


def test_seed_roles_are_disjoint_for_all_run_seeds():
    tune = [role_range(s, "tune") for s in range(50)]
    held = [role_range(s, r) for s in range(50) for r in ("check", "verify")]
    for lo, hi in tune:
        for lo2, hi2 in held:
            assert hi <= lo2 or hi2 <= lo
    # every (run seed, role, index) names its own noise seed, inside its role's range
    picks = [(s, r, i) for s in (0, 1, 7) for r in ROLES for i in (0, 1, 99_999)]
    drawn = [seed_for(*pick) for pick in picks]
    assert len(set(drawn)) == len(picks)
    assert all(role_range(s, r)[0] <= d < role_range(s, r)[1] for (s, r, _), d in zip(picks, drawn, strict=True))
    with pytest.raises(SeedError):
        seed_for(0, "tune", 100_000)
    with pytest.raises(SeedError):
        role_range(-1, "tune")
    seeds = VerificationSettings(paths=2500, batch=1000, seed=7).seeds()
    lo, hi = role_range(7, "verify")
    assert len(seeds) == 3 and len(set(seeds)) == 3 and all(lo <= x < hi for x in seeds)


def test_counts_match_simulate_and_population_matches_single(ex1):
    s = VerificationSettings(paths=40, batch=20, t_final=0.25, seed=2, precision="exact")  # float64 sums
    pop = verify_population(ex1, [ex1.paper_gains, SAFE], s)
    single = verify(ex1, ex1.paper_gains, s)
    assert pop[0].violations == single.violations and pop[0].paths == single.paths == 40
    assert pop[0].metrics["rms_e"] == pytest.approx(single.metrics["rms_e"], rel=1e-12)
    # the same counts directly from simulate on the recorded seeds
    k = 0
    e2 = 0.0
    for seed in single.seeds:
        r = cfc_torch.simulate(ex1, ex1.paper_gains, t_final=0.25, n_paths=20, seed=seed, record_every=None)
        k += int(r.violated.sum())
        e2 += float(r.int_e2.sum())
    assert k == single.violations
    assert single.metrics["rms_e"] == pytest.approx((e2 / (40 * 0.25)) ** 0.5, rel=1e-12)
    assert single.upper == pytest.approx(cfc_torch.clopper_pearson_upper(k, 40))
    assert single.role == "verify" and single.seeds == s.seeds()


def test_verified_only_when_the_bound_is_below_the_level(ex1):
    # 0 violations in 100 short paths: bound 0.0295 -- verified at level 0.05, not at the default 1e-3.
    loose = VerificationSettings(paths=100, batch=100, t_final=0.3, level=0.05)
    rep = verify(ex1, SAFE, loose)
    assert rep.violations == 0 and rep.verified
    assert rep.upper == pytest.approx(1 - 0.05 ** (1 / 100))
    strict = verify(ex1, SAFE, dataclasses.replace(loose, level=1e-3))
    assert not strict.verified and "2995" in strict.reason


@pytest.mark.slow
def test_early_stop(ex1):
    # The paper's gains violate on many paths: once the bound cannot reach the level, stop.
    s = VerificationSettings(paths=300, batch=20, t_final=2.0, early_stop=True, seed=1)
    rep = verify(ex1, ex1.paper_gains, s)
    assert rep.violations > 0 and not rep.verified
    assert rep.early_stopped and rep.paths < 300


@pytest.mark.slow
def test_infeasible_scenario_is_refused_unless_overridden(ex2):
    s = VerificationSettings(paths=2, batch=2, t_final=2.4)  # kc_3 = 2 + 2 sin 2t reaches 0 at 3π/4 = 2.36 s
    with pytest.raises(cfc_torch.InfeasibleScenarioError, match="kc_3"):
        verify(ex2, ex2.paper_gains, s)
    rep = verify(ex2, ex2.paper_gains, dataclasses.replace(s, allow_infeasible=True))
    assert not rep.verified and rep.warnings and "infeasible" in rep.reason


def test_settings_are_validated():
    with pytest.raises(ValueError, match="level"):
        VerificationSettings(level=0.0)
    with pytest.raises(ValueError, match="paths"):
        VerificationSettings(paths=0)
    with pytest.raises(ValueError, match="role"):
        VerificationSettings(role="tune")


def test_tail_exceedance_recovers_an_exponential_tail():
    # R = 0.5 + Exp(scale 0.05): P(R >= 1) = exp(-10) = 4.54e-5, ten times beyond 1/n for n = 2e4.
    torch = pytest.importorskip("torch")
    gen = torch.Generator().manual_seed(0)
    n = 20_000
    r = 0.5 + torch.empty(n, dtype=torch.float64).exponential_(1 / 0.05, generator=gen)
    r = r[r < 1.0][:n - 1].tolist() + [0.9]  # keep every ratio below the bound
    top = sorted(r, reverse=True)[:3000]
    est = cfc_torch.tail_exceedance(top, len(r))
    assert 4.54e-5 / 2 < est < 4.54e-5 * 2
    # the estimate falls as the tail moves away from the bound: shifted down by 3 scales, ~e^3 = 20
    assert est / 60 < cfc_torch.tail_exceedance([x - 0.15 for x in top], len(r)) < est / 7
    # one ratio beyond the bound (censored at it) raises the estimate but keeps it near the fit
    hit = cfc_torch.tail_exceedance([1.2] + top[:-1], len(r))
    assert est < hit < 1 / len(r)
    many = [1.5] * 2100 + top[:900]  # more than k = n/10 = 2,000 beyond the bound: the plain fraction
    assert cfc_torch.tail_exceedance(many, len(r)) == pytest.approx(2100 / len(r))


def test_tail_exceedance_fits_the_shape_of_a_pareto_tail():
    # R = 0.6 + GPD(shape 0.2, scale 0.05) above the 90 % quantile: P(R >= 1) = 0.1 (1 + 0.2·8)^(-5) = 8.4e-4.
    # An exponential tail would put it three times lower; the fitted shape finds it.
    torch = pytest.importorskip("torch")
    gen = torch.Generator().manual_seed(3)
    truth = 0.1 * (1 + 0.2 * 0.4 / 0.05) ** (-1 / 0.2)
    ratios = []
    for _ in range(15):
        U = torch.rand(3000, generator=gen, dtype=torch.float64)
        y = 0.05 / 0.2 * ((U / 0.1) ** (-0.2) - 1)
        R = torch.where(U < 0.1, 0.6 + y, 0.6 * U)
        ratios.append(cfc_torch.tail_exceedance(sorted(R.tolist(), reverse=True)[:600], 3000) / truth)
    assert 1 / 1.5 < sorted(ratios)[7] < 1.5, sorted(ratios)


def test_tail_exceedance_counts_a_nan_ratio_as_beyond_the_bound():
    top = [0.9 - 0.01 * i for i in range(30)]
    with_inf = cfc_torch.tail_exceedance([math.inf, *top[:-1]], 300, k=10)
    for at in (0, 5, 29):  # wherever the NaN sits in the input
        vals = top[:-1]
        vals.insert(at, math.nan)
        assert cfc_torch.tail_exceedance(vals, 300, k=10) == with_inf


def test_tail_exceedance_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 6"):
        cfc_torch.tail_exceedance([0.5, 0.4], 2)
    with pytest.raises(ValueError, match="at most n"):
        cfc_torch.tail_exceedance([0.5] * 5, 4)
    with pytest.raises(ValueError, match="n = 0"):
        cfc_torch.tail_exceedance([0.5] * 5, 0)


def test_report_tail_and_worst_ratios(ex1):
    s = VerificationSettings(paths=200, batch=100, t_final=0.5, seed=3, precision="exact")
    rep = verify(ex1, SAFE, s)
    res = [cfc_torch.simulate(ex1, SAFE, t_final=0.5, n_paths=100, seed=x, record_every=None) for x in rep.seeds]
    worst = sorted((max(a, b) for r in res for a, b in zip(r.peak_x.max(-1).values.tolist(),
                                                            r.peak_xi.max(-1).values.tolist())), reverse=True)
    assert rep.worst_ratios == pytest.approx(worst[:10], rel=1e-12)
    assert rep.tail_probability == pytest.approx(cfc_torch.tail_exceedance(worst[:21], 200, k=20), rel=1e-12)
    assert rep.tail_probability == pytest.approx(cfc_torch.tail_exceedance(worst, 200), rel=1e-12)
    small = verify(ex1, SAFE, dataclasses.replace(s, paths=50, batch=50))
    assert small.tail_probability is None  # too few paths to extrapolate


@pytest.mark.slow
def test_tracking_metrics_exclude_failed_paths(ex2):
    # Printed example 2: every path crosses a barrier within ~5 s; the tracking means are over the
    # paths that did not fail (none here): None, not the 0 of integrals that stopped early.
    s = VerificationSettings(paths=20, batch=20, t_final=6.0, allow_infeasible=True, precision="exact")
    rep = verify(ex2, ex2.paper_gains, s)
    assert rep.failed == 20 and rep.metrics["tracked_paths"] == 0
    assert rep.metrics["rms_e"] is None and rep.metrics["rms_e_late"] is None
    mixed = verify(ex2, ex2.paper_gains, dataclasses.replace(s, t_final=0.06, paths=200, batch=200))
    res = cfc_torch.simulate(ex2, ex2.paper_gains, t_final=0.06, n_paths=200, seed=mixed.seeds[0], record_every=None)
    ok = ~res.failed
    assert 0 < int(ok.sum()) < 200 and mixed.metrics["tracked_paths"] == int(ok.sum())
    assert mixed.metrics["rms_e"] == pytest.approx(float((res.int_e2[ok].mean() / 0.06) ** 0.5), rel=1e-12)


@pytest.mark.slow
def test_report_tail_is_the_plain_fraction_when_most_paths_violate(ex1):
    # The paper's gains break kc_3 on most paths within 3 s: more than k = n/25 violating paths,
    # so the estimate is their fraction over all paths (not over the k + 1 largest kept).
    rep = verify(ex1, ex1.paper_gains, VerificationSettings(paths=200, batch=200, t_final=3.0, seed=2))
    assert rep.violations > 200 // 25
    assert rep.tail_probability == pytest.approx(rep.violations / 200)
