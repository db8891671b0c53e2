"""Gradients through the closed loop (float64): gradcheck on the one-step map and on 0.2 s
rollouts with respect to every gain (fast mode in the fast suite, full mode marked slow), a
directional finite-difference check with common random numbers on 0.5 s (fast) and 2 s (slow)
rollouts, and NaN-safety of gradients when a path fails."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.autograd import gradcheck

import cfc_torch as ct
from cfc_torch.noise import make_noise

F64 = torch.float64
TOL = dict(eps=1e-6, atol=1e-5, rtol=1e-3)  # NUMERICS.md "Gradient checks that work"
GAIN_NAMES = ("c", "a", "gamma", "sigma", "zeta", "zeta_m")


def _inputs(c=(5.7, 4.0, 3.0), a=(0.3, 1.0, 1.5), gamma=(2.0, 1.0, 3.0), sigma=(0.1, 0.5, 0.2), zeta=20.0,
            zeta_m=150.0):
    return [torch.tensor(v, dtype=F64, requires_grad=True) for v in (c, a, gamma, sigma, zeta, zeta_m)]


def _gains(c, a, gamma, sigma, zeta, zeta_m=None):
    return ct.Gains(c=c, a=a, gamma=gamma, sigma=sigma, zeta=zeta, zeta_m=zeta_m)


def _gradcheck_seeded(fn, inputs, **kw):
    with torch.random.fork_rng():  # fast mode draws its projections from the global generator
        torch.manual_seed(0)
        return gradcheck(fn, inputs, **TOL, **kw)


# ---------------------------------------------------------------- one step
def test_one_step_gradcheck_wrt_every_gain(ex1):
    """simulate with t_final = dt is the one-step map s_0 -> s_1 plus the laws at s_0 and s_1.

    The start is near the barriers (ξ_i/kb_i ≈ 0.8-0.9, so K_i is small and the a, γ terms matter)
    with filter states away from the sign() switches."""
    ini = ct.InitialState(x=[2.9, 3.1, 4.0], theta=[0.5, 1.0, 0.7], r=[0.1, -0.2, 0.3], w=[-0.3, -1.5],
                          zeta2=[0.3, -0.2])
    sc = dataclasses.replace(ex1, initial=ini)
    eps = make_noise(1, 3, 1, seed=5)
    dt = 1e-3

    def one_step(c, a, gamma, sigma, zeta, zeta_m):
        res = ct.simulate(sc, _gains(c, a, gamma, sigma, zeta, zeta_m), t_final=dt, dt=dt, noise=eps)
        z2 = res.final_state.z2.reshape(-1)  # the filter states ζ_{i,2} at t_1 (not recorded)
        return res.x[1], res.w[1, :, 1:], z2, res.r[1], res.theta[1], res.xi[1], res.v, res.u

    inputs = _inputs()
    # every gain moves some output at this point (the check has something to check)
    outs = one_step(*inputs)
    grads = torch.autograd.grad(sum(o.sum() for o in outs), inputs)
    for name, g in zip(GAIN_NAMES, grads):
        assert float(g.abs().max()) > 1e-4, name  # smallest: γ, 8e-4 (one step is dt·θ̇)
    assert gradcheck(one_step, inputs, **TOL)


# ---------------------------------------------------------------- 0.2 s rollouts
_INI = ct.InitialState(x=[0.5, -0.3, 0.4], theta=[0.5, 1.1, 0.7], r=[0.1, 0.1, 0.1])


def _rollout_fn(sc, eps, names, fixed):
    """A 0.2 s rollout as a function of one flat vector holding the gains ``names`` (so that
    gradcheck's fast mode needs one finite-difference pair, not one per gain)."""
    sizes = [1 if n in ("zeta", "zeta_m") else 3 for n in names]

    def rollout(flat):
        kw = dict(fixed)
        for name, part in zip(names, torch.split(flat, sizes)):
            kw[name] = part.reshape(()) if name in ("zeta", "zeta_m") else part
        res = ct.simulate(sc, _gains(**kw), t_final=0.2, noise=eps, record_every=None)
        fs = res.final_state
        assert not bool(res.failed.any())
        return torch.cat([res.int_e2, 1e-3 * res.int_v2, fs.x.reshape(-1), fs.theta.reshape(-1), fs.r.reshape(-1)])

    return rollout, sizes


def _first_order_case(ex1):
    # The first-order filter has no sign() switching, so finite differences are smooth (c, a, γ, σ)
    sc = dataclasses.replace(ex1, initial=_INI, command_filter=ct.FirstOrderFilter(tau=0.05))
    names = ("c", "a", "gamma", "sigma")
    fn, sizes = _rollout_fn(sc, make_noise(200, 2, 1, seed=7), names, dict(zeta=20.0, zeta_m=None))
    flat = torch.cat([t.detach().reshape(-1) for t in _inputs()[:4]]).requires_grad_(True)
    return fn, flat, sizes


def _levant_case(ex1):
    # Levant's filter for ζ, ζ_m: at this point no sign() flips under a 1e-6 perturbation
    sc = dataclasses.replace(ex1, initial=_INI)
    fixed = dict(c=[5.7, 4.0, 3.0], a=[0.3, 1.0, 1.5], gamma=[2.0, 1.0, 3.0], sigma=[0.1, 0.5, 0.2])
    fn, sizes = _rollout_fn(sc, make_noise(200, 2, 1, seed=7), ("zeta", "zeta_m"), fixed)
    return fn, torch.tensor([20.0, 150.0], dtype=F64, requires_grad=True), sizes


def _sensitivity(fn, flat, sizes):
    """max |∂(w·out)/∂gain| per gain for fixed positive weights w: which gains the check can see."""
    out = fn(flat)
    w = torch.linspace(1.0, 2.0, out.numel(), dtype=F64)
    (g,) = torch.autograd.grad((out * w).sum(), flat)
    return [float(part.abs().max()) for part in torch.split(g, sizes)]


@pytest.mark.slow
def test_rollout_gradcheck_first_order_filter_fast_mode(ex1):
    """Fast mode checks a random projection u^T J v of the full Jacobian (a finite-difference
    pair and a backward pass instead of a pair per input entry); the full check is marked slow."""
    fn, flat, sizes = _first_order_case(ex1)
    sens = _sensitivity(fn, flat, sizes)
    # observed 21, 0.11, 1e-7, 0.64: over 0.2 s γ barely matters (ξ⁶/K² is tiny, SPEC §7);
    # the one-step check covers γ at a point where it does
    assert sens[0] > 1.0 and sens[1] > 1e-2 and sens[3] > 1e-1
    assert _gradcheck_seeded(fn, (flat,), fast_mode=True)


@pytest.mark.slow
def test_rollout_gradcheck_levant_filter_fast_mode(ex1):
    fn, flat, sizes = _levant_case(ex1)
    sens = _sensitivity(fn, flat, sizes)
    assert sens[0] > 0.1 and sens[1] > 3e-3  # observed 0.81, 0.030
    assert _gradcheck_seeded(fn, (flat,), fast_mode=True)


@pytest.mark.slow
def test_rollout_gradcheck_first_order_filter_full(ex1):
    fn, flat, _ = _first_order_case(ex1)
    assert gradcheck(fn, (flat,), **TOL)


@pytest.mark.slow
def test_rollout_gradcheck_levant_filter_full(ex1):
    fn, flat, _ = _levant_case(ex1)
    assert gradcheck(fn, (flat,), **TOL)


# ---------------------------------------------------------------- directional FD, common random numbers
@pytest.mark.parametrize(
    "t_final",
    [0.5, pytest.param(2.0, marks=pytest.mark.slow, id="2s")],  # 2 s: 12 s alone, 35 s on a busy machine
)
def test_directional_derivative_matches_crn_finite_difference(ex1, t_final):
    """Cost J = mean(∫e² + 1e-3 ∫u²); direction through every gain (ζ_m follows ζ).
    Central differences with the same ε on both sides (NUMERICS.md: independent noise is useless)."""
    steps = round(t_final / 1e-3)
    eps = make_noise(steps, 4, 1, seed=11)
    g = torch.Generator().manual_seed(3)
    base = dict(c=[5.7] * 3, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3)
    direction = {k: torch.randn(3, generator=g, dtype=F64) for k in base}
    direction["zeta"] = torch.tensor(0.7, dtype=F64)

    def cost(s, grad=False):
        tens = {k: (torch.tensor(v, dtype=F64) + s * direction[k]).requires_grad_(grad) for k, v in base.items()}
        tens["zeta"] = (torch.tensor(20.0, dtype=F64) + s * direction["zeta"]).requires_grad_(grad)
        res = ct.simulate(ex1, ct.Gains(**tens), t_final=t_final, noise=eps, record_every=None)
        assert not bool(res.failed.any())
        return (res.int_e2 + 1e-3 * res.int_u2).mean(), tens

    J, tens = cost(0.0, grad=True)
    J.backward()
    ad = float(sum((tens[k].grad * direction[k]).sum() for k in tens))
    h = 1e-6
    with torch.no_grad():
        fd = (float(cost(h)[0]) - float(cost(-h)[0])) / (2 * h)
    assert abs(ad) > 1e-2  # observed ~1.3 at 2 s
    assert ad == pytest.approx(fd, rel=1e-4)


# ---------------------------------------------------------------- NaN-safety
def test_gradients_finite_with_a_failed_path(ex1):
    """A path kicked across its barrier (ε = 1e4 at step 60): the gradient of a cost over all
    paths is finite, and its part from the other paths equals the run without that path."""
    eps = make_noise(150, 4, 1, seed=3)
    eps[60, 2, 0] = 1e4
    keep = [0, 1, 3]

    def grads(noise, select=None):
        inputs = _inputs(a=(2.0,) * 3, gamma=(1.0,) * 3, sigma=(0.1,) * 3)
        res = ct.simulate(ex1, _gains(*inputs), t_final=0.15, noise=noise, record_every=None)
        per_path = res.int_e2 + 1e-3 * res.int_u2 + res.barrier_x + res.barrier_xi + 1e-3 * res.max_abs_v
        J = per_path.sum() if select is None else per_path[select].sum()
        return res, torch.autograd.grad(J, inputs)

    res, g_all = grads(eps)
    assert res.failed.tolist() == [False, False, True, False]
    for name, g in zip(GAIN_NAMES, g_all):
        assert torch.isfinite(g).all(), name
    _, g_others = grads(eps, select=keep)
    _, g_without = grads(eps[:, keep].contiguous())
    for name, a, b in zip(GAIN_NAMES, g_others, g_without):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-300, msg=name)


