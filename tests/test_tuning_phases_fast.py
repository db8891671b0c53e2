"""tuning.optimise's phases on scripted checks: the start's check, backtracking after a failed
check, the frontier bracket and its bisection, and a resume in the middle of the bisection.

The checks are scripted (`check_entries` replaced), so these tests fix the algorithm's decisions
without the cost of real checks; the gradient steps are real (2 paths, 0.05 s, eager)."""

import pytest
import torch

import cfc_torch
from tuning import optimise
from tuning.checks import CheckEntry
from tuning.optimise import TunerSettings, tune
from tuning.params import GainSpace
from tuning.records import FrontierBracket, FrontierSkipped, StopReason
from tuning.verify import VerificationSettings

SAFE = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
SETTINGS = dict(iterations=2, paths=2, horizon=0.05, check_every=1, check_paths=4, lr=0.5, patience=None,
                zeroth_order=(), grad_clip=None, compile=False)
VERIFY = VerificationSettings(t_final=0.05, batch=4)


def _entry(passed: bool, score: float) -> CheckEntry:
    return CheckEntry(passed=passed, violations=0 if passed else 2, paths=4, score=score, rms_e_late=score,
                      peak=0.9 if passed else 1.1)


class Script:
    """Stands in for check_entries: the next scripted (passed, score) per call, and the gains it saw."""

    def __init__(self, outcomes):
        self.outcomes, self.seen = list(outcomes), []

    def __call__(self, scenario, candidates, **kw):
        (gains,) = candidates
        self.seen.append(gains)
        return [_entry(*self.outcomes.pop(0))]


def _run(monkeypatch, ex1, outcomes, **kw):
    script = Script(outcomes)
    monkeypatch.setattr(optimise, "check_entries", script)
    space = GainSpace(start=SAFE, n=3, tune="c")
    settings = TunerSettings(**{**SETTINGS, **kw.pop("settings", {})})
    res = tune(ex1, space, settings=settings, verification=VERIFY, **kw)
    return res, script, space


def test_a_failed_check_backtracks_and_the_frontier_bisects_towards_it(monkeypatch, ex1):
    # start passes (score 1.0); iteration 1 fails but tracks better (0.5): back to the start, half
    # the step; iteration 2 fails too (0.6). The bracket runs from the start to iteration 1 (the
    # failed iterate that tracks best); its checks pass, fail, pass: κ = 1/2, 3/4, 5/8.
    outcomes = [(True, 1.0), (False, 0.5), (False, 0.6), (True, 0.8), (False, 0.55), (True, 0.7)]
    saved = []
    res, script, space = _run(monkeypatch, ex1, outcomes, settings={"frontier_checks": 3},
                              checkpoint=saved.append)
    st = res.state
    assert not script.outcomes  # every scripted check was used, none more
    assert [r.backtracked_to for r in res.history] == [0, 0]
    assert st.lr_scale == pytest.approx(0.25)
    assert [f.iteration for f in st.failed] == [1, 2]
    assert isinstance(st.frontier, FrontierBracket)
    assert (str(st.frontier.safe), str(st.frontier.unsafe)) == ("start", "iteration 1")
    theta_s, theta_f = space.to_theta(), st.failed[0].theta
    assert [r.kappa for r in res.frontier] == [0.5, 0.75, 0.625]
    assert [r.check.passed for r in res.frontier] == [True, False, True]
    assert (st.frontier.lo, st.frontier.hi, st.frontier.done) == (0.625, 0.75, 3)
    for rec, gains in zip(res.frontier, script.seen[3:], strict=True):  # each check ran at its midpoint
        want = space.to_gains(theta_s + rec.kappa * (theta_f - theta_s))
        torch.testing.assert_close(gains.c, want.c, rtol=1e-12, atol=0)
    # the best passing check is the last frontier point (0.7 < 0.8 < 1.0): it is the result
    assert str(res.source).startswith("frontier check 3: κ = 0.625 from start")
    torch.testing.assert_close(res.gains.c, script.seen[5].c, rtol=0, atol=0)
    assert res.passed_check and res.start_passed_check
    assert res.stopped.reason is StopReason.COMPLETED

    # resumed from the checkpoint after the first frontier check: the same two checks remain
    first = next(s for s in saved if isinstance(s.frontier, FrontierBracket) and s.frontier.done == 1)
    again, script2, _ = _run(monkeypatch, ex1, outcomes[4:], settings={"frontier_checks": 3}, resume=first)
    assert [r.kappa for r in again.frontier] == [0.5, 0.75, 0.625] and not script2.outcomes
    assert again.source == res.source and torch.equal(again.gains.c, res.gains.c)


def test_without_backtracking_the_loop_goes_on_from_the_failed_iterate(monkeypatch, ex1):
    outcomes = [(True, 1.0), (False, 0.5), (True, 0.9)]
    res, _, space = _run(monkeypatch, ex1, outcomes, settings={"backtrack": None})
    assert [r.backtracked_to for r in res.history] == [None, None]
    assert res.state.lr_scale == 1.0
    # the failed check tightened the safety terms: the margin's onset down one step, μ up
    s = TunerSettings(**{**SETTINGS, "backtrack": None})
    fresh = optimise.TunerState.new(space, s, optimise.CostWeights())
    assert res.state.barrier_onset == pytest.approx(max(s.margin_floor, fresh.barrier_onset - s.margin_step))
    assert res.state.penalty_scale == pytest.approx(min(s.penalty_cap, fresh.penalty_scale * s.penalty_growth))
    assert res.state.barrier_onset < fresh.barrier_onset and res.state.penalty_scale > fresh.penalty_scale
    assert str(res.source) == "iteration 2"  # passing, and it scores better than the start


@pytest.mark.parametrize("outcomes, reason", [
    ([(False, 1.0), (False, 0.5), (False, 0.6)], "no iterate passed its check"),
    ([(True, 1.0), (False, 1.5), (True, 0.9)], "no failed iterate tracks better than the best passing one"),
])
def test_no_bracket_no_bisection(monkeypatch, ex1, outcomes, reason):
    res, script, _ = _run(monkeypatch, ex1, outcomes, settings={"frontier_checks": 2})
    assert isinstance(res.state.frontier, FrontierSkipped) and res.state.frontier.reason == reason
    assert res.frontier == [] and not script.outcomes  # no check was spent on a bisection


def test_a_given_start_check_is_not_run_again(monkeypatch, ex1):
    res, script, _ = _run(monkeypatch, ex1, [(True, 0.9)], settings={"iterations": 1},
                          start_check=_entry(True, 1.0))
    assert len(script.seen) == 1 and res.state.start_check.score == 1.0
    assert str(res.source) == "iteration 1"
