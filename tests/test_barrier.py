"""Barrier bounds as a design table (cfc_torch.BarrierBounds, Gains.kb) and their gradients."""

import dataclasses
import math

import pytest
import torch

import cfc_torch as C

F64 = torch.float64


@pytest.fixture(scope="module")
def ex1():
    return C.presets.paper_example_1()


def _scaled_signal(sc, s):
    kb = sc.kb
    return C.SumOfSines(offset=kb.offset * torch.tensor(s, dtype=F64),
                        amplitude=kb.amplitude * torch.tensor(s, dtype=F64)[:, None], omega=kb.omega, phase=kb.phase)


def test_table_round_trips_through_gains_json(ex1):
    kb = C.BarrierBounds.from_signal(ex1.kb).scaled(torch.tensor([1.0, 1.6, 0.9], dtype=F64))
    g = ex1.paper_gains.with_kb(kb)
    data = g.to_dict()
    assert data["kb"]["offset"] == pytest.approx([3.4, 3.9 * 1.6, 6.5 * 0.9])
    assert data["kb"]["amplitude"] == pytest.approx([0.2, 0.9 * 1.6, 1.0 * 0.9])
    assert data["kb"]["omega"] == [1.0, 1.0, 2.0] and data["kb"]["phase"] == [0.0, 0.0, 0.0]
    back = C.Gains.from_json(g.to_json())
    t = torch.linspace(0, 30, 301, dtype=F64)
    assert torch.allclose(back.kb.value(t), kb.value(t), rtol=0, atol=1e-12)
    # files without a kb table keep meaning "the scenario's bounds"
    assert C.Gains.from_json(ex1.paper_gains.to_json()).kb is None


def test_table_in_toml_form_with_several_terms_and_phase():
    kb = C.BarrierBounds.from_dict({"offset": [2.0, 3.0], "amplitude": [[0.1, 0.2], [0.3, 0.0]],
                                    "omega": [[1.0, 2.0], [1.0, 3.0]], "phase": [[0.0, 0.5], [1.0, 0.0]]})
    t = torch.tensor([0.0, 0.7, 2.1], dtype=F64)
    want0 = 2.0 + 0.1 * torch.sin(t) + 0.2 * torch.sin(2 * t + 0.5)
    want1 = 3.0 + 0.3 * torch.sin(t + 1.0)
    assert torch.allclose(kb.value(t), torch.stack([want0, want1], dim=1))
    assert C.BarrierBounds.from_dict(kb.to_dict()).to_dict() == kb.to_dict()


@pytest.mark.parametrize("bad, word", [
    ({"offset": [1.0, 2.0], "amplitude": [0.1], "omega": [1.0, 1.0]}, "amplitude"),
    ({"offset": [1.0, 2.0], "amplitude": [0.1, 0.1]}, "missing"),
    ({"offset": [1.0, float("nan")], "amplitude": [0.1, 0.1], "omega": [1.0, 1.0]}, "non-finite"),
    ({"offset": "high", "amplitude": [0.1, 0.1], "omega": [1.0, 1.0]}, "not numeric"),
    ({"offset": [1.0, 2.0], "amplitude": [0.1, 0.1], "omega": [1.0, 1.0], "period": 3}, "unknown"),
])
def test_bad_tables_name_the_field(bad, word):
    with pytest.raises(C.GainsError, match=word):
        C.BarrierBounds.from_dict(bad)


def test_own_bounds_equal_to_the_scenarios_change_nothing(ex1):
    r0 = C.simulate(ex1, ex1.paper_gains, n_paths=8, seed=3, t_final=0.4, record_every=None)
    r1 = C.simulate(ex1, ex1.paper_gains.with_kb(ex1.kb), n_paths=8, seed=3, t_final=0.4, record_every=None)
    for name in ("int_e2", "peak_x", "peak_xi", "barrier_xi"):
        assert torch.equal(getattr(r0, name), getattr(r1, name))


def test_design_bounds_equal_a_scenario_with_those_bounds(ex1):
    s = [1.3, 1.6, 0.9]
    design = ex1.paper_gains.with_kb(C.BarrierBounds.from_signal(ex1.kb).scaled(torch.tensor(s, dtype=F64)))
    r_design = C.simulate(ex1, design, n_paths=8, seed=4, t_final=0.4, record_every=None)
    sc2 = dataclasses.replace(ex1, kb=_scaled_signal(ex1, s))
    r_scen = C.simulate(sc2, ex1.paper_gains, n_paths=8, seed=4, t_final=0.4, record_every=None)
    assert torch.allclose(r_design.peak_xi, r_scen.peak_xi, rtol=1e-12, atol=0)
    assert torch.allclose(r_design.int_e2, r_scen.int_e2, rtol=1e-12, atol=0)


