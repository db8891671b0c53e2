"""Strong convergence of the Euler-Maruyama plant step on linear SDEs with known solutions,
measured on nested dt grids that share one Brownian path (diffrax test_sde1.py style).

The plant is built so that x_1 obeys a linear SDE by itself: the drift cancels the chain term
x_2 (f_1 = λ x_1 - x_2), x_2 and x_3 stay at 0, and the dead zone's band is so wide that u = 0
always. The controller still runs beside the plant; its bounds and gains are chosen so that it
never fails (kb_1 huge, c tiny), which the tests check.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import cfc_torch as ct
from cfc_torch.noise import make_noise

F64 = torch.float64
T = 1.0
N_FINE = 2**12
LEVELS = (4, 5, 6, 7, 8)  # dt = 1/16 .. 1/256
PATHS = 400


def _scenario(kind: str, lam: float, s: float, x0: float) -> ct.Scenario:
    def drift(t, x):
        x1, x2, x3 = x.unbind(-1)
        lin = lam * x1
        return torch.stack([lin - x2, -x3 + 0.0 * x2, 0.0 * x3], -1)

    def diffusion(t, x):
        x1, x2, x3 = x.unbind(-1)
        h1 = s * x1 if kind == "gbm" else s + 0.0 * x1
        return torch.stack([h1, 0.0 * x2, 0.0 * x3], -1)[..., None]

    return ct.Scenario(
        plant=ct.Plant(drift=drift, diffusion=diffusion, n=3, r=1, name=f"linear-{kind}"),
        reference=ct.constant([0.0]),
        kc=ct.constant([1e6] * 3),
        kb=ct.constant([1e3, 1.0, 1.0]),
        dead_zone=ct.DeadZone(c_r=1e12, c_l=-1e12, m_r=1.0, m_l=1.0),
        initial=ct.InitialState(x=[x0, 0.0, 0.0], theta=[0.0] * 3, r=[0.0] * 3),
        command_filter=ct.FirstOrderFilter(tau=1.0),
        t_final=T,
        dt=1 / 16,
        name=f"linear-{kind}",
    )


GAINS = ct.Gains.uniform(3, c=1e-3, a=1.0, gamma=1.0, sigma=1.0, zeta=1.0)


def _coarse_noise(eps_fine: torch.Tensor, steps: int) -> torch.Tensor:
    """Sum the fine increments in blocks: ε_coarse = Σ ε_fine / sqrt(ratio) (same Brownian path)."""
    ratio = eps_fine.shape[0] // steps
    return eps_fine.reshape(steps, ratio, *eps_fine.shape[1:]).sum(1) / math.sqrt(ratio)


def _strong_errors(sc: ct.Scenario, exact: torch.Tensor, eps_fine: torch.Tensor):
    errors = []
    for level in LEVELS:
        steps = 2**level
        res = ct.simulate(sc, GAINS, t_final=T, dt=T / steps, noise=_coarse_noise(eps_fine, steps))
        assert not bool(res.failed.any()) and not bool(res.violated.any())
        assert float(res.max_abs_u.max()) == 0.0  # the dead zone swallowed every v: u = 0
        errors.append(float((res.x[-1, :, 0] - exact).abs().mean()))
    dts = np.array([T / 2**level for level in LEVELS])
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    return np.array(errors), slope


def test_coarse_noise_is_the_same_brownian_path():
    eps = make_noise(64, 3, 1, seed=1)
    coarse = _coarse_noise(eps, 8)
    # W(T) agrees on both grids
    torch.testing.assert_close(coarse.sum(0) * math.sqrt(T / 8), eps.sum(0) * math.sqrt(T / 64), rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(coarse[0], eps[:8].sum(0) / math.sqrt(8))


def test_geometric_brownian_motion_strong_order_one_half():
    """dx = μ x dt + s x dW: x(T) = x0 exp((μ - s²/2) T + s W(T)); EM has strong order 1/2."""
    mu, s, x0 = 0.5, 0.6, 0.5
    eps = make_noise(N_FINE, PATHS, 1, seed=123)
    W_T = eps.sum(0)[:, 0] * math.sqrt(T / N_FINE)
    exact = x0 * torch.exp((mu - 0.5 * s * s) * T + s * W_T)
    errors, slope = _strong_errors(_scenario("gbm", mu, s, x0), exact, eps)
    assert 0.35 < slope < 0.7, (slope, errors)  # observed 0.47
    assert errors[-1] < 0.4 * errors[0]  # 16x finer: ~4x smaller error
    assert errors[-1] < 0.02


def test_ornstein_uhlenbeck_additive_noise_strong_order_one():
    """dx = -λ x dt + s dW (additive noise): EM has strong order 1.

    Reference: x(T) = e^{-λT} x0 + s ∫ e^{-λ(T-t)} dW on the 4,096-step grid (midpoint weights,
    error ~λ s dt_fine, far below the coarsest grid's)."""
    lam, s, x0 = 1.5, 0.8, 0.3
    eps = make_noise(N_FINE, PATHS, 1, seed=321)
    dt_f = T / N_FINE
    t_mid = (torch.arange(N_FINE, dtype=F64) + 0.5) * dt_f
    dW = eps[:, :, 0] * math.sqrt(dt_f)
    exact = math.exp(-lam * T) * x0 + s * (torch.exp(-lam * (T - t_mid))[:, None] * dW).sum(0)
    errors, slope = _strong_errors(_scenario("ou", -lam, s, x0), exact, eps)
    assert 0.8 < slope < 1.2, (slope, errors)  # observed 1.00
    assert errors[-1] < 0.1 * errors[0]


def test_noise_free_linear_ode_is_first_order():
    """ε = 0: x_1' = μ x_1, Euler x_N = x0 (1 + μ h)^N exactly, and |x_N - x0 e^{μT}| = O(h)."""
    mu, x0 = 0.5, 0.5
    sc = _scenario("gbm", mu, 0.6, x0)
    errs = []
    for level in (3, 4, 5, 6):
        steps = 2**level
        res = ct.simulate(sc, GAINS, t_final=T, dt=T / steps, noise=torch.zeros(steps, 1, 1, dtype=F64))
        xN = float(res.x[-1, 0, 0])
        assert xN == pytest.approx(x0 * (1 + mu * T / steps) ** steps, rel=1e-13)
        errs.append(abs(xN - x0 * math.exp(mu * T)))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 1.8) & (ratios < 2.2)), ratios
