"""Command filters: Levant's differentiator (eq. 13, explicit), its implicit (backward-Euler)
step, and the first-order low-pass option."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import brentq
from torch.autograd import gradcheck

import cfc_torch as ct
from cfc_torch.filters import signed_sqrt
from cfc_torch.gains import default_zeta_m

F64 = torch.float64


def _t64(*vals):
    return [torch.tensor(v, dtype=F64) for v in vals]


def _run_filter(filt, alpha: torch.Tensor, dt: float, zeta: float, zeta_m: float | None = None):
    """Run one filter alone on the input sequence alpha (steps,); return w_k, ẇ_k for k < steps."""
    z = torch.tensor(zeta, dtype=F64)
    zm = default_zeta_m(z) if zeta_m is None else torch.tensor(zeta_m, dtype=F64)
    w = torch.zeros(1, dtype=F64)
    z2 = torch.zeros(1, dtype=F64)
    ws, wds = [], []
    for k in range(alpha.shape[0]):
        a = alpha[k : k + 1]
        wd = filt.derivative(w, z2, a, z, zm)
        ws.append(w)
        wds.append(wd)
        w, z2 = filt.update(w, z2, a, wd, z, zm, dt)
    return torch.cat(ws), torch.cat(wds)


# ---------------------------------------------------------------- signed square root
def test_signed_sqrt_value_and_finite_gradient():
    e = torch.tensor([-4.0, -1e-6, 0.0, 1e-40, 2.25], dtype=F64, requires_grad=True)
    s = signed_sqrt(e)
    torch.testing.assert_close(s, torch.tensor([-2.0, -1e-3, 0.0, 0.0, 1.5], dtype=F64), rtol=1e-14, atol=1e-15)
    s.sum().backward()
    assert torch.isfinite(e.grad).all()
    assert float(e.grad[0]) == pytest.approx(0.25) and float(e.grad[4]) == pytest.approx(1 / 3)
    assert float(e.grad.max()) <= 1.0 / (2 * torch.finfo(F64).eps) * (1 + 1e-12)


# ---------------------------------------------------------------- explicit Levant filter
def test_levant_derivative_and_update_follow_eq13():
    f = ct.LevantFilter()
    w, z2, a, zeta, zm = _t64([0.3, -0.2], [0.1, 0.4], [1.0, -0.5], 20.0, 150.0)
    wd = f.derivative(w, z2, a, zeta, zm)
    want = -20.0 * torch.sign(w - a) * torch.sqrt((w - a).abs()) + z2
    torch.testing.assert_close(wd, want, rtol=0, atol=1e-14)
    w1, z21 = f.update(w, z2, a, wd, zeta, zm, 1e-3)
    torch.testing.assert_close(w1, w + 1e-3 * wd, rtol=0, atol=1e-15)
    torch.testing.assert_close(z21, z2 - 1e-3 * 150.0 * torch.sign(z2 - wd), rtol=0, atol=1e-15)


def test_levant_filter_differentiates_a_sine():
    """Run eq. (13) alone on α(t) = sin t, ζ = 20, ζ_m = 1.1 (ζ/1.5)², h = 1e-3."""
    dt, steps = 1e-3, 5000
    t = torch.arange(steps, dtype=F64) * dt
    w, wd = _run_filter(ct.LevantFilter(), torch.sin(t), dt, zeta=20.0)
    late = t >= 1.0  # after the transient
    err_w = (w - torch.sin(t))[late].abs().max()
    err_wd = (wd - torch.cos(t))[late]
    assert float(err_w) < 1e-3  # observed 2e-4
    # ẇ chatters at about ζ_m h; it still tracks cos t: bounded raw error, small on average
    zm = float(default_zeta_m(torch.tensor(20.0, dtype=F64)))
    assert float(err_wd.abs().max()) < 2.0 * zm * dt  # observed 0.29 against 0.39
    k = 50
    smooth = np.convolve(err_wd.numpy(), np.ones(k) / k, mode="valid")
    assert float(np.abs(smooth).max()) < 0.02  # observed 7.6e-3
    # and the transient really happened: at t = 0 the filter starts from w = 0, ẇ = 0
    assert float((wd - torch.cos(t))[0].abs()) == pytest.approx(1.0)


def test_levant_filter_with_small_gain_tracks_closer():
    # ζ = 5 (ζ_m = 12.2): less chattering, ẇ within 0.03 of cos t after the transient
    dt, steps = 1e-3, 4000
    t = torch.arange(steps, dtype=F64) * dt
    w, wd = _run_filter(ct.LevantFilter(), torch.sin(t), dt, zeta=5.0)
    late = t >= 1.5
    assert float((w - torch.sin(t))[late].abs().max()) < 1e-4
    assert float((wd - torch.cos(t))[late].abs().max()) < 0.03


# ---------------------------------------------------------------- implicit Levant filter
def _backward_euler_numeric(w, z2, f, h, l1, l2):
    """Solve x' = x + h(-l1 |x' - f|^½ sign(x' - f) + z'), z' ∈ z - h l2 Sign(x' - f) numerically.

    With e = x' - f the equation is g(e) = e + h l1 |e|^½ sign e + h² l2 Sign(e) + b = 0,
    b = f - x - h z: g is increasing with a jump of 2 h² l2 at 0, so either 0 ∈ g(0) (e = 0,
    Sign(0) = -b/(h² l2)) or a bracketed root exists on one side.
    """
    b = f - w - h * z2
    if abs(b) <= h * h * l2:
        s = -b / (h * h * l2)
        return f, z2 - h * l2 * s
    sgn = 1.0 if b < 0 else -1.0  # the root has e of sign -sign(b)

    def g(e):
        return e + h * l1 * math.sqrt(abs(e)) * math.copysign(1.0, e) + h * h * l2 * sgn + b

    lo, hi = (1e-300, abs(b) + 1.0) if sgn > 0 else (-abs(b) - 1.0, -1e-300)
    e = brentq(g, lo, hi, xtol=1e-15, rtol=1e-15, maxiter=500)
    return f + e, z2 - h * l2 * sgn


@pytest.mark.parametrize("h", [1e-3, 1e-2])
def test_implicit_filter_closed_form_matches_numerical_backward_euler(h, gen):
    filt = ct.ImplicitLevantFilter()
    n = 400
    w = torch.randn(n, generator=gen, dtype=F64)
    z2 = 3.0 * torch.randn(n, generator=gen, dtype=F64)
    f = w + torch.randn(n, generator=gen, dtype=F64) * torch.logspace(-8, 0, n, dtype=F64)  # near and far
    zeta = 1.0 + 30.0 * torch.rand(n, generator=gen, dtype=F64)
    zeta_m = 1.0 + 300.0 * torch.rand(n, generator=gen, dtype=F64)
    w1, z21 = filt.update(w, z2, f, None, zeta, zeta_m, h)
    inside = 0
    for j in range(n):
        wn, zn = _backward_euler_numeric(float(w[j]), float(z2[j]), float(f[j]), h, float(zeta[j]), float(zeta_m[j]))
        assert float(w1[j]) == pytest.approx(wn, abs=1e-12, rel=1e-12)
        assert float(z21[j]) == pytest.approx(zn, abs=1e-9, rel=1e-12)
        inside += wn == float(f[j])
    assert 0 < inside < n  # both branches of the closed form were exercised


def test_implicit_filter_output_is_a_fixed_point_of_backward_euler(gen):
    filt = ct.ImplicitLevantFilter()
    h = 1e-3
    n = 300
    w = torch.randn(n, generator=gen, dtype=F64)
    z2 = torch.randn(n, generator=gen, dtype=F64)
    f = w + torch.randn(n, generator=gen, dtype=F64) * torch.logspace(-9, 0, n, dtype=F64)
    zeta, zeta_m = torch.tensor(20.0, dtype=F64), torch.tensor(195.0, dtype=F64)
    w1, z21 = filt.update(w, z2, f, None, zeta, zeta_m, h)
    e = w1 - f
    # z-equation: z' = z - h ζ_m s with s = sign(e) off the sliding set, s ∈ [-1, 1] on it
    s = (z2 - z21) / (h * zeta_m)
    off = e != 0
    torch.testing.assert_close(s[off], torch.sign(e[off]), rtol=0, atol=1e-9)
    assert (s.abs() <= 1 + 1e-9).all()
    # x-equation, evaluated at the new point: w' = w + h(-ζ |w' - f|^½ sign + z')
    resid = w1 - (w + h * (-zeta * torch.sign(e) * e.abs().sqrt() + z21))
    assert float(resid.abs().max()) < 1e-13
    assert off.any() and (~off).any()


def test_implicit_filter_update_gradcheck():
    filt = ct.ImplicitLevantFilter()
    h = 1e-3
    # one point on each branch, away from the switch |b| = h² ζ_m
    w = torch.tensor([0.3, 0.3], dtype=F64, requires_grad=True)
    z2 = torch.tensor([0.5, 0.5], dtype=F64, requires_grad=True)
    f = torch.tensor([0.3006, 1.0], dtype=F64, requires_grad=True)  # b = 1e-4 (inside), b ≈ 0.7 (outside)
    zeta = torch.tensor(20.0, dtype=F64, requires_grad=True)
    zeta_m = torch.tensor(195.0, dtype=F64, requires_grad=True)

    def fn(w, z2, f, zeta, zeta_m):
        return filt.update(w, z2, f, None, zeta, zeta_m, h)

    assert gradcheck(fn, (w, z2, f, zeta, zeta_m), eps=1e-7, atol=1e-5, rtol=1e-3)


def test_implicit_filter_differentiates_a_sine_better_than_explicit():
    """NUMERICS.md: the implicit step chatters less (derivative error ~2e-3 vs ~8e-3)."""
    dt, steps = 1e-3, 3000
    t = torch.arange(steps, dtype=F64) * dt
    w, wd = _run_filter(ct.ImplicitLevantFilter(), torch.sin(t), dt, zeta=20.0)
    late = t >= 0.5
    assert float((w - torch.sin(t))[late].abs().max()) < 1.5 * dt  # one step of lag
    err = float((wd - torch.cos(t))[late].abs().max())
    assert err < 3e-3  # observed 1.5e-3 (a 1.5-step lag of cos t)
    _, wd_explicit = _run_filter(ct.LevantFilter(), torch.sin(t), dt, zeta=20.0)
    assert err < float((wd_explicit - torch.cos(t))[late].abs().max())


# ---------------------------------------------------------------- first-order filter
def test_first_order_filter_formula_and_exact_discrete_response():
    f = ct.FirstOrderFilter(tau=0.05)
    w, z2, a = _t64([0.0, 1.0], [0.7, -0.2], [1.0, 3.0])
    wd = f.derivative(w, z2, a, None, None)
    torch.testing.assert_close(wd, (a - w) / 0.05, rtol=0, atol=1e-13)
    w1, z21 = f.update(w, z2, a, wd, None, None, 1e-3)
    torch.testing.assert_close(w1, w + 1e-3 * (a - w) / 0.05, rtol=0, atol=1e-15)
    assert torch.equal(z21, z2)  # ζ_2 is carried unchanged
    # step response of explicit Euler: w_k = 1 - (1 - h/τ)^k
    dt, steps = 1e-3, 400
    ws, _ = _run_filter(f, torch.ones(steps, dtype=F64), dt, zeta=1.0)
    k = torch.arange(steps, dtype=F64)
    torch.testing.assert_close(ws, 1 - (1 - dt / 0.05) ** k, rtol=0, atol=1e-12)


def test_first_order_filter_tracks_the_continuous_solution_on_a_sine():
    tau, dt, steps = 0.2, 1e-3, 3000
    t = torch.arange(steps, dtype=F64) * dt
    w, wd = _run_filter(ct.FirstOrderFilter(tau=tau), torch.sin(t), dt, zeta=1.0)
    # τ ẇ = sin t - w, w(0) = 0
    exact = (torch.sin(t) - tau * torch.cos(t) + tau * torch.exp(-t / tau)) / (1 + tau**2)
    assert float((w - exact).abs().max()) < 2 * dt  # Euler, O(h)
    exact_rate = (torch.sin(t) - exact) / tau
    assert float((wd - exact_rate).abs().max()) < 2 * dt / tau


@pytest.mark.parametrize("tau", [0.0, -0.1, float("nan")])
def test_first_order_filter_rejects_bad_tau(tau):
    with pytest.raises(ct.ScenarioError, match=r"FirstOrderFilter\.tau"):
        ct.FirstOrderFilter(tau=tau)
