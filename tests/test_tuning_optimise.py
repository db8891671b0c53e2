"""tuning.optimise: a tiny tune lowers the cost, resumes exactly, and never claims more than it checked."""

import dataclasses

import pytest
import torch

import cfc_torch
from tuning.cost import CostWeights, cost
from tuning.optimise import TunerSettings, TuningInterrupted, learning_rate, tune
from tuning.params import GainSpace
from tuning.records import FrontierBracket
from tuning.verify import VerificationSettings

SAFE = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
HOT = cfc_torch.Gains.uniform(3, c=5.7, a=2.0, gamma=1.0, sigma=0.1, zeta=200.0)  # |x_3| > kc_3 within 0.3 s


def _cost_at(sc, gains, settings, seed_index=0):
    from tuning.seeds import seed_for

    res = cfc_torch.simulate(sc, gains, t_final=settings.horizon, n_paths=settings.paths,
                             seed=seed_for(settings.seed, "tune", seed_index), record_every=None)
    return float(cost(res).total)


@pytest.mark.slow
def test_tiny_tune_lowers_the_cost(ex1):
    space = GainSpace(start=ex1.paper_gains, n=3, tune="c,zeta")
    s = TunerSettings(iterations=3, paths=8, horizon=0.25, noise="fixed", lr=0.2, check_every=0, check_paths=4,
                      patience=None)  # float32 minibatches (the default); the costs below are float64
    vs = VerificationSettings(t_final=0.25, batch=4)
    res = tune(ex1, space, settings=s, verification=vs)
    hist = res.history
    assert len(hist) == 3 and [h["iteration"] for h in hist] == list(range(1, 4))
    for key in ("cost", "tracking_late", "peak", "violation_fraction", "grad_norm", "c_1", "zeta", "lr"):
        assert key in hist[0]
    final = space.to_gains(res.state.theta)
    before = _cost_at(ex1, ex1.paper_gains, s)
    after = _cost_at(ex1, final, s)
    assert after < 0.8 * before
    assert "check_passed" in hist[-1]  # the last iterate is always checked


def _settings(**kw):
    base = dict(iterations=3, paths=4, horizon=0.1, check_every=2, check_paths=4, lr=0.2, patience=None)
    base.update(kw)
    return TunerSettings(**base)


