"""tuning.cost: parts, finiteness on failed paths, and the gradient against CRN finite differences."""

import math

import pytest
import torch

import cfc_torch
from tuning.cost import PART_NAMES, CostWeights, cost, performance
from tuning.params import GainSpace


def _J(sc, space, theta, weights, *, t_final, paths, seed):
    res = cfc_torch.simulate(sc, space.to_gains(theta), t_final=t_final, n_paths=paths, seed=seed,
                             record_every=None, barrier_onset=weights.barrier_onset)
    return cost(res, weights), res


def test_gradient_matches_crn_finite_differences(ex1):
    # q0 = 0.1 switches the margin terms on early, so every part of the cost is exercised.
    w = CostWeights(barrier_onset=0.1)
    space = GainSpace(start=ex1.paper_gains, n=3)
    theta = space.to_theta().requires_grad_(True)
    cv, _ = _J(ex1, space, theta, w, t_final=0.3, paths=8, seed=3)
    assert cv.parts["barrier"] > 0 and cv.parts["peak"] > 0
    cv.total.backward()
    d = torch.randn(space.dim, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    d /= d.norm()
    h = 1e-6
    with torch.no_grad():
        plus, _ = _J(ex1, space, theta + h * d, w, t_final=0.3, paths=8, seed=3)  # same seed: common random numbers
        minus, _ = _J(ex1, space, theta - h * d, w, t_final=0.3, paths=8, seed=3)
    fd = float((plus.total - minus.total) / (2 * h))
    ad = float(theta.grad @ d)
    assert ad != 0.0
    assert fd == pytest.approx(ad, rel=1e-4)


def test_parts_sum_to_total_and_weights_scale(ex1):
    res = cfc_torch.simulate(ex1, ex1.paper_gains, t_final=0.2, n_paths=4, seed=1, record_every=None)
    cv = cost(res)
    assert set(cv.parts) == set(PART_NAMES)
    assert float(cv.total) == pytest.approx(sum(float(v) for v in cv.parts.values()))
    only_late = cost(res, CostWeights(tracking_late=1.0, tracking=0, effort=0, barrier=0, peak=0, failure=0,
                                      violation=0))
    T_late = res.late_duration
    assert float(only_late.total) == pytest.approx(float(res.int_e2_late.mean()) / T_late)
    perf = performance(res)
    w = CostWeights()
    assert float(perf) == pytest.approx(float(cv.parts["tracking_late"] + cv.parts["tracking"] + cv.parts["effort"]))
    assert w.barrier_onset == 0.8


def test_population_shapes(ex1):
    pop = cfc_torch.Gains.stack([ex1.paper_gains, cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1,
                                                                          zeta=20.0)])
    res = cfc_torch.simulate(ex1, pop, t_final=0.1, n_paths=3, seed=1, record_every=None)
    cv = cost(res)
    assert cv.total.shape == (2,) and cv.violation_fraction.shape == (2,)
    assert performance(res).shape == (2,)


def test_failed_paths_give_a_large_finite_penalty_with_a_gradient():
    # Amended example 2 with the paper's gains: the barrier K_2 is crossed within ~0.07 s on most paths.
    sc = cfc_torch.presets.paper_example_2(kc3_offset=4.5)
    space = GainSpace(start=sc.paper_gains, n=3)
    theta = space.to_theta().requires_grad_(True)
    cv, res = _J(sc, space, theta, CostWeights(), t_final=0.15, paths=8, seed=3)
    assert bool(res.failed.any())
    parts = cv.summary()
    assert math.isfinite(parts["cost"])
    assert parts["failure"] >= 10.0 * float(res.failed.double().mean())  # w_fail = 10 per failed path
    assert parts["peak"] > 0.5  # peak_xi >= 1 at the failure step
    cv.total.backward()
    assert torch.isfinite(theta.grad).all()
    assert float(theta.grad.abs().max()) > 0


def test_weights_are_validated():
    with pytest.raises(ValueError, match="barrier_onset"):
        CostWeights(barrier_onset=1.0)
    with pytest.raises(ValueError, match="peak"):
        CostWeights(peak=-1.0)
    with pytest.raises(ValueError, match="tracking"):
        CostWeights(tracking=math.nan)


def test_cost_refuses_a_result_simulated_with_another_barrier_onset(ex1):
    res = cfc_torch.simulate(ex1, ex1.paper_gains, t_final=0.05, n_paths=2, seed=1, record_every=None,
                             barrier_onset=0.6)
    assert res.barrier_onset == 0.6
    cost(res, CostWeights(barrier_onset=0.6))  # the same q0: accepted
    with pytest.raises(ValueError, match="q0 = 0.6"):
        cost(res, CostWeights(barrier_onset=0.8))


@pytest.mark.slow
def test_gradient_with_barrier_bounds_in_the_design_space(ex1):
    # kb's scales are differentiated like the gains: autodiff against a CRN central difference.
    from tuning.params import barrier_limits

    w = CostWeights(barrier_onset=0.1)
    space = GainSpace(start=ex1.paper_gains, n=3, tune=("c", "kb"), kb_base=cfc_torch.BarrierBounds.from_signal(ex1.kb),
                      kb_limit=barrier_limits(3, 1e-3))
    theta = space.to_theta().requires_grad_(True)
    cv, _ = _J(ex1, space, theta, w, t_final=0.3, paths=8, seed=3)
    cv.total.backward()
    assert theta.grad[3:].abs().min() > 0  # every kb scale moves the cost
    h = 1e-6
    e = torch.zeros(space.dim, dtype=torch.float64)
    e[4] = h
    with torch.no_grad():
        plus, _ = _J(ex1, space, theta + e, w, t_final=0.3, paths=8, seed=3)
        minus, _ = _J(ex1, space, theta - e, w, t_final=0.3, paths=8, seed=3)
    assert float((plus.total - minus.total) / (2 * h)) == pytest.approx(float(theta.grad[4]), rel=1e-4)
