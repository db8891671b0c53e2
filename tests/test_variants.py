"""Controller variants (cfc_torch.variants): their laws against hand-computed values, the
independent NumPy loop on identical noise, gradients (gradcheck and CRN finite differences),
the fast path, the gains-file round trip, and the errors that keep structures apart."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

import cfc_torch as C
from cfc_torch.laws import law_rows
from cfc_torch.noise import make_noise

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from numpy_loop import paper_gains, simulate_numpy  # noqa: E402

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "integral-action": (C.IntegralAction(limit=3.0), {"k_I": 4.0}),
    "weight-vector": (C.WeightVectorFuzzy(), {"Gamma": [2000.0, 500.0, 200.0]}),
    "disturbance-observer": (C.DisturbanceObserver(), {"ell": [2.0, 3.0, 1.5]}),
}


def _t(v):
    return torch.tensor(v, dtype=F64)


# A point of one path: states, signals and gains (channels first, B = (1,)).
PT = dict(x=[0.3, -0.4, 1.2], w=[0.2, -0.7], z2=[0.1, -0.3], r=[0.05, -0.1, 0.2], theta=[0.4, 0.9, 0.6],
          xd=0.25, xd_dot=0.3, kb=[1.1, 2.0, 3.0], kb_dot=[0.2, -0.5, 1.0], c=[2.0, 3.0, 2.5], a=[2.0, 1.5, 1.0],
          gamma=[1.0, 2.0, 1.0], sigma=[0.1, 0.2, 0.05], zeta=15.0, zeta_m=110.0)


def _laws(variant, eta, params):
    rows = lambda key: [_t([v]) for v in PT[key]]  # noqa: E731
    gains = (rows("c"), rows("a"), rows("gamma"), rows("sigma"), _t([PT["zeta"]]), _t([PT["zeta_m"]]))
    opts = C.ControllerOptions(variant=variant)
    return law_rows(rows("x"), rows("w"), rows("z2"), rows("r"), rows("theta"), _t(PT["xd"]), _t(PT["xd_dot"]),
                    rows("kb"), rows("kb_dot"), gains, C.LevantFilter(), C.FuzzyBasis(), opts,
                    eta=[_t([v]) for v in eta], variant_params=[_t([v]) for v in params])


def _phi(X):
    """φ_l(X) of eq. (74) by the textbook quotient (fine at |X| of order 1)."""
    c = np.arange(-3.0, 4.0)
    m = np.exp(-0.5 * ((np.asarray(X)[:, None] - c[None, :]) ** 2).sum(0))
    return m / m.sum()


def _paper_alpha_1(theta_term: bool):
    """α_1 of eq. (25) at PT by hand (with or without the norm term)."""
    x1, xd, xdd = PT["x"][0], PT["xd"], PT["xd_dot"]
    z1 = x1 - xd
    xi1 = z1 - PT["r"][0]
    kb1, kbd1 = PT["kb"][0], PT["kb_dot"][0]
    K1 = kb1**4 - xi1**4
    X1 = [x1, xd, xdd, xi1]
    S1 = float((_phi(X1) ** 2).sum())
    norm = PT["theta"][0] * xi1**3 * S1 / (2 * PT["a"][0] ** 2 * K1) if theta_term else 0.0
    return -PT["c"][0] * z1 - norm + xdd - 0.75 * xi1 * K1 ** (-1 / 3) + xi1 * kbd1 / kb1, xi1, K1, X1


def test_integral_action_law_by_hand():
    eta, k_I, U = 0.8, 4.0, 3.0
    out = _laws(C.IntegralAction(limit=U), [eta], [k_I])
    alpha1, xi1, K1, _ = _paper_alpha_1(theta_term=True)
    assert float(out.alpha[0]) == pytest.approx(alpha1 - U * math.tanh(eta / U), rel=1e-12)
    assert float(out.eta_dot[0]) == pytest.approx(k_I * xi1 * K1 / PT["kb"][0] ** 4, rel=1e-12)
    # the paper's adaptation keeps running in this variant
    assert float(out.theta_dot[0]) != 0.0


def test_weight_vector_law_by_hand():
    W = [0.1 * (j - 3) for j in range(21)]
    Gamma = [80.0, 40.0, 20.0]
    out = _laws(C.WeightVectorFuzzy(), W, Gamma)
    alpha1, xi1, K1, X1 = _paper_alpha_1(theta_term=False)
    phi1 = _phi(X1)
    assert float(out.alpha[0]) == pytest.approx(alpha1 - float(np.dot(W[:7], phi1)), rel=1e-12)
    for i in range(3):
        xi, K = float(out.xi[i]), float(out.K[i])
        Xi = [PT["x"][i], PT["xd"] if i == 0 else PT["w"][i - 1], float(out.wdot[i]), xi]
        want = [Gamma[i] * (xi**3 * p / K - PT["sigma"][i] * W[7 * i + j]) for j, p in enumerate(_phi(Xi))]
        got = [float(v) for v in out.eta_dot[7 * i:7 * (i + 1)]]
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-15)
        assert float(out.theta_dot[i]) == 0.0  # θ̂ is held: the weight vector replaces it


def test_disturbance_observer_law_by_hand():
    p, ell = [0.3, -0.2, 0.5], [2.0, 3.0, 1.5]
    out = _laws(C.DisturbanceObserver(), p, ell)
    alpha1, *_ = _paper_alpha_1(theta_term=False)
    d_hat = [p[i] + ell[i] * PT["x"][i] for i in range(3)]
    assert float(out.alpha[0]) == pytest.approx(alpha1 - d_hat[0], rel=1e-12)
    b = [PT["x"][1], PT["x"][2], float(out.alpha[2])]  # x_2, x_3, m̂ v
    for i in range(3):
        assert float(out.eta_dot[i]) == pytest.approx(-ell[i] * (d_hat[i] + b[i]), rel=1e-12)
    # channels 2..n feed the filter derivative ẇ_i forward: α_2 without the variant's terms
    base = _laws(None, [], [])
    xi2, K2 = float(out.xi[1]), float(out.K[1])
    S2 = float((_phi([PT["x"][1], PT["w"][0], float(out.wdot[1]), xi2]) ** 2).sum())
    norm2 = PT["theta"][1] * xi2**3 * S2 / (2 * PT["a"][1] ** 2 * K2)
    # α_2's other terms are the paper's at the same ẇ_2 (ẇ_2 depends on α_1, so compare through it)
    assert float(out.wdot[1]) != float(base.wdot[1])
    z2 = PT["x"][1] - PT["w"][0]
    want2 = (-PT["c"][1] * z2 - 0.75 * xi2 * K2 ** (-1 / 3) + xi2 * PT["kb_dot"][1] / PT["kb"][1]
             - 0.25 * xi2 * K2 - d_hat[1] + float(out.wdot[1]))
    assert float(out.alpha[1]) == pytest.approx(want2, rel=1e-11)
    assert norm2 != 0.0  # the term the variant leaves out is not zero here


# ---------------------------------------------------------------- against the independent loop
@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_matches_numpy_reference(ex1, name):
    variant, params = VARIANTS[name]
    sc = ex1.with_controller(variant=variant)
    steps, paths = 400, 4
    eps = make_noise(steps, paths, 1, seed=77)
    g = dataclasses.replace(sc.paper_gains, c=[2.2, 1.8, 2.4], zeta=12.0, **params)
    res = C.simulate(sc, g, t_final=steps * 1e-3, noise=eps)
    ref = simulate_numpy(1, {**paper_gains(1), "c": [2.2, 1.8, 2.4], "zeta": 12.0}, eps.numpy(), 1e-3,
                         variant={"name": name, **variant.to_dict(), **params})
    for key in ("x", "xi", "r", "theta", "w", "v", "u", "eta"):
        np.testing.assert_allclose(getattr(res, key).numpy(), ref[key], rtol=0, atol=1e-9, err_msg=key)
    assert np.abs(ref["eta"]).max() > 1e-3  # the variant's state moved: the comparison sees its laws
    np.testing.assert_array_equal(res.violated.numpy(), ref["violated"])


def test_numpy_reference_takes_the_designs_barrier_bounds(ex1):
    kb = C.BarrierBounds(offset=[0.9, 5.0, 7.0], amplitude=[[0.05], [1.2], [1.0]], omega=[[1.0], [1.0], [2.0]],
                         phase=[[0.0], [0.0], [0.0]])
    variant, params = VARIANTS["integral-action"]
    sc = ex1.with_controller(variant=variant)
    eps = make_noise(300, 3, 1, seed=5)
    g = dataclasses.replace(sc.paper_gains, c=[2.2, 1.8, 2.4], zeta=12.0, kb=kb, **params)
    res = C.simulate(sc, g, t_final=0.3, noise=eps)
    ref = simulate_numpy(1, {**paper_gains(1), "c": [2.2, 1.8, 2.4], "zeta": 12.0}, eps.numpy(), 1e-3,
                         variant={"name": "integral-action", "limit": 3.0, **params},
                         kb=([0.9, 5.0, 7.0], [0.05, 1.2, 1.0], [1.0, 1.0, 2.0]))
    np.testing.assert_allclose(res.xi.numpy(), ref["xi"], rtol=0, atol=1e-9)


# ---------------------------------------------------------------- gradients
def _rollout_fn(sc, name, eps, steps):
    variant, params = VARIANTS[name]
    field = next(iter(params))

    def fn(c, p):
        g = dataclasses.replace(sc.paper_gains, c=c, zeta=12.0, **{field: p})
        res = C.simulate(sc, g, t_final=steps * 1e-3, noise=eps, record_every=None)
        return res.int_e2, res.int_u2, res.peak_xi, res.int_e_late

    return fn, torch.tensor(params[field], dtype=F64, requires_grad=True)


@pytest.mark.parametrize("name", [n if n != "weight-vector" else pytest.param(n, marks=pytest.mark.slow)
                                  for n in VARIANTS])  # weight-vector: 21 weights, 10 s
def test_short_rollout_gradcheck(ex1, name):
    sc = ex1.with_controller(variant=VARIANTS[name][0])
    steps = 40
    eps = make_noise(steps, 2, 1, seed=11)
    fn, p = _rollout_fn(sc, name, eps, steps)
    c = torch.tensor([2.2, 1.8, 2.4], dtype=F64, requires_grad=True)
    outs = fn(c, p)
    (gp,) = torch.autograd.grad(sum(o.sum() for o in outs), [p])
    assert float(gp.abs().max()) > 0  # the variant's parameter moves the outputs
    with torch.random.fork_rng():
        torch.manual_seed(0)
        assert gradcheck(fn, (c, p), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


@pytest.mark.parametrize("name, steps, paths", [
    ("integral-action", 1000, 8),
    pytest.param("integral-action", 5000, 16, marks=pytest.mark.slow),
    pytest.param("weight-vector", 3000, 16, marks=pytest.mark.slow),
    pytest.param("disturbance-observer", 3000, 16, marks=pytest.mark.slow),
])
@pytest.mark.slow
def test_directional_derivative_matches_crn_finite_difference(ex1, name, steps, paths):
    """d/dh of the tracking cost along the variant's parameter, autodiff against a central
    difference on the same noise (common random numbers) over 1 s (fast suite) to 5 s (slow)."""
    sc = ex1.with_controller(variant=VARIANTS[name][0])
    eps = make_noise(steps, paths, 1, seed=21)
    fn, p = _rollout_fn(sc, name, eps, steps)
    c = torch.tensor([2.2, 1.8, 2.4], dtype=F64)

    def J(q):
        return fn(c, q)[0].mean()

    (g,) = torch.autograd.grad(J(p), [p])
    d = torch.ones_like(p) / math.sqrt(p.numel())
    # The paper's filter switches (sign terms): the longer the rollout, the likelier a central
    # difference of step h straddles a switching instant on some path, where it measures the jump
    # and not the derivative. Over 5 s at h = 1e-4·|p| one does (the difference is 6 % off; at
    # 1e-3 and at 1e-6 it agrees to 2e-3 and 4e-6), so the long cases take the smaller step.
    h = (1e-4 if steps <= 1000 else 1e-6) * float(p.detach().abs().max())
    with torch.no_grad():
        fd = (J(p.detach() + h * d) - J(p.detach() - h * d)) / (2 * h)
    ad = float((g * d).sum())
    assert ad != 0.0
    assert ad == pytest.approx(float(fd), rel=2e-4, abs=1e-10)


# ---------------------------------------------------------------- fast path
def _fast_case(ex1, name, steps=120, paths=5):
    variant, params = VARIANTS[name]
    sc = ex1.with_controller(variant=variant)
    field = next(iter(params))
    leaf = torch.tensor(params[field], dtype=F64, requires_grad=True)
    c = torch.tensor([2.2, 1.8, 2.4], dtype=F64, requires_grad=True)
    return sc, field, leaf, c, dict(t_final=steps * 1e-3, n_paths=paths, seed=9, record_every=None)


def _check_fast_path(ex1, name):
    sc, field, _, _, kw = _fast_case(ex1, name)
    grads, outs = [], []
    for compile_ in (False, True):
        _, _, leaf, c, _ = _fast_case(ex1, name)
        g = dataclasses.replace(sc.paper_gains, c=c, zeta=12.0, **{field: leaf})
        res = C.simulate(sc, g, compile=compile_, **kw)
        (res.int_e2.mean() + res.peak_x.sum() + res.int_e_late.mean() + 1e-3 * res.int_u2.mean()).backward()
        grads.append((c.grad.clone(), leaf.grad.clone()))
        outs.append(res)
    assert outs[1].engine.kind is C.EngineKind.COMPILED_ADJOINT, outs[1].engine
    torch.testing.assert_close(outs[1].int_e2, outs[0].int_e2, rtol=1e-10, atol=1e-12)
    for a, b in zip(grads[1], grads[0]):
        assert float(b.abs().sum()) > 0
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-12)


@pytest.mark.slow  # compiles the variant's step: 9 s
def test_fast_path_equals_eager_integral_action(ex1):
    _check_fast_path(ex1, "integral-action")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["weight-vector", "disturbance-observer"])
def test_fast_path_equals_eager_other_variants(ex1, name):
    _check_fast_path(ex1, name)


def test_population_of_variant_gains_equals_separate_runs(ex1):
    variant, _ = VARIANTS["integral-action"]
    sc = ex1.with_controller(variant=variant)
    gs = [dataclasses.replace(sc.paper_gains, c=[2.0, 1.8, 2.2], k_I=k) for k in (1.0, 6.0)]
    kw = dict(t_final=0.3, n_paths=3, seed=4, record_every=None)
    pop = C.simulate(sc, C.Gains.stack(gs), **kw)
    for i, g in enumerate(gs):
        one = C.simulate(sc, g, **kw)
        torch.testing.assert_close(pop.int_e2[i], one.int_e2, rtol=1e-13, atol=0)


# ---------------------------------------------------------------- the bias metrics
def test_running_late_mean_and_sd_equal_the_trajectory(ex1):
    res = C.simulate(ex1, ex1.paper_gains, t_final=1.0, n_paths=4, seed=2, record_every=1)
    e = (res.x[..., 0] - res.w[..., 0]).numpy()  # (T+1, M)
    late = e[res.steps // 2: res.steps]  # left Riemann sums over [T/2, T)
    np.testing.assert_allclose(res.mean_e_late.numpy(), late.mean(0), rtol=1e-12)
    np.testing.assert_allclose(res.sd_e_late.numpy(), late.std(0), rtol=1e-9)


def test_pooled_bias_metrics_on_a_synthetic_signal(ex1):
    """Two paths with e(t) = b_m + A_m sin(2π t) over a late window of whole periods: the pooled
    mean is the mean of b_m, and sd² = mean(rms²) − mean²."""
    res = C.simulate(ex1, ex1.paper_gains, t_final=4.0, dt=0.01, n_paths=2, seed=2, record_every=None)
    Tl = res.late_duration
    t = torch.arange(res.steps // 2, res.steps, dtype=F64) * res.dt
    b, A = torch.tensor([0.1, -0.3], dtype=F64), torch.tensor([0.2, 0.5], dtype=F64)
    e = b[:, None] + A[:, None] * torch.sin(2 * math.pi * t)[None, :]
    synth = dataclasses.replace(res, int_e_late=(e * res.dt).sum(1), int_e2_late=(e * e * res.dt).sum(1),
                                failed=torch.zeros(2, dtype=torch.bool))
    m = synth.metrics()
    assert m["mean_e_late"] == pytest.approx(float(b.mean()), abs=1e-12)
    pooled_ms = float((b**2 + A**2 / 2).mean())
    assert m["rms_e_late"] == pytest.approx(math.sqrt(pooled_ms), rel=1e-6)
    assert m["sd_e_late"] == pytest.approx(math.sqrt(pooled_ms - float(b.mean()) ** 2), rel=1e-6)
    np.testing.assert_allclose(synth.mean_e_late.numpy(), b.numpy(), atol=1e-9)
    np.testing.assert_allclose(synth.sd_e_late.numpy(), (A / math.sqrt(2)).numpy(), rtol=1e-6)
    assert Tl == pytest.approx(2.0)


def test_bias_metrics_have_gradients(ex1):
    c = torch.tensor([2.0, 1.8, 2.2], dtype=F64, requires_grad=True)
    res = C.simulate(ex1, dataclasses.replace(ex1.paper_gains, c=c), t_final=0.1, n_paths=3, seed=1,
                     record_every=None)
    (gm,) = torch.autograd.grad(res.mean_e_late.mean(), [c], retain_graph=True)
    (gs,) = torch.autograd.grad(res.sd_e_late.mean(), [c])
    assert torch.isfinite(gm).all() and torch.isfinite(gs).all()
    assert float(gm.abs().sum()) > 0 and float(gs.abs().sum()) > 0


# ---------------------------------------------------------------- files and errors
def test_design_round_trip_and_old_files_mean_the_paper_structure():
    for name, (variant, params) in VARIANTS.items():
        g = dataclasses.replace(C.presets.paper_example_1().paper_gains, **params)
        d = C.Design(gains=g, variant=variant)
        back = C.load_design(json.dumps(d.to_dict()))
        assert back.variant == variant and back.to_dict() == d.to_dict(), name
        assert d.to_dict()["controller"]["variant"] == name
    for path in sorted((ROOT / "examples" / "results").glob("paper_example_*_tuned.json")):
        data = json.loads(path.read_text())
        if "controller" not in data["gains"]:
            d = C.load_design(path.read_text())
            assert d.variant is None and d.gains.variant_fields() == (), path.name


def test_gains_of_another_structure_are_refused(ex1):
    g = dataclasses.replace(ex1.paper_gains, k_I=2.0)
    with pytest.raises(C.GainsError, match=r"Gains\.k_I is set, but the scenario's controller is the paper's"):
        C.simulate(ex1, g, t_final=0.01, n_paths=1, seed=0)
    sc = ex1.with_controller(variant=C.WeightVectorFuzzy())
    with pytest.raises(C.GainsError, match=r"Gains\.Gamma is None, but the scenario's weight-vector variant needs it"):
        C.simulate(sc, ex1.paper_gains, t_final=0.01, n_paths=1, seed=0)
    with pytest.raises(C.GainsError, match="share one controller variant"):
        C.Gains.stack([g, ex1.paper_gains])


@pytest.mark.parametrize("data, match", [
    ({"variant": "pid"}, r"controller variant = 'pid'; choose one of paper, integral-action"),
    ({"variant": "integral-action", "gain": 2}, r"unknown setting\(s\) \['gain'\]; allowed: limit"),
    ({"variant": "integral-action", "limit": -1.0}, r"IntegralAction\.limit = -1\.0; give the bound U > 0"),
    ({"variant": "paper", "limit": 1.0}, "takes no settings"),
    (["integral-action"], "give {\"variant\": NAME"),
])
def test_variant_from_dict_errors(data, match):
    with pytest.raises(C.ScenarioError, match=match):
        C.variant_from_dict(data)


def test_with_defaults_fills_only_missing_parameters(ex1):
    v = C.DisturbanceObserver()
    g = v.with_defaults(ex1.paper_gains, 3)
    assert g.ell.tolist() == [5.0, 5.0, 5.0]
    g2 = v.with_defaults(dataclasses.replace(ex1.paper_gains, ell=[1.0, 2.0, 3.0]), 3)
    assert g2.ell.tolist() == [1.0, 2.0, 3.0]