def test_population_with_different_terms_equals_separate_runs(ex1):
    base = C.BarrierBounds.from_signal(ex1.kb)
    other = C.BarrierBounds(offset=[3.5, 4.0, 6.4], amplitude=[0.1, 0.5, 0.8], omega=[0.5, 1.0, 2.0],
                            phase=[0.3, 0.0, 0.0])
    gains = [ex1.paper_gains, ex1.paper_gains.with_kb(base.scaled(torch.tensor([1.0, 1.5, 1.0], dtype=F64))),
             ex1.paper_gains.with_kb(other)]
    pop = C.Gains.stack(gains, kb_default=ex1.kb)
    assert pop.kb.terms == 2  # channel 1 unites omega 1.0 (phase 0) and 0.5 (phase 0.3)
    res = C.simulate(ex1, pop, n_paths=8, seed=5, t_final=0.3, record_every=None)
    for p, g in enumerate(gains):
        one = C.simulate(ex1, g, n_paths=8, seed=5, t_final=0.3, record_every=None)
        assert torch.allclose(res.peak_xi[p], one.peak_xi, rtol=1e-12, atol=1e-15)
        assert torch.allclose(res.int_e2[p], one.int_e2, rtol=1e-12, atol=1e-15)
    with pytest.raises(C.GainsError, match="kb_default"):
        C.Gains.stack(gains)


def test_bounds_that_reach_zero_are_refused(ex1):
    bad = C.BarrierBounds(offset=[3.4, 0.5, 6.5], amplitude=[0.2, 0.9, 1.0], omega=[1.0, 1.0, 2.0])
    with pytest.raises(C.GainsError, match="kb_2"):
        C.simulate(ex1, ex1.paper_gains.with_kb(bad), n_paths=2, seed=0, t_final=10.0)


def test_sampled_loop_limit_is_the_euler_edge():
    lim = C.sampled_loop_limit(1e-3, 1.0)
    assert 1e-3 * lim**4 / 4 == pytest.approx(C.barrier.EULER_EDGE)
    assert C.sampled_loop_limit(1e-3, 0.5) < lim
    with pytest.raises(C.GainsError, match="fraction"):
        C.sampled_loop_limit(1e-3, 1.5)


def _crn_grad_kb(ex1, scale, horizon=0.4, paths=12):
    """d mean(int_e2 + barrier_xi) / d scale_2 by autodiff and by a CRN central difference."""
    base = C.BarrierBounds.from_signal(ex1.kb)
    gains = C.Gains(c=[3.0, 2.0, 2.0], a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=12.0)

    def j(s):
        res = C.simulate(ex1, gains.with_kb(base.scaled(s)), n_paths=paths, seed=11, t_final=horizon,
                         record_every=None, barrier_onset=0.0)
        return (res.int_e2 + res.barrier_xi).mean()

    s = torch.tensor(scale, dtype=F64, requires_grad=True)
    j(s).backward()
    h = 1e-5
    e = torch.tensor([0.0, h, 0.0], dtype=F64)
    with torch.no_grad():
        fd = (j(s.detach() + e) - j(s.detach() - e)) / (2 * h)
    return float(s.grad[1]), float(fd)


def test_gradient_wrt_the_bounds_matches_crn_differences(ex1):
    ad, fd = _crn_grad_kb(ex1, [1.0, 1.4, 1.0], horizon=0.2)
    assert fd != 0 and math.isfinite(ad)
    assert ad == pytest.approx(fd, rel=1e-4)


def test_barrier_keeps_its_digits_near_kb_in_float32():
    # K_i = kb_i⁴ − ξ_i⁴ as the laws compute it, in float32, against the exact value of the same
    # float32 inputs (float64): the factored form keeps ~1e-7 relative error as ξ_3 -> kb_3, where
    # the plain difference of fourth powers loses its digits (kb_3⁴ ≈ 3,000).
    kb = torch.tensor([3.4, 3.9, 7.4], dtype=torch.float32)
    xi3 = (kb[2].double() * (1 - torch.logspace(-1, -6, 11, dtype=F64))).float()
    B = xi3.shape[0]
    x = torch.zeros(3, B, dtype=torch.float32)
    x[2] = xi3
    z = torch.zeros(2, B, dtype=torch.float32)
    ct_gains = C.Gains(c=[2.0] * 3, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=12.0)
    c, a, gam, sig, zeta, zeta_m = ct_gains.broadcast(3, dtype=torch.float32, device="cpu")
    gains = (*(t.t() for t in (c, a, gam, sig)), zeta[0], zeta_m[0])
    out = C.laws.control_laws(x, z, z, torch.zeros(3, B), torch.zeros(3, B), torch.tensor(0.0), torch.tensor(0.0),
                              kb.reshape(3, 1), torch.zeros(3, 1), gains, C.LevantFilter(), C.FuzzyBasis(),
                              C.ControllerOptions())
    ref = kb[2].double() ** 4 - xi3.double() ** 4
    plain = (kb[2] ** 4 - xi3**4).double()
    err_laws = ((out.K[2].double() - ref) / ref).abs().max()
    err_plain = ((plain - ref) / ref).abs().max()
    assert err_laws < 1e-6 < err_plain
