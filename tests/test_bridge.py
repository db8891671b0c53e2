"""The Brownian-bridge estimate of between-step crossings against the reflection principle.

A user plant whose first state is a pure Brownian motion, dx_1 = s dW (its drift f_1 = -x_2
cancels the chain term, and h_1 = s), inside a constant bound |x_1| < b: the probability that
the continuous path leaves the bound on [0, T] is known in closed form, while a check at the
grid points only sees part of it. The bridge's per-step probabilities make the estimate
    P̂ = mean over paths of [violated at a step] + [not violated] (1 - Π_k (1 - p_k))
unbiased for it (exact per step for one bound; the two bounds' terms are added, which counts
the rare bridge that touches both twice). The second state is driven by the controller and
never comes near its (huge) bound, so it does not take part; the barriers sit beyond b, so a path
can only fail (and be frozen) after it has crossed b at a grid point.
"""

from __future__ import annotations

import math

import pytest
import torch

import cfc_torch as C

S, B, T, DT, PATHS = 1.0, 2.0, 1.0, 0.02, 10_000


def _exit_probability(b: float, s: float, t: float, terms: int = 50) -> float:
    """P(sup_{[0,t]} |s W| >= b), W a standard Brownian motion from 0 (the series for two bounds)."""
    q = (s * s * t) / (b * b)
    stay = 4.0 / math.pi * sum((-1) ** k / (2 * k + 1) * math.exp(-((2 * k + 1) ** 2) * math.pi**2 * q / 8)
                               for k in range(terms))
    return 1.0 - stay


def _scenario() -> C.Scenario:
    def drift(t, x):  # f_1 = -x_2 cancels the chain term: dx_1 = s dW
        _x1, x2 = x.T
        return torch.stack([-x2, -x2], dim=0).T

    def diffusion(t, x):
        x1, x2 = x.T
        return torch.stack([S + 0.0 * x1, 0.0 * x2], dim=0).T[..., None]

    return C.Scenario(
        plant=C.Plant(drift=drift, diffusion=diffusion, n=2, r=1, name="brownian"),
        reference=C.constant([0.0]),
        kc=C.constant([B, 1e3]),
        kb=C.constant([4.0, 4.0]),  # above kc_1: a path can only fail after it has left |x_1| < b
        dead_zone=C.DeadZone(c_r=0.1, c_l=-0.1, m_r=1.0, m_l=1.0),
        initial=C.InitialState(x=[0.0, 0.0], theta=[0.1, 0.1], r=[0.0, 0.0]),
        command_filter=C.FirstOrderFilter(tau=0.2),
        t_final=T, dt=DT, name="brownian-bridge-check",
    )


def test_the_closed_form_is_the_reflection_principle_for_a_far_second_bound():
    # Sanity of the reference itself: for b >> s sqrt(T) the lower bound hardly matters, and the
    # series tends to twice the one-sided 2 (1 - Phi(b / (s sqrt T))).
    one_sided = 2.0 * (1.0 - 0.5 * (1.0 + math.erf(B / (S * math.sqrt(T)) / math.sqrt(2.0))))
    assert _exit_probability(B, S, T) == pytest.approx(2.0 * one_sided, rel=2e-3)
    assert _exit_probability(B, S, T) < 2.0 * one_sided  # paths that leave through both bounds, counted once


def test_the_bridge_estimate_matches_the_closed_form_where_the_grid_misses_crossings():
    sc = _scenario()
    gains = C.Gains(c=[2.0, 2.0], a=[2.0, 2.0], gamma=[1.0, 1.0], sigma=[0.1, 0.1], zeta=20.0)
    with torch.no_grad():
        res = C.simulate(sc, gains, n_paths=PATHS, seed=7, record_every=None, brownian_bridge=True)
    # channel 2 takes no part, and no path is frozen before it is seen violating
    assert float(res.peak_x[:, 1].max()) < 0.5
    assert not bool((res.failed & ~(res.violated & (res.t_violated <= res.t_failed))).any())
    viol = res.violated.to(torch.float64)
    grid = float(viol.mean())
    bridged = float((viol + (1.0 - viol) * res.bridge_crossing).mean())
    exact = _exit_probability(B, S, T)  # 0.0909
    sd = math.sqrt(exact * (1.0 - exact) / PATHS)  # an upper bound on the estimate's standard deviation
    assert abs(bridged - exact) < 3.5 * sd, (bridged, exact, sd)
    # the grid alone misses a large part of the crossings at this step (Broadie-Glasserman: the
    # bound sits ~0.58 s sqrt(dt) further out): the comparison above can tell the two apart
    assert exact - grid > 3.5 * sd, (grid, exact, sd)
    # Result.metrics reports the same expectation, in paths: Σ over paths not seen violating
    extra = res.metrics()["bridge_expected_extra"]
    assert extra == pytest.approx(float(((1.0 - viol) * res.bridge_crossing).sum()), rel=1e-12)
    assert (grid * PATHS + extra) / PATHS == pytest.approx(bridged, rel=1e-12)