@pytest.mark.slow
def test_resume_after_interruption_gives_the_same_result(ex1):
    space = GainSpace(start=ex1.paper_gains, n=3)
    vs = VerificationSettings(t_final=0.1, batch=4)
    s = _settings()
    full = tune(ex1, space, settings=s, verification=vs)

    saved = {}

    def stop_at_2(record, state):
        if record["iteration"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(TuningInterrupted) as exc:
        tune(ex1, space, settings=s, verification=vs, checkpoint=lambda st: saved.update(state=st), callback=stop_at_2)
    assert exc.value.iteration == 2 and saved["state"].iteration == 2
    resumed = tune(ex1, space, settings=s, verification=vs, resume=saved["state"])
    assert torch.equal(resumed.state.theta, full.state.theta)
    strip = [{k: v for k, v in h.items() if k != "wall_s"} for h in full.history]
    assert [{k: v for k, v in h.items() if k != "wall_s"} for h in resumed.history] == strip
    assert resumed.source == full.source

    with pytest.raises(ValueError, match="other settings"):
        tune(ex1, space, settings=dataclasses.replace(s, paths=7), verification=vs, resume=saved["state"])


def test_a_passing_start_is_kept_when_nothing_beats_it(ex1):
    # lr so small that iterates stay at the start's score; a passing start is the best from the outset.
    space = GainSpace(start=SAFE, n=3, tune="c")
    s = _settings(iterations=2, lr=1e-9, check_every=1, check_paths=8)
    res = tune(ex1, space, settings=s, verification=VerificationSettings(t_final=0.1, batch=8))
    assert res.start_passed_check and res.passed_check
    assert res.state.start_check.passed
    assert res.history[0]["best_verified_score"] is not None


def test_infeasible_is_refused(ex2):
    space = GainSpace(start=ex2.paper_gains, n=3)
    with pytest.raises(cfc_torch.InfeasibleScenarioError, match="infeasible"):
        tune(ex2, space, settings=_settings(), verification=VerificationSettings(t_final=3.0))


def test_learning_rate_schedule():
    s = TunerSettings(iterations=11, lr=0.1, lr_final=0.1, warmup=0)
    assert learning_rate(s, 0) == pytest.approx(0.1)
    assert learning_rate(s, 10) == pytest.approx(0.01)
    assert learning_rate(s, 5) == pytest.approx(0.055)
    w = TunerSettings(iterations=10, lr=0.1, warmup=4, lr_schedule="constant")
    assert [round(learning_rate(w, i), 6) for i in range(5)] == [0.025, 0.05, 0.075, 0.1, 0.1]


def test_settings_are_validated():
    with pytest.raises(ValueError, match="optimizer"):
        TunerSettings(optimizer="lbfgs")
    with pytest.raises(ValueError, match="paths"):
        TunerSettings(paths=0)
    with pytest.raises(ValueError, match="noise"):
        TunerSettings(noise="sometimes")
    assert CostWeights().failure == 10.0


def test_zeta_gradient_comes_from_crn_central_differences(ex1):
    # Autodiff ignores how the filter's sign() switches move (NUMERICS.md): the tuner replaces the
    # ζ entry of the gradient by a central difference of the same minibatch cost, same noise.
    space = GainSpace(start=ex1.paper_gains, n=3, tune="c,zeta")
    s = _settings(iterations=1, check_every=0, dtype="float64")
    res = tune(ex1, space, settings=s, verification=VerificationSettings(t_final=0.1, batch=4))
    rec = res.history[0]
    assert "grad_fd_zeta" in rec and "grad_autodiff_zeta" in rec and "grad_fd_c_1" not in rec
    from tuning.seeds import seed_for

    theta = space.to_theta()
    i = space.labels().index("zeta")
    h = s.fd_step
    vals = []
    for sign in (1.0, -1.0):
        th = theta.clone()
        th[i] += sign * h
        r = cfc_torch.simulate(ex1, space.to_gains(th), t_final=0.1, n_paths=4, seed=seed_for(0, "tune", 0),
                               record_every=None)
        vals.append(float(cost(r).total))
    assert rec["grad_fd_zeta"] == pytest.approx((vals[0] - vals[1]) / (2 * h), rel=1e-9)
    none = tune(ex1, space, settings=dataclasses.replace(s, zeroth_order=()),
                verification=VerificationSettings(t_final=0.1, batch=4))
    assert "grad_fd_zeta" not in none.history[0]
    assert none.history[0]["grad_norm"] != rec["grad_norm"]


@pytest.mark.slow
def test_failed_checks_widen_the_safety_margin(ex1):
    space = GainSpace(start=HOT, n=3, tune="c")
    s = _settings(iterations=2, horizon=0.3, check_every=1, zeroth_order=(), margin_step=0.1, margin_floor=0.65)
    res = tune(ex1, space, settings=s, verification=VerificationSettings(t_final=0.3, batch=4))
    assert [h["check_passed"] for h in res.history] == [False, False]
    assert [h["barrier_onset"] for h in res.history] == pytest.approx([0.8, 0.7])
    assert res.state.barrier_onset == pytest.approx(0.65)  # floored
    assert [h["penalty_scale"] for h in res.history] == [1.0, 2.0] and res.state.penalty_scale == 4.0
    assert not res.passed_check


def test_checks_require_a_small_extrapolated_tail(ex1):
    from tuning.checks import better, check_entry

    rep = dataclasses.replace(
        cfc_torch_report(ex1), violations=0, warnings=[], tail_probability=1e-4)
    w = CostWeights()
    assert not check_entry(rep, w, 3e-5).passed  # 0 violations, but the tail says ~1e-4
    assert check_entry(rep, w, None).passed and check_entry(rep, w, 2e-4).passed
    assert check_entry(dataclasses.replace(rep, tail_probability=None), w, 3e-5).passed  # too few paths to tell
    one = dataclasses.replace(rep, violations=1)  # a violating check path: the estimate decides, or the count
    assert check_entry(one, w, 2e-4).passed and not check_entry(one, w, None).passed
    assert not check_entry(dataclasses.replace(one, tail_probability=None), w, 2e-4).passed
    # among failing candidates the smaller tail is the safer one
    risky = check_entry(dataclasses.replace(rep, tail_probability=5e-4), w, 3e-5)
    safer = check_entry(rep, w, 3e-5)
    assert better(safer, risky) and not better(risky, safer)
    with pytest.raises(ValueError, match="check_tail_level"):
        TunerSettings(check_tail_level=0.0)


def cfc_torch_report(sc):
    from tuning.verify import verify

    return verify(sc, SAFE, VerificationSettings(paths=4, batch=4, t_final=0.05))


@pytest.mark.slow
def test_a_failed_check_backtracks_to_the_best_passing_iterate(ex1):
    # From a passing start, one huge step makes c aggressive enough to break kc_3 on the check
    # paths; the tuner then returns to the start with fresh optimiser moments and half the step.
    space = GainSpace(start=SAFE, n=3, tune="c")
    s = _settings(iterations=2, horizon=1.0, check_every=1, check_paths=8, lr=3.0, zeroth_order=(), grad_clip=None)
    vs = VerificationSettings(t_final=1.0, batch=8)
    res = tune(ex1, space, settings=s, verification=vs)
    h = res.history
    assert res.start_passed_check and not h[0]["check_passed"], h[0]
    assert h[0]["backtracked_to"] == 0 and h[1]["lr"] == pytest.approx(0.5 * learning_rate(s, 1))
    assert res.state.lr_scale == pytest.approx(0.5 if h[1]["check_passed"] else 0.25)
    off = tune(ex1, space, settings=dataclasses.replace(s, backtrack=None), verification=vs)
    assert "backtracked_to" not in off.history[0] and off.history[1]["lr"] == pytest.approx(learning_rate(s, 1))
    # without backtracking the second step starts from the failed iterate, with it from the start
    assert off.history[0]["c_1"] == pytest.approx(h[0]["c_1"])
    start_c = float(SAFE.c[0])
    assert abs(h[1]["c_1"] - start_c) < abs(off.history[1]["c_1"] - start_c)


@pytest.mark.slow
def test_risk_constraint_follows_the_checks(ex1):
    # From gains that break kc_3 every check fails: ρ̄ is set below the minibatch CVaR since the
    # last check (minus target_step), μ doubles, and from the second check on λ moves by
    # μ (CVaR - ρ̄), the method of multipliers.
    from tuning.settings import RiskConstraint

    risk = RiskConstraint(beta=0.75, target_step=0.1, target_floor=0.2, penalty=2.0)
    space = GainSpace(start=HOT, n=3, tune="c")
    s = _settings(iterations=3, horizon=0.3, check_every=1, zeroth_order=(), risk=risk)
    res = tune(ex1, space, settings=s, verification=VerificationSettings(t_final=0.3, batch=4))
    h = res.history
    assert [r["check_passed"] for r in h] == [False] * 3
    assert h[0]["risk_target"] is None and h[0]["risk"] == 0  # no level before the first check
    assert h[1]["risk_target"] == pytest.approx(max(0.2, h[0]["cvar"] - 0.1))
    assert h[2]["risk_target"] == pytest.approx(max(0.2, min(h[1]["risk_target"], h[1]["cvar"] - 0.1)))
    assert [r["risk_penalty"] for r in h] == [2.0, 4.0, 8.0]
    assert h[1]["risk_multiplier"] == 0.0
    assert h[2]["risk_multiplier"] == pytest.approx(max(0.0, 4.0 * (h[1]["cvar"] - h[1]["risk_target"])))
    assert h[0]["barrier"] == 0 and h[0]["peak"] == 0  # the loss is tracking + ψ, no margin terms


def test_risk_target_ratchets_to_the_best_passing_design():
    from tuning.checks import CheckEntry
    from tuning.gradient import RiskState
    from tuning.optimise import TunerState, _Loop
    from tuning.records import IterationRecord
    from tuning.settings import RiskConstraint

    rc = RiskConstraint(allowance=0.05, target_step=0.1, penalty=3.0)
    entry = CheckEntry(passed=True, violations=0, paths=10, score=0.1, rms_e_late=0.3, peak=0.6)

    def record(i, cvar, check=None):
        return IterationRecord(iteration=i, columns={"cvar": cvar}, check=check)

    state = TunerState(theta=torch.zeros(1), settings={}, weights={}, tune=[], barrier_onset=0.8,
                       risk=RiskState(target=0.6, multiplier=1.0, penalty=3.0),
                       history=[record(1, 0.4, entry), record(2, 0.5), record(3, 0.7)])
    loop = _Loop(None, None, TunerSettings(risk=rc), CostWeights(), VerificationSettings(), state, torch.zeros(1))
    loop.adapt_risk(entry, record(4, 0.6), best_now=True)  # mean CVaR since the last check: 0.6
    assert state.risk == RiskState(target=pytest.approx(0.65), multiplier=pytest.approx(1.0), penalty=3.0)
    state.history.append(record(4, 0.6, entry))
    loop.adapt_risk(dataclasses.replace(entry, passed=False), record(5, 0.9), best_now=False)
    # λ: 1 + 3 (0.9 - ρ̄ 0.65); ρ̄: min(0.65, 0.9 - 0.1); μ doubles
    assert state.risk.multiplier == pytest.approx(1.75) and state.risk.target == pytest.approx(0.65)
    assert state.risk.penalty == 6.0
    state.history.append(record(5, 0.9, dataclasses.replace(entry, passed=False)))
    loop.adapt_risk(dataclasses.replace(entry, passed=False), record(6, 0.7), best_now=False)
    assert state.risk.target == pytest.approx(0.6)  # min(0.65, 0.7 - 0.1)


def test_risk_constraint_is_validated():
    from tuning.settings import RiskConstraint

    with pytest.raises(ValueError, match="beta"):
        RiskConstraint(beta=1.0)
    assert TunerSettings(risk={"beta": 0.8}).risk == RiskConstraint(beta=0.8)
    with pytest.raises(ValueError, match="target"):
        RiskConstraint(target=0.1)  # below target_floor


@pytest.mark.slow
def test_frontier_bisection_between_the_passing_and_the_failed_iterate(ex1):
    # The start passes, the one huge step fails: the bracket is [start, iteration 1], and three
    # checks bisect it in θ, each midpoint moving the end its check says.
    space = GainSpace(start=SAFE, n=3, tune="c")
    s = _settings(iterations=1, horizon=1.0, check_every=1, check_paths=8, lr=3.0, zeroth_order=(), grad_clip=None,
                  frontier_checks=3)
    vs = VerificationSettings(t_final=1.0, batch=8)
    saved = []
    res = tune(ex1, space, settings=s, verification=vs, checkpoint=lambda st: saved.append(st))
    st = res.state
    assert res.start_passed_check and not res.history[0]["check_passed"]
    assert str(st.frontier.safe) == "start" and str(st.frontier.unsafe) == "iteration 1"
    theta_p, theta_f = space.to_theta(), st.failed[0].theta
    assert torch.equal(st.frontier.theta_unsafe, theta_f)
    lo, hi = 0.0, 1.0
    for rec in res.frontier:
        kappa = 0.5 * (lo + hi)
        assert rec["kappa"] == kappa
        assert rec["c_1"] == pytest.approx(space.describe(theta_p + kappa * (theta_f - theta_p))["c_1"], rel=1e-12)
        lo, hi = (kappa, hi) if rec["check_passed"] else (lo, kappa)
    assert len(res.frontier) == 3 and (st.frontier.lo, st.frontier.hi) == (lo, hi)
    passing = [r for r in res.frontier if r["check_passed"]]
    assert any(not r["check_passed"] for r in res.frontier) or lo == 0.875
    if passing and min(r["check_score"] for r in passing) < st.start_check.score:
        best = min(passing, key=lambda r: r["check_score"])
        assert str(res.source).startswith(f"frontier check {best['check']}: κ = {best['kappa']:g} from start")
        assert float(res.gains.c[0]) == pytest.approx(best["c_1"], rel=1e-12)
    else:
        assert str(res.source) == "start"
    # resumed after the first frontier check: the same bisection and the same result
    first = next(d for d in saved if isinstance(d.frontier, FrontierBracket) and d.frontier.done == 1)
    again = tune(ex1, space, settings=s, verification=vs, resume=first)
    assert [(r["kappa"], r["check_passed"]) for r in again.frontier] == [(r["kappa"], r["check_passed"])
                                                                        for r in res.frontier]
    assert again.source == res.source and torch.equal(again.state.best.theta, st.best.theta)


@pytest.mark.slow
def test_no_frontier_bisection_without_a_bracket(ex1):
    # every check passes (tiny steps): nothing failed, so there is no unsafe end to bisect towards
    space = GainSpace(start=SAFE, n=3, tune="c")
    s = _settings(iterations=1, horizon=0.5, check_every=1, check_paths=4, lr=1e-3, zeroth_order=(), frontier_checks=2)
    res = tune(ex1, space, settings=s, verification=VerificationSettings(t_final=0.5, batch=4))
    assert res.history[0]["check_passed"]
    assert res.state.frontier.to_dict() == {"skipped": "no failed iterate tracks better than the best passing one"}
    assert res.frontier == []
    with pytest.raises(ValueError, match="frontier_checks = -1"):
        TunerSettings(frontier_checks=-1)


def test_a_non_finite_gradient_skips_the_step_and_says_what_to_do(ex1, monkeypatch):
    import warnings

    import tuning.optimise as opt

    real = opt.minibatch_gradient

    def nan_for_c(*args, **kw):
        mg = real(*args, **kw)
        return dataclasses.replace(mg, grad=torch.where(torch.arange(mg.grad.numel()) < 3, torch.nan, mg.grad))

    monkeypatch.setattr(opt, "minibatch_gradient", nan_for_c)
    space = GainSpace(start=SAFE, n=3, tune="c,zeta")
    s = _settings(iterations=2, horizon=0.1, check_every=0, check_paths=4, zeroth_order=("zeta", "zeta_m"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = tune(ex1, space, settings=s, verification=VerificationSettings(t_final=0.1, batch=4))
    ours = [w for w in caught if issubclass(w.category, opt.TuningWarning)]
    assert len(ours) == 1  # once per run, not once per skipped step
    msg = str(ours[0].message)
    assert "iteration 1: the minibatch gradient of c is not finite" in msg and "--zeroth-order zeta,zeta_m,c" in msg
    assert [h["step_skipped"] for h in res.history] == [True, True]
    assert torch.equal(res.state.theta, space.to_theta())


def test_adam_eps_scales_the_steps_of_small_gradient_entries(ex1):
    """Adam's first step is lr·g/(|g| + ε): about lr for every entry at torch's ε; once ε exceeds
    the gradients, smaller and in proportion to |g| (the same ratios at two large ε)."""
    space = GainSpace(start=SAFE, n=3, tune="c")
    steps = {}
    for eps in (1e-8, 1.0, 10.0):
        s = _settings(iterations=1, check_every=0, lr=0.2, noise="fixed", adam_eps=eps, lr_schedule="constant")
        res = tune(ex1, space, settings=s, verification=VerificationSettings(t_final=0.1, batch=4))
        steps[eps] = (res.state.theta - space.to_theta()).abs()
    assert torch.allclose(steps[1e-8], torch.full_like(steps[1e-8], 0.2), rtol=1e-2)
    assert float(steps[1.0].max()) < 1e-3 and float(steps[1.0].max() / steps[1.0].min()) > 2.0
    assert torch.allclose(steps[10.0] * 10.0, steps[1.0], rtol=1e-3)  # ≈ lr·g/ε
    with pytest.raises(ValueError, match="adam_eps"):
        TunerSettings(adam_eps=0.0)
