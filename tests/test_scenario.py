"""Scenario, plant and initial-state validation; feasibility of the bounds; the presets."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import cfc_torch as ct
from cfc_torch import presets

F64 = torch.float64


def _replace(sc, **kw):
    return dataclasses.replace(sc, **kw)


# ---------------------------------------------------------------- presets against SPEC §5
def test_example_1_preset_matches_spec(ex1, gen):
    x = torch.randn(50, 3, generator=gen, dtype=F64)
    x1, x2, x3 = x.unbind(-1)
    f = torch.stack([0.2 * (x2 + x3), 0.1 * torch.cos((x1 + x3) * x2), x2 * x3], -1)
    d = torch.stack([torch.cos(x2), torch.sin(x1 * x3), torch.sin(x2) * torch.cos(x1)], -1)
    h = torch.stack([0.3 * (0.2 + torch.sin(x1)), 0.3 * x1 * x2, 0.1 * (1 + torch.cos(x3))], -1)[..., None]
    t0 = torch.zeros((), dtype=F64)
    torch.testing.assert_close(ex1.plant.drift(t0, x), f + d, rtol=0, atol=1e-14)
    torch.testing.assert_close(ex1.plant.diffusion(t0, x), h, rtol=0, atol=1e-14)
    assert ex1.plant.n == 3 and ex1.plant.r == 1
    t = torch.linspace(0, 30, 301, dtype=F64)
    torch.testing.assert_close(ex1.reference.value(t)[:, 0], 0.4 * torch.sin(t), rtol=0, atol=1e-14)
    kc = torch.stack([4 + 0.3 * torch.sin(0.22 * t), 4 + torch.sin(t), 6.5 + 2 * torch.sin(2 * t)], -1)
    kb = torch.stack([3.4 + 0.2 * torch.sin(t), 3.9 + 0.9 * torch.sin(t), 6.5 + torch.sin(2 * t)], -1)
    torch.testing.assert_close(ex1.kc.value(t), kc, rtol=0, atol=1e-14)
    torch.testing.assert_close(ex1.kb.value(t), kb, rtol=0, atol=1e-14)
    assert (ex1.dead_zone.c_r, ex1.dead_zone.c_l, ex1.dead_zone.m_r, ex1.dead_zone.m_l) == (0.4, -1.9, 1.0, 1.2)
    assert ex1.initial.x.tolist() == [0.01] * 3 and ex1.initial.theta.tolist() == [0.25, 1.1, 0.5]
    assert ex1.initial.r.tolist() == [0.1] * 3 and ex1.initial.w.tolist() == [0.0, 0.0]
    assert ex1.initial.zeta2.tolist() == [0.0, 0.0]
    assert (ex1.t_final, ex1.dt) == (30.0, 1e-3)
    assert isinstance(ex1.command_filter, ct.LevantFilter)
    assert not ex1.allow_infeasible and ex1.feasibility() == []


def test_example_2_preset_matches_spec(ex2, gen):
    x = torch.randn(50, 3, generator=gen, dtype=F64)
    x1, x2, x3 = x.unbind(-1)
    # eq. (72) drift without the chain terms x2, x3 and the input u
    f = torch.stack([0.2 * torch.sin(x1 * x2 * x3), -2 * torch.sin(x1) - x2 + 0.2 * torch.cos(x2 * x3),
                     -2 * x2 - x3 + x3 * torch.cos(x1 * x2)], -1)
    h = torch.stack([0.15 * torch.cos(x1), torch.sin(0.4 * x1 * x2), 0.1 * torch.sin(x3)], -1)[..., None]
    t0 = torch.zeros((), dtype=F64)
    torch.testing.assert_close(ex2.plant.drift(t0, x), f, rtol=0, atol=1e-14)
    torch.testing.assert_close(ex2.plant.diffusion(t0, x), h, rtol=0, atol=1e-14)
    t = torch.linspace(0, 30, 301, dtype=F64)
    kc = torch.stack([2 + 0.1 * torch.sin(t), 2.5 + torch.sin(t), 2 + 2 * torch.sin(2 * t)], -1)
    kb = torch.stack([1.6 - 0.1 * torch.sin(t), 1.5 + 0.5 * torch.sin(t), 2 + torch.sin(2 * t)], -1)
    torch.testing.assert_close(ex2.kc.value(t), kc, rtol=0, atol=1e-14)
    torch.testing.assert_close(ex2.kb.value(t), kb, rtol=0, atol=1e-14)
    assert (ex2.dead_zone.c_r, ex2.dead_zone.c_l, ex2.dead_zone.m_r, ex2.dead_zone.m_l) == (1.0, -3.0, 1.5, 2.0)
    assert ex2.initial.x.tolist() == [0.0, 0.1, 0.1] and ex2.initial.r.tolist() == [0.1, 1.0, 0.1]
    assert ex2.allow_infeasible


@pytest.mark.parametrize("name", sorted(presets.PRESETS))
def test_every_preset_runs_its_paper_gains_and_flags_its_own_feasibility(name):
    # What --preset NAME gives: a scenario named NAME whose paper gains simulate, and which is
    # marked allow_infeasible exactly when its bounds reach <= 0 on its horizon.
    sc = presets.PRESETS[name]()
    assert sc.name == name and sc.paper_gains is not None
    assert sc.allow_infeasible == bool(sc.feasibility())
    res = ct.simulate(sc, sc.paper_gains, t_final=0.02, n_paths=2, seed=0, record_every=None)
    assert bool(torch.isfinite(res.int_e2).all()) and bool((res.int_e2 > 0).all())


# ---------------------------------------------------------------- feasibility
def test_example_2_is_infeasible_at_three_quarter_pi(ex2):
    reasons = ex2.feasibility()
    assert len(reasons) == 1
    assert "kc_3" in reasons[0] and "2.3562" in reasons[0] and "<= 0" in reasons[0]
    # allowed: require_feasible returns the reasons instead of raising
    assert ex2.require_feasible() == reasons
    strict = _replace(ex2, allow_infeasible=False)
    with pytest.raises(ct.InfeasibleScenarioError) as info:
        strict.require_feasible()
    msg = str(info.value)
    assert "kc_3" in msg and f"{3 * math.pi / 4:.4f}" in msg and "allow_infeasible" in msg
    assert isinstance(info.value, ct.ScenarioError) and isinstance(info.value, ValueError)
    # before t = 3π/4 the bound is still positive
    assert strict.feasibility(2.3) == []
    assert strict.require_feasible(2.3) == []


def test_amended_example_2_is_feasible():
    sc = presets.paper_example_2(kc3_offset=4.5)
    assert not sc.allow_infeasible and sc.feasibility() == []
    assert float(sc.kc.value(torch.tensor([3 * math.pi / 4], dtype=F64))[0, 2]) == pytest.approx(2.5)


def test_barrier_bound_reaching_zero_is_reported(ex1):
    sc = _replace(ex1, kb=ct.sines([3.4, 3.9, 0.5], [0.2, 0.9, 1.0], [1.0, 1.0, 2.0], [0.0, 0.0, 1.0]))
    reasons = sc.feasibility()
    assert len(reasons) == 1 and reasons[0].startswith("kb_3(t) reaches -0.5")
    t_min = ((-math.pi / 2 - 1.0) / 2.0) % math.pi
    assert f"t = {t_min:.4f} s" in reasons[0]
    with pytest.raises(ct.InfeasibleScenarioError, match="kb_3"):
        sc.require_feasible()


# ---------------------------------------------------------------- validation
def test_initial_state_outside_kc(ex1):
    ini = ct.InitialState(x=[0.01, 0.01, 7.0], theta=[0.25, 1.1, 0.5], r=[0.1] * 3)
    with pytest.raises(ct.ScenarioError, match=r"initial\.x\[2\] = 7\.0 is outside .*kc_3\(0\) = 6\.5"):
        _replace(ex1, initial=ini)


def test_initial_xi_beyond_barrier(ex1):
    # ξ_1(0) = x_1 - x_d(0) - r_1 = 3.6 - 0 - 0.1 = 3.5 >= kb_1(0) = 3.4
    ini = ct.InitialState(x=[3.6, 0.01, 0.01], theta=[0.25, 1.1, 0.5], r=[0.1] * 3)
    with pytest.raises(ct.ScenarioError, match=r"\|ξ_1\(0\)\|.*= 3\.5 >= kb_1\(0\) = 3\.4"):
        _replace(ex1, initial=ini)
    # through r and w as well
    ini = ct.InitialState(x=[0.01, 0.01, 0.01], theta=[0.25, 1.1, 0.5], r=[0.1, 0.1, 0.1], w=[0.0, -6.6])
    with pytest.raises(ct.ScenarioError, match=r"ξ_3\(0\)"):
        _replace(ex1, initial=ini)


def test_initial_state_wrong_sizes(ex1):
    with pytest.raises(ct.ScenarioError, match=r"InitialState\.theta has 2 entries"):
        _replace(ex1, initial=ct.InitialState(x=[0.0] * 3, theta=[0.1, 0.2], r=[0.0] * 3))
    with pytest.raises(ct.ScenarioError, match=r"InitialState\.w has 3 entries"):
        _replace(ex1, initial=ct.InitialState(x=[0.0] * 3, theta=[0.1] * 3, r=[0.0] * 3, w=[0.0] * 3))
    with pytest.raises(ct.ScenarioError, match=r"InitialState\.x = \[nan"):
        _replace(ex1, initial=ct.InitialState(x=[float("nan"), 0.0, 0.0], theta=[0.1] * 3, r=[0.0] * 3))


@pytest.mark.parametrize("field, value", [("dt", 0.0), ("dt", -1e-3), ("t_final", 0.0), ("dt", float("nan")),
                                          ("t_final", float("inf"))])
def test_scenario_time_fields(ex1, field, value):
    with pytest.raises(ct.ScenarioError, match=rf"Scenario\.{field} = {value!r}"):
        _replace(ex1, **{field: value})


def test_channel_counts(ex1):
    with pytest.raises(ct.ScenarioError, match=r"Scenario\.kc has 2 channels; the plant has n = 3"):
        _replace(ex1, kc=ct.sines([4.0, 4.0], [0.3, 1.0], [0.2, 1.0]))
    with pytest.raises(ct.ScenarioError, match=r"Scenario\.kb has 4 channels"):
        _replace(ex1, kb=ct.constant([3.0] * 4))
    with pytest.raises(ct.ScenarioError, match="reference has 2 channels"):
        _replace(ex1, reference=ct.constant([0.0, 0.0]))
    with pytest.raises(ct.ScenarioError, match="centres for 3 inputs"):
        _replace(ex1, fuzzy=ct.FuzzyBasis(centres=torch.zeros(7, 3, dtype=F64)))


def _plant(drift, diffusion, n=3, r=1):
    return ct.Plant(drift=drift, diffusion=diffusion, n=n, r=r)


def test_plant_wrong_shape(ex1):
    good_h = presets.example_1_diffusion
    with pytest.raises(ct.ScenarioError, match=r"Plant\.drift returned shape \(2, 2\) .* expected \(2, 3\)"):
        _replace(ex1, plant=_plant(lambda t, x: x[:, :2], good_h))
    with pytest.raises(ct.ScenarioError, match=r"Plant\.diffusion returned shape \(2, 3\) .* expected \(2, 3, 1\)"):
        _replace(ex1, plant=_plant(presets.example_1_drift, lambda t, x: x))
    with pytest.raises(ct.ScenarioError, match=r"Plant\.diffusion .* expected \(2, 3, 2\)"):
        _replace(ex1, plant=_plant(presets.example_1_drift, good_h, r=2))


def test_plant_wrong_dtype_type_or_failure(ex1):
    good_h = presets.example_1_diffusion
    with pytest.raises(ct.ScenarioError, match=r"Plant\.drift returned dtype torch\.float32"):
        _replace(ex1, plant=_plant(lambda t, x: x.float(), good_h))
    with pytest.raises(ct.ScenarioError, match=r"Plant\.drift returned ndarray"):
        _replace(ex1, plant=_plant(lambda t, x: x.numpy(), good_h))
    with pytest.raises(ct.ScenarioError, match=r"Plant\.diffusion\(t, x\) raised ZeroDivisionError"):
        _replace(ex1, plant=_plant(presets.example_1_drift, lambda t, x: 1 / 0))
    with pytest.raises(ct.ScenarioError, match="non-finite"):
        _replace(ex1, plant=_plant(lambda t, x: x / 0.0, good_h))


@pytest.mark.parametrize("kw, match", [(dict(n=1), r"Plant\.n = 1"), (dict(n=3, r=0), r"Plant\.r = 0"),
                                       (dict(n=2.0), r"Plant\.n = 2\.0")])
def test_plant_fields(kw, match):
    with pytest.raises(ct.ScenarioError, match=match):
        ct.Plant(drift=presets.example_1_drift, diffusion=presets.example_1_diffusion, **kw)


def test_plant_needs_callables():
    with pytest.raises(ct.ScenarioError, match="callables"):
        ct.Plant(drift=None, diffusion=presets.example_1_diffusion, n=3)


def test_scenario_is_frozen(ex1):
    with pytest.raises(dataclasses.FrozenInstanceError):
        ex1.dt = 1e-4


def test_with_controller_sets_r0_to_zero_only_without_compensation(ex1):
    off = ex1.with_controller(options=ct.ControllerOptions(compensation=False))
    assert off.initial.r.tolist() == [0.0] * 3 and off.options.compensation is False
    assert off.initial.x.tolist() == ex1.initial.x.tolist() and off.command_filter == ex1.command_filter
    fo = ex1.with_controller(command_filter=ct.FirstOrderFilter(tau=0.05))
    assert fo.initial.r.tolist() == ex1.initial.r.tolist() and fo.command_filter.tau == 0.05
    assert fo.options == ex1.options
