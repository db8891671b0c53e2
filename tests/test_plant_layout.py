"""The plant is called in the simulator's layout: the same values and gradients as a direct call,
outputs and gradients laid out channels first; and `Plant` checks what its functions return."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import cfc_torch as C
from cfc_torch.plant import Plant, evaluate_channels_first

F64 = torch.float64


def _f(x1, x2, x3):
    return [0.2 * (x2 + x3) + torch.cos(x2), 0.1 * torch.cos((x1 + x3) * x2) + torch.sin(x1 * x3),
            x2 * x3 + torch.sin(x2) * torch.cos(x1)]


# The same drift written in every form the re-layout handles, and the channels-first one.
FORMS = {
    "unbind, stack(dim=-1)": lambda t, x: torch.stack(_f(*x.unbind(-1)), dim=-1),
    "x[..., i], stack(dim=-1)": lambda t, x: torch.stack(_f(x[..., 0], x[..., 1], x[..., 2]), dim=-1),
    "x[:, i], stack(dim=1)": lambda t, x: torch.stack(_f(x[:, 0], x[:, 1], x[:, 2]), dim=1),
    "torch.unbind(dim=-1), cat(dim=-1)": lambda t, x: torch.cat([c[..., None] for c in _f(*torch.unbind(x, dim=-1))],
                                                                dim=-1),
    "x.T, stack(dim=0).T": lambda t, x: torch.stack(_f(*x.T), dim=0).T,
    "untouched ops (x[:, 0:1], x[0], fancy index)": lambda t, x: torch.stack(
        _f(x[:, 0:1].squeeze(1), x[:, [1]].squeeze(1), x[:, 2] + 0 * x[0].sum()), dim=-1),
}


def _direct(fn, xs):
    """The form called on an ordinary (paths, n) tensor, no re-layout."""
    return fn(None, xs.t().contiguous())


@pytest.mark.parametrize("form", list(FORMS))
def test_relaid_call_gives_the_direct_values_and_gradients(form, gen):
    fn = FORMS[form]
    xs = (torch.randn(3, 41, dtype=F64, generator=gen) * 2.0).requires_grad_(True)
    t = torch.zeros((), dtype=F64)
    h = Plant(drift=fn, diffusion=lambda t, x: fn(t, x)[..., None], n=3)
    f_cf, h_cf = evaluate_channels_first(h, t, xs)
    ref = _direct(fn, xs)
    assert torch.equal(f_cf, ref.t()) and torch.equal(h_cf[:, 0], ref.t())
    w = torch.randn(3, 41, dtype=F64, generator=gen)
    g_cf, = torch.autograd.grad((f_cf * w).sum(), xs)
    g_ref, = torch.autograd.grad((ref.t() * w).sum(), xs)
    torch.testing.assert_close(g_cf, g_ref, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("form", ["unbind, stack(dim=-1)", "x[..., i], stack(dim=-1)", "x[:, i], stack(dim=1)",
                                  "torch.unbind(dim=-1), cat(dim=-1)"])
def test_natural_forms_come_back_channels_first_with_channels_first_gradients(form):
    """What makes them fast compiled: no (paths, n) row-major buffer, forward or backward."""
    fn = FORMS[form]
    xs = torch.randn(3, 7, dtype=F64, requires_grad=True)
    plant = Plant(drift=fn, diffusion=lambda t, x: fn(t, x)[..., None], n=3)
    f, h = evaluate_channels_first(plant, torch.zeros((), dtype=F64), xs)
    assert f.is_contiguous() and h.is_contiguous()
    g, = torch.autograd.grad(f.sum(), xs)
    assert g.is_contiguous()
    # a direct call lays both out as (paths, n), row-major: strided rows
    direct = fn(None, xs.t())
    assert not direct.t().is_contiguous()
    assert not torch.autograd.grad(direct.sum(), xs)[0].is_contiguous()
    # outside the plant's call every op runs as written
    assert torch.stack([xs[0], xs[1]], dim=-1).stride() == (2, 1)


# ------------------------------------------------------------------------- Plant's checks
def _scenario_with(ex1, **plant):
    fields = dict(drift=C.presets.example_1_drift, diffusion=C.presets.example_1_diffusion, n=3, r=1,
                  name="custom")
    return dataclasses.replace(ex1, plant=Plant(**{**fields, **plant}))


@pytest.mark.parametrize("drift, message", [
    (lambda t, x: x[:, :2], r"Plant\.drift returned shape \(2, 2\) for x of shape \(2, 3\); expected \(2, 3\)"),
    (lambda t, x: x.sum(-1), r"Plant\.drift returned shape \(2,\) .*expected \(2, 3\)"),
    (lambda t, x: x.float(), r"Plant\.drift returned dtype torch\.float32 on cpu for x of dtype torch\.float64"),
    (lambda t, x: x.detach().numpy(), r"Plant\.drift returned ndarray; expected a torch\.Tensor of shape \(2, 3\)"),
    (lambda t, x: torch.log(x - 0.01), r"Plant\.drift returned non-finite values \(-inf at index \[0, 0\]\) at "
                                       r"x = \[0\.01, 0\.01, 0\.01\], the initial state"),
])
def test_wrong_drift_outputs_name_the_function_and_the_expected_shape(ex1, drift, message):
    with pytest.raises(C.ScenarioError, match=message) as err:
        _scenario_with(ex1, drift=drift)
    assert "[plant 'custom', drift = " in str(err.value)


def test_wrong_diffusion_shape_says_how_to_fix_it(ex1):
    with pytest.raises(C.ScenarioError, match=r"Plant\.diffusion returned shape \(2, 3\) .*expected \(2, 3, 1\) "
                                              r"\(.*for r = 1 append \[\.\.\., None\]\)"):
        _scenario_with(ex1, diffusion=lambda t, x: torch.stack(list(x.unbind(-1)), dim=-1))
    with pytest.raises(C.ScenarioError, match=r"Plant\.diffusion returned shape \(2, 3, 1\) .*expected \(2, 3, 2\)"):
        _scenario_with(ex1, r=2)


def test_an_exception_inside_the_plant_is_a_scenario_error_chained_to_it(ex1):
    def drift(t, x):
        return x * torch.ones(2, dtype=x.dtype)  # a broadcasting bug: (2, 3) * (2,)

    with pytest.raises(C.ScenarioError, match=r"Plant\.drift\(t, x\) raised RuntimeError: .* it must return \(2, 3\) "
                                              r"\[plant 'custom', drift = .*drift\]") as err:
        _scenario_with(ex1, drift=drift)
    assert isinstance(err.value.__cause__, RuntimeError)


def test_plant_fields_must_be_callable():
    with pytest.raises(C.ScenarioError, match=r"Plant\.diffusion = 3\.0; .*must be callables"):
        Plant(drift=C.presets.example_1_drift, diffusion=3.0, n=3)
