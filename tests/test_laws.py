"""Control laws (25)-(27), (39)-(41), (53)-(55) against hand computation, the kb-rate sign of
erratum E3, and the barrier's discrete dV/dt along a noise-free closed-loop path."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

import cfc_torch as ct
from cfc_torch.laws import control_laws
from cfc_torch.presets import example_1_drift

F64 = torch.float64

# A chosen point (one path, n = 3), away from every kink.
PT = dict(
    x=[0.7, -0.4, 1.1], w=[0.35, -0.9], z2=[0.2, -0.6], r=[0.15, -0.25, 0.3], theta=[0.8, 1.3, 0.6],
    xd=0.25, xd_dot=0.9, kb=[1.9, 2.3, 3.1], kb_dot=[0.7, -1.2, 2.0],
)
G = dict(c=[5.7, 4.0, 3.0], a=[0.9, 1.4, 2.0], gamma=[1.5, 0.7, 2.5], sigma=[0.1, 0.3, 0.2], zeta=20.0, zeta_m=150.0)


def _direct_S(X):
    """Σ_l φ_l², φ_l = Π_j μ_l(X_j) / Σ_l' Π_j μ_l'(X_j), in log space (|ẇ_i| can be ~50 here)."""
    c = np.arange(-3.0, 4.0)
    logp = (-0.5 * (np.asarray(X)[:, None] - c) ** 2).sum(0)
    prod = np.exp(logp - logp.max())
    phi = prod / prod.sum()
    return float((phi * phi).sum())


def _hand(pt=PT, g=G, sign=1.0, m_hat=1.0):
    """α_1, α_2, v, ṙ, dθ̂/dt, ẇ from SPEC §3 in plain Python floats."""
    x, r, th, kb, kbd = pt["x"], pt["r"], pt["theta"], pt["kb"], pt["kb_dot"]
    W = [pt["xd"], *pt["w"]]
    c, a, gam, sig, zeta = g["c"], g["a"], g["gamma"], g["sigma"], g["zeta"]
    z = [x[i] - W[i] for i in range(3)]
    xi = [z[i] - r[i] for i in range(3)]
    K = [kb[i] ** 4 - xi[i] ** 4 for i in range(3)]
    alpha, wd, S = [], [pt["xd_dot"]], []
    for i in range(3):
        if i > 0:
            e = W[i] - alpha[i - 1]
            wd.append(-zeta * math.copysign(math.sqrt(abs(e)), e) + pt["z2"][i - 1])
        S.append(_direct_S([x[i], W[i], wd[i], xi[i]]))
        base = (-c[i] * z[i] - th[i] * xi[i] ** 3 * S[i] / (2 * a[i] ** 2 * K[i])
                - 0.75 * xi[i] * K[i] ** (-1.0 / 3.0) + sign * xi[i] * kbd[i] / kb[i])
        alpha.append(base + pt["xd_dot"] if i == 0 else base - 0.25 * xi[i] * K[i])
    v = alpha[2] / m_hat
    rdot = [W[1] - alpha[0] + r[1] - c[0] * r[0], W[2] - alpha[1] + r[2] - c[1] * r[1], -c[2] * r[2]]
    thdot = [gam[i] * xi[i] ** 6 * S[i] / (2 * a[i] ** 2 * K[i] ** 2) - sig[i] * th[i] for i in range(3)]
    return dict(alpha=alpha, v=v, rdot=rdot, thdot=thdot, wdot=wd, xi=xi, K=K)


def _gain_tensors(g=G):
    """Gains laid out for control_laws: (c, a, γ, σ) as (n, *B)-broadcastable, (ζ, ζ_m) as B-broadcastable."""
    c, a, gamma, sigma, zeta, zeta_m = ct.Gains(**g).broadcast(3, dtype=F64, device="cpu")  # (1, n), (1, 1)
    return (*(t.t() for t in (c, a, gamma, sigma)), zeta[0], zeta_m[0])  # (n, 1) and (1,)


def _laws(pt=PT, g=G, options=None, filt=None, requires_grad=False):
    """control_laws at one path. Channels first: states (n, *B) with B = (1,)."""
    T = {k: torch.tensor(pt[k], dtype=F64).reshape(-1, 1) for k in ("x", "w", "z2", "r", "theta")}
    if requires_grad:
        for t in T.values():
            t.requires_grad_(True)
    out = control_laws(
        T["x"], T["w"], T["z2"], T["r"], T["theta"],
        torch.tensor(pt["xd"], dtype=F64), torch.tensor(pt["xd_dot"], dtype=F64),
        torch.tensor(pt["kb"], dtype=F64).reshape(3, 1), torch.tensor(pt["kb_dot"], dtype=F64).reshape(3, 1),
        _gain_tensors(g), filt or ct.LevantFilter(), ct.FuzzyBasis(), options or ct.ControllerOptions(),
    )
    # per-channel outputs as (n,) for the single path
    flat = {k: getattr(out, k)[:, 0] for k in ("xi", "K", "alpha", "wdot", "r_dot", "theta_dot")}
    flat["v"] = out.v[0]
    flat["barrier_ok"] = out.barrier_ok[0]
    return flat, T


def test_laws_match_hand_computation():
    out, _ = _laws()
    h = _hand()
    np.testing.assert_allclose(out["xi"].numpy(), h["xi"], rtol=0, atol=1e-14)
    np.testing.assert_allclose(out["K"].numpy(), h["K"], rtol=1e-13)
    np.testing.assert_allclose(out["alpha"][:2].numpy(), h["alpha"][:2], rtol=1e-12, atol=1e-12)
    assert float(out["alpha"][2]) == pytest.approx(h["v"], rel=1e-12)  # m̂ v in the last row (m̂ = 1)
    assert float(out["v"]) == pytest.approx(h["v"], rel=1e-12)
    np.testing.assert_allclose(out["wdot"].numpy(), h["wdot"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out["r_dot"].numpy(), h["rdot"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out["theta_dot"].numpy(), h["thdot"], rtol=1e-12, atol=1e-14)
    assert bool(out["barrier_ok"])


def test_m_hat_divides_v_only():
    out1, _ = _laws()
    out2, _ = _laws(options=ct.ControllerOptions(m_hat=2.5))
    assert float(out2["v"]) == pytest.approx(_hand(m_hat=2.5)["v"], rel=1e-12)
    assert float(out2["v"]) == pytest.approx(float(out1["v"]) / 2.5, rel=1e-13)
    assert torch.equal(out1["alpha"], out2["alpha"])


def test_kb_rate_sign_default_is_the_derived_plus_sign():
    """SPEC §8 E3: the default law contains +ξ k̇b/kb (cancels -ξ⁴ k̇b/(kb K) in dV/dt)."""
    assert ct.ControllerOptions().kb_rate_sign == 1.0
    assert ct.presets.paper_example_1().options.kb_rate_sign == 1.0
    out, _ = _laws()  # default options
    plus, minus = _hand(sign=+1.0), _hand(sign=-1.0)
    a1 = float(out["alpha"][0])
    assert a1 == pytest.approx(plus["alpha"][0], rel=1e-13)
    xi1, kbd1, kb1 = plus["xi"][0], PT["kb_dot"][0], PT["kb"][0]
    assert plus["alpha"][0] - minus["alpha"][0] == pytest.approx(2 * xi1 * kbd1 / kb1, rel=1e-12)
    assert abs(a1 - minus["alpha"][0]) > 0.1  # the point discriminates the two signs
    # the printed sign is available as an option
    out_m, _ = _laws(options=ct.ControllerOptions(kb_rate_sign=-1.0))
    assert float(out_m["alpha"][0]) == pytest.approx(minus["alpha"][0], rel=1e-13)


def test_controller_options_validation():
    with pytest.raises(ct.ScenarioError, match=r"kb_rate_sign = 0\.5"):
        ct.ControllerOptions(kb_rate_sign=0.5)
    with pytest.raises(ct.ScenarioError, match=r"m_hat = 0"):
        ct.ControllerOptions(m_hat=0.0)
    with pytest.raises(ValueError, match="m_hat"):
        ct.ControllerOptions(m_hat=float("nan"))


def test_first_order_filter_feeds_its_rate_to_the_laws():
    out, _ = _laws(filt=ct.FirstOrderFilter(tau=0.1))
    # ẇ_2 = (α_1 - w_2)/τ with α_1 computed by the laws themselves
    want = (float(out["alpha"][0]) - PT["w"][0]) / 0.1
    assert float(out["wdot"][1]) == pytest.approx(want, rel=1e-12)


def test_crossed_barrier_is_flagged_and_sanitised():
    pt = dict(PT, x=[2.5, -0.4, 1.1])  # ξ_1 = 2.5 - 0.25 - 0.15 = 2.1 > kb_1 = 1.9: K_1 < 0
    out, T = _laws(pt=pt, requires_grad=True)
    assert float(out["K"].detach()[0]) < 0
    assert not bool(out["barrier_ok"])
    for k in ("alpha", "v", "r_dot", "theta_dot", "wdot"):
        assert torch.isfinite(out[k]).all(), k
    (out["v"].sum() + out["theta_dot"].sum() + out["r_dot"].sum()).backward()
    for t in T.values():
        assert torch.isfinite(t.grad).all()


def test_batched_laws_are_per_path():
    """Two batch dimensions (P, paths) give the same numbers as one point at a time."""
    pts = [dict(PT, x=[0.7 + 0.1 * j, -0.4, 1.1 - 0.2 * j]) for j in range(3)]
    singles = [_laws(pt=p)[0] for p in pts]
    X = torch.tensor([p["x"] for p in pts], dtype=F64).t()[:, None, :].expand(3, 2, 3)  # (n, P=2, paths=3)
    rep = {k: torch.tensor(PT[k], dtype=F64)[:, None, None].expand(-1, 2, 3) for k in ("w", "z2", "r", "theta")}
    c, a, gamma, sigma, zeta, zeta_m = ct.Gains(**G).broadcast(3, dtype=F64, device="cpu")
    gains = (*(t.t()[:, :, None] for t in (c, a, gamma, sigma)), zeta, zeta_m)  # (n, 1, 1), (1, 1)
    out = control_laws(X, rep["w"], rep["z2"], rep["r"], rep["theta"], torch.tensor(PT["xd"], dtype=F64),
                       torch.tensor(PT["xd_dot"], dtype=F64), torch.tensor(PT["kb"], dtype=F64).reshape(3, 1, 1),
                       torch.tensor(PT["kb_dot"], dtype=F64).reshape(3, 1, 1), gains, ct.LevantFilter(),
                       ct.FuzzyBasis(), ct.ControllerOptions())
    assert out.v.shape == (2, 3) and out.alpha.shape == (3, 2, 3) and out.barrier_ok.shape == (2, 3)
    for j, s in enumerate(singles):
        for p in range(2):
            torch.testing.assert_close(out.alpha[:, p, j], s["alpha"], rtol=1e-14, atol=1e-14)
            torch.testing.assert_close(out.theta_dot[:, p, j], s["theta_dot"], rtol=1e-14, atol=1e-14)
            torch.testing.assert_close(out.v[p, j], s["v"], rtol=1e-14, atol=1e-14)


# ---------------------------------------------------------------- the barrier along a path
def _noise_free_run(sc, sign, dt, t_final):
    sc = dataclasses.replace(
        sc, options=ct.ControllerOptions(kb_rate_sign=sign),
        initial=ct.InitialState(x=[1.5, 0.01, 0.01], theta=[0.25, 1.1, 0.5], r=[0.1, 0.1, 0.1]),
    )
    steps = round(t_final / dt)
    res = ct.simulate(sc, sc.paper_gains, t_final=t_final, dt=dt, noise=torch.zeros(steps, 1, 1, dtype=F64))
    assert not bool(res.failed.any())
    return sc, res


def _barrier_terms(sc, res):
    t = res.t
    kb, kbd = sc.kb.value(t), sc.kb.rate(t)
    xi = res.xi[:, 0, :]
    K = kb**4 - xi**4
    V = 0.25 * torch.log(kb**4 / K)
    return t, kb, kbd, xi, K, V


@pytest.mark.parametrize("dt", [2e-3, 1e-3])
def test_discrete_dV_dt_matches_barrier_formula(ex1, dt):
    """NUMERICS "Barrier": dV/dt = ξ³/(kb⁴-ξ⁴) (ξ̇ - (k̇b/kb) ξ), V = ¼ log(kb⁴/(kb⁴-ξ⁴))."""
    sc, res = _noise_free_run(ex1, 1.0, dt, 0.6)
    t, kb, kbd, xi, K, V = _barrier_terms(sc, res)
    dV = (V[1:] - V[:-1]) / dt
    xidot = (xi[1:] - xi[:-1]) / dt
    formula = xi[:-1] ** 3 / K[:-1] * (xidot - kbd[:-1] / kb[:-1] * xi[:-1])
    scale = float(dV.abs().max())
    assert scale > 0.05  # the barrier is working on this path (ξ_1(0) = 1.39)
    err = (dV - formula).abs().max(0).values
    # the left-point formula is O(dt) off the forward difference: ~1.3 dt observed
    assert float(err.max()) < 3.0 * dt
    # the same formula at the midpoint is O(dt²)
    mid = lambda a: 0.5 * (a[1:] + a[:-1])  # noqa: E731
    formula_mid = mid(xi) ** 3 / mid(K) * (xidot - mid(kbd) / mid(kb) * mid(xi))
    assert float((dV - formula_mid).abs().max()) < 100.0 * dt * dt


@pytest.mark.parametrize("fast_kb", [False, True])
def test_kb_rate_term_cancels_in_dV_dt_along_a_path(ex1, fast_kb):
    """Along the closed loop, ξ̇_1 = ξ_2 + f_1 - c_1 ξ_1 - θ̂_1 ξ_1³ S_1/(2a²K_1) - ¾ ξ_1 K_1^(-1/3)
    + (s - 1) ξ_1 k̇b_1/kb_1, so with the default s = +1 dV_1/dt carries no k̇b term (E3).
    With s = -1 the same relation misses by 2 ξ_1 k̇b_1/kb_1: the check has power."""
    sc0 = ex1
    if fast_kb:  # a barrier that moves fast, so the k̇b term is large
        sc0 = dataclasses.replace(ex1, kb=ct.sines([3.4, 3.9, 6.5], [1.5, 0.9, 1.0], [4.0, 1.0, 2.0]))
    dt = 1e-3
    misses = {}
    for sign in (1.0, -1.0):
        sc, res = _noise_free_run(sc0, sign, dt, 0.6)
        t, kb, kbd, xi, K, V = _barrier_terms(sc, res)
        x, th = res.x[:, 0, :], res.theta[:, 0, :]
        xd, xdd = sc.reference.value(t)[:, 0], sc.reference.rate(t)[:, 0]
        S1 = ct.FuzzyBasis().S(torch.stack([x[:, 0], xd, xdd, xi[:, 0]], -1))
        f1 = example_1_drift(t[0], x)[:, 0]
        c1, a1 = 5.7, 2.0
        rate_no_kb = (xi[:, 1] + f1 - c1 * xi[:, 0] - th[:, 0] * xi[:, 0] ** 3 * S1 / (2 * a1**2 * K[:, 0])
                      - 0.75 * xi[:, 0] * K[:, 0] ** (-1.0 / 3.0))[:-1]
        # dV_1/dt = ξ³/K · (ξ̇ - (k̇b/kb) ξ): compare the bracket, with ξ̇ by finite differences.
        # Euler makes ξ_{k+1} - ξ_k = dt·ξ̇(s_k) up to the x_d(t) increment: O(dt) error.
        bracket = (xi[1:, 0] - xi[:-1, 0]) / dt - kbd[:-1, 0] / kb[:-1, 0] * xi[:-1, 0]
        misses[sign] = float((bracket - rate_no_kb).abs().max())
        if sign == 1.0:
            assert misses[sign] < 0.5 * dt  # observed 1.7e-4 at dt = 1e-3
            # and so the discrete dV/dt itself has no k̇b term, to O(dt)
            dV = (V[1:, 0] - V[:-1, 0]) / dt
            assert float((dV - xi[:-1, 0] ** 3 / K[:-1, 0] * rate_no_kb).abs().max()) < 3.0 * dt
        else:
            lost = 2.0 * xi[:-1, 0] * kbd[:-1, 0] / kb[:-1, 0]
            torch.testing.assert_close(bracket - rate_no_kb, -lost, rtol=0, atol=0.5 * dt)
    assert misses[-1.0] > 50.0 * misses[1.0]
