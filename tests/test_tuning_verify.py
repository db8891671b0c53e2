"""tuning.verify and tuning.seeds: statistics, disjoint seeds, counts, refusal of infeasible scenarios."""

import dataclasses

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
    assert seed_for(3, "verify", 0) == 3_500_000
    assert set(ROLES) == {"tune", "check", "verify"}
    with pytest.raises(SeedError):
        seed_for(0, "tune", 100_000)
    with pytest.raises(SeedError):
        role_range(-1, "tune")
    seeds = VerificationSettings(paths=2500, batch=1000, seed=7).seeds()
    lo, hi = role_range(7, "verify")
    assert len(seeds) == 3 and len(set(seeds)) == 3 and all(lo <= x < hi for x in seeds)


def test_counts_match_simulate_and_population_matches_single(ex1):
    s = VerificationSettings(paths=40, batch=20, t_final=0.25, seed=2)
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


def test_early_stop(ex1):
    # The paper's gains violate on many paths: once the bound cannot reach the level, stop.
    s = VerificationSettings(paths=300, batch=20, t_final=2.0, early_stop=True, seed=1)
    rep = verify(ex1, ex1.paper_gains, s)
    assert rep.violations > 0 and not rep.verified
    assert rep.early_stopped and rep.paths < 300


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