def test_non_finite_noise_is_refused_or_harmless(ex1):
    eps = make_noise(100, 3, 1, seed=3)
    eps[50, 1, 0] = float("inf")
    inputs = _inputs()
    try:
        res = ct.simulate(ex1, _gains(*inputs), t_final=0.1, noise=eps, record_every=None)
    except ct.NoiseError as exc:
        assert "finite" in str(exc)
        return
    assert res.failed.tolist() == [False, True, False]
    g = torch.autograd.grad((res.int_e2 + 1e-3 * res.int_u2).mean(), inputs[0])[0]
    assert torch.isfinite(g).all()


# ---------------------------------------------------------------- populations
def test_population_gradients_equal_separate_runs(ex1):
    eps = make_noise(100, 3, 1, seed=41)
    c = torch.tensor([[5.7] * 3, [3.0, 4.0, 5.0]], dtype=F64, requires_grad=True)
    zeta = torch.tensor([20.0, 15.0], dtype=F64, requires_grad=True)
    pop = ct.simulate(ex1, ct.Gains(c=c, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=zeta),
                      t_final=0.1, noise=eps, record_every=None)
    (pop.int_e2 + 1e-3 * pop.int_u2).mean(-1).sum().backward()
    for i in range(2):
        ci = c.detach()[i].clone().requires_grad_(True)
        zi = zeta.detach()[i].clone().requires_grad_(True)
        one = ct.simulate(ex1, ct.Gains(c=ci, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=zi),
                          t_final=0.1, noise=eps, record_every=None)
        (one.int_e2 + 1e-3 * one.int_u2).mean().backward()
        torch.testing.assert_close(c.grad[i], ci.grad, rtol=1e-12, atol=0)
        torch.testing.assert_close(zeta.grad[i], zi.grad, rtol=1e-12, atol=0)
