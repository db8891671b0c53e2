"""tuning.params: the unconstrained parameterisation stays inside the theory's region."""

import math

import pytest
import torch

import cfc_torch
from tuning.params import DEFAULT_BOX, GainSpace, ParamError, parse_tune


@pytest.fixture
def space():
    return GainSpace(start=cfc_torch.presets.paper_example_1().paper_gains, n=3)


def test_bounds_hold_for_any_theta(space):
    gen = torch.Generator().manual_seed(0)
    thetas = torch.cat([
        torch.randn(200, space.dim, generator=gen, dtype=torch.float64) * 30,
        torch.full((1, space.dim), 1e6, dtype=torch.float64),
        torch.full((1, space.dim), -1e6, dtype=torch.float64),
        torch.zeros(1, space.dim, dtype=torch.float64),
    ])
    g = space.to_gains(thetas)  # Gains validates finite and > 0 itself
    assert g.population == thetas.shape[0]
    for name in ("c", "a", "gamma", "sigma", "zeta"):
        lo, hi = space.bounds(name)
        val = getattr(g, name)
        assert torch.isfinite(val).all()
        assert (val >= lo).all() and (val <= hi).all(), name  # closed in floating point
    assert (g.c > 1.5).all()  # SPEC §3.3: c_i > 3/2


def test_round_trip_and_start(space):
    theta0 = space.to_theta()
    g0 = space.to_gains(theta0)
    assert torch.allclose(g0.c, torch.full((3,), 5.7, dtype=torch.float64), rtol=1e-12)
    assert torch.allclose(g0.zeta, torch.tensor(20.0, dtype=torch.float64), rtol=1e-12)
    assert g0.zeta_m is None  # tied to zeta by SPEC §3.5
    theta = torch.linspace(-3, 3, space.dim, dtype=torch.float64)
    assert torch.allclose(space.to_theta(space.to_gains(theta)), theta, atol=1e-9)


def test_log_scaled(space):
    # Inside the box a unit step in theta multiplies gain - floor by e.
    theta = space.to_theta().requires_grad_(True)
    g = space.to_gains(theta)
    torch.log(g.gamma[0]).backward()
    assert theta.grad[space.labels().index("gamma_1")].item() == pytest.approx(1.0, abs=0.02)
    # Gains spanning decades are reachable: gamma from 1e-2 to 1e6.
    lo, hi = DEFAULT_BOX["gamma"]
    assert lo <= 1e-2 and hi >= 1e6
    for gamma in (1.1e-2, 1.0, 9e5):
        start = cfc_torch.Gains(c=[5.7] * 3, a=[2.0] * 3, gamma=[gamma] * 3, sigma=[0.1] * 3, zeta=20.0)
        sp = GainSpace(start=start, n=3)
        assert torch.allclose(sp.to_gains(sp.to_theta()).gamma, start.gamma, rtol=1e-9)


def test_fixed_gains_keep_start_values():
    start = cfc_torch.Gains(c=[5.0, 4.0, 3.0], a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1, 0.2, 0.3], zeta=20.0,
                            zeta_m=150.0)
    sp = GainSpace(start=start, n=3, tune="c,zeta")
    assert sp.dim == 4 and sp.labels() == ["c_1", "c_2", "c_3", "zeta"]
    g = sp.to_gains(torch.zeros(2, 4, dtype=torch.float64))
    assert torch.equal(g.sigma, torch.tensor([[0.1, 0.2, 0.3]] * 2, dtype=torch.float64))
    assert torch.equal(g.zeta_m, torch.tensor([150.0, 150.0], dtype=torch.float64))
    assert not torch.allclose(g.c[0], start.c)


def test_sample_is_in_the_box(space):
    th = space.sample(500, torch.Generator().manual_seed(1))
    g = space.to_gains(th)
    lo, hi = space.bounds("gamma")
    assert (g.gamma > lo).all() and (g.gamma < hi).all()
    # log-uniform: the median of log10(gamma) sits mid-box
    mid = 0.5 * (math.log10(lo) + math.log10(hi))
    assert abs(float(torch.log10(g.gamma).median()) - mid) < 0.5


def test_errors():
    sc = cfc_torch.presets.paper_example_1()
    with pytest.raises(ParamError, match="unknown gain"):
        parse_tune("c,kappa")
    with pytest.raises(ParamError, match="names no gain"):
        parse_tune(" , ")
    bad = cfc_torch.Gains(c=[1.2] * 3, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=20.0)
    with pytest.raises(ParamError, match="c_min"):
        GainSpace(start=bad, n=3)
    GainSpace(start=bad, n=3, tune="a")  # a fixed c is not searched: allowed
    with pytest.raises(ParamError, match="box.gamma"):
        GainSpace(start=sc.paper_gains, n=3, box={"gamma": [10.0, 1.0]})
    with pytest.raises(ParamError, match="theta has shape"):
        GainSpace(start=sc.paper_gains, n=3).to_gains(torch.zeros(3))
