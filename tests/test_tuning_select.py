"""tuning.select: the held-out claim with the start as a fallback, family-wise at one level."""

import numpy as np
import pytest

import cfc_torch
from tuning.select import fixed_sequence, select_and_verify
from tuning.verify import VerificationSettings

SAFE = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
BRISK = cfc_torch.Gains.uniform(3, c=2.4, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)  # tracks better than SAFE
SLOW = cfc_torch.Gains.uniform(3, c=1.6, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)  # tracks worse than SAFE
HOT = cfc_torch.Gains.uniform(3, c=5.7, a=2.0, gamma=1.0, sigma=0.1, zeta=200.0)  # |x_3| > kc_3 within 0.3 s
VS = VerificationSettings(paths=14, batch=7, t_final=0.3, level=0.2, seed=4)  # 0 of 14 verifies (bound 0.19)


def _run(ex1, tuned, start, passed=True, source="iteration 5", refs=None):
    return select_and_verify(ex1, tuned, source=source, start=start, start_passed_check=passed,
                             references=refs or {}, verification=VS)


def test_the_start_replaces_tuned_gains_that_fail(ex1):
    out = _run(ex1, HOT, SAFE)
    assert not out.table["tuned"].verified and out.table["start"].verified
    assert out.gains is SAFE and str(out.source).startswith("start (fallback: tuned gains failed")
    assert out.report.verified and out.report.confidence_effective == pytest.approx(0.95)  # no Bonferroni


def test_verified_tuned_gains_are_returned_unless_the_start_tracks_better(ex1):
    better = _run(ex1, BRISK, SAFE)
    assert better.gains is BRISK and better.report.verified and str(better.source) == "iteration 5"
    worse = _run(ex1, SLOW, SAFE)
    assert worse.table["tuned"].verified
    assert worse.gains is SAFE and "scored worse" in str(worse.source)


def test_no_claim_for_the_tuned_gains_when_the_start_does_not_verify(ex1):
    # The sequence tests the start first; if it does not verify, it stops.
    out = _run(ex1, SAFE, HOT)
    assert not out.table["start"].verified and out.table["tuned"].verified
    assert out.gains is SAFE and not out.report.verified and "fixed-sequence" in out.report.reason


def test_without_a_passing_start_the_tuned_gains_are_the_one_claim(ex1):
    out = _run(ex1, HOT, SAFE, passed=False, refs={"paper": ex1.paper_gains})
    assert out.gains is HOT and not out.report.verified
    assert set(out.table) == {"tuned", "paper", "start"}
    one = _run(ex1, SAFE, SAFE, source="start")
    assert one.gains is SAFE and one.report.verified and str(one.source) == "start"


def test_fixed_sequence_keeps_the_family_wise_error_at_the_level():
    # Synthetic binomial counts, both designs exactly at the level (the least favourable unsafe
    # case) and the tuned design never scoring worse: the chance of returning a design called
    # verified must stay <= alpha. Testing the tuned design at alpha and, when it fails, the
    # start at alpha/2 (a Bonferroni second look) exceeds it: up to 1.5 alpha.
    rng = np.random.default_rng(0)
    n, level, alpha, trials = 12_000, 1e-3, 0.05, 40_000
    ok = {k: cfc_torch.clopper_pearson_upper(k, n, 1 - alpha) <= level for k in range(40)}
    ok_half = {k: cfc_torch.clopper_pearson_upper(k, n, 1 - alpha / 2) <= level for k in range(40)}
    k_t = rng.binomial(n, level, trials)
    k_s = rng.binomial(n, level, trials)
    errors = errors_second_look = 0
    for kt, ks in zip(k_t.tolist(), k_s.tolist(), strict=True):
        errors += fixed_sequence(ok.get(ks, False), ok.get(kt, False), tuned_worse=False)[1]
        errors_second_look += ok.get(kt, False) or ok_half.get(ks, False)
    se = np.sqrt(alpha * (1 - alpha) / trials)
    assert errors / trials <= alpha + 3 * se
    assert errors_second_look / trials > alpha + 5 * se


def test_choose_start_takes_the_gentle_gains_when_the_papers_violate(ex1):
    # The start choice of cfc-tune (--start auto) on one check batch: the paper's gains violate on
    # a few of 200 paths within 1.5 s, their gentle variant (every c_i = 1.6) on none, so the
    # gentle one is chosen. The command line's record of the choice
    # is tested in tests/test_cli.py::test_start_choice (slow).
    from tuning.checks import choose_start
    from tuning.params import gentle_start
    from tuning.settings import TunerSettings

    cands = {"paper": ex1.paper_gains, "gentle": gentle_start(ex1.paper_gains, 3)}
    s = TunerSettings(check_paths=200, compile=False)
    vs = VerificationSettings(t_final=1.5, batch=200, compile=False)
    name, entries = choose_start(ex1, cands, settings=s, verification=vs)
    assert name == "gentle" and entries["paper"].violations > 0 == entries["gentle"].violations
    assert entries["paper"].paths == entries["gentle"].paths == 200
