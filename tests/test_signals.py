"""Signals: value, rate and minimum of sums of sines, constants and user signals."""

from __future__ import annotations

import math

import pytest
import torch

import cfc_torch as ct
from cfc_torch.signals import FunctionSignal, SumOfSines

F64 = torch.float64


def _t(n=101, t_final=7.0):
    return torch.linspace(0.0, t_final, n, dtype=F64)


def test_sines_value_and_rate_match_formula():
    s = ct.sines([4.0, 6.5], [0.3, 2.0], [0.22, 2.0], [0.1, -0.4])
    t = _t()
    val, rate = s.value(t), s.rate(t)
    assert val.shape == (101, 2) and rate.shape == (101, 2)
    assert val.dtype == F64
    for i, (o, a, w, p) in enumerate(((4.0, 0.3, 0.22, 0.1), (6.5, 2.0, 2.0, -0.4))):
        torch.testing.assert_close(val[:, i], o + a * torch.sin(w * t + p), rtol=0, atol=1e-14)
        torch.testing.assert_close(rate[:, i], a * w * torch.cos(w * t + p), rtol=0, atol=1e-14)


def test_rate_is_the_derivative_of_value():
    s = SumOfSines(offset=[0.0], amplitude=[[1.0, 0.2]], omega=[[0.2, 1.0]], phase=[[0.0, 0.3]])
    t = _t(50)
    h = 1e-6
    fd = (s.value(t + h) - s.value(t - h)) / (2 * h)
    torch.testing.assert_close(s.rate(t), fd, rtol=0, atol=1e-8)


def test_sum_of_sines_two_terms_example_2_reference():
    # x_d = sin 0.2t + 0.2 sin t (SPEC §5, example 2)
    s = ct.presets.paper_example_2().reference
    t = _t()
    torch.testing.assert_close(s.value(t)[:, 0], torch.sin(0.2 * t) + 0.2 * torch.sin(t), rtol=0, atol=1e-14)
    torch.testing.assert_close(s.rate(t)[:, 0], 0.2 * torch.cos(0.2 * t) + 0.2 * torch.cos(t), rtol=0, atol=1e-14)


def test_constant_has_zero_rate():
    s = ct.constant([1.5, -2.0, 3.0])
    t = _t(11)
    assert torch.equal(s.value(t), torch.tensor([[1.5, -2.0, 3.0]] * 11, dtype=F64))
    assert torch.equal(s.rate(t), torch.zeros(11, 3, dtype=F64))
    mins, _ = s.minimum(30.0)
    assert mins == [1.5, -2.0, 3.0]


@pytest.mark.parametrize(
    "offset, amp, omega, phase, t_final",
    [
        (2.0, 2.0, 2.0, 0.0, 30.0),  # example 2 kc_3: touches 0 at 3π/4
        (1.6, -0.1, 1.0, 0.0, 30.0),  # example 2 kb_1: negative amplitude, minimum at π/2
        (3.4, 0.2, 1.0, 0.0, 1.0),  # trough (3π/2) beyond the horizon: the endpoint t = 0
        (4.0, 0.3, 0.22, 0.0, 30.0),  # slow sine, trough at 3π/(2·0.22) ≈ 21.4
        (1.0, 0.7, -3.0, 0.5, 5.0),  # negative frequency
        (1.0, 0.7, 3.0, -2.0, 0.3),  # short horizon, minimum at t_final
    ],
)
def test_analytic_minimum_matches_dense_grid(offset, amp, omega, phase, t_final):
    s = ct.sines([offset], [amp], [omega], [phase])
    (m,), (tm,) = s.minimum(t_final)
    grid = torch.linspace(0.0, t_final, 200001, dtype=F64)
    vals = s.value(grid)[:, 0]
    assert m <= float(vals.min()) + 1e-12  # never above the sampled minimum
    assert m == pytest.approx(float(vals.min()), abs=1e-8)
    assert 0.0 <= tm <= t_final
    assert float(s.value(torch.tensor([tm], dtype=F64))[0, 0]) == pytest.approx(m, abs=1e-12)


def test_minimum_of_example_2_kc3_is_zero_at_three_quarter_pi():
    (_, _, m3), (_, _, t3) = ct.presets.paper_example_2().kc.minimum(30.0)
    assert m3 <= 0.0 and m3 == pytest.approx(0.0, abs=1e-12)
    assert t3 == pytest.approx(3 * math.pi / 4, abs=1e-9)


def test_multi_term_minimum_falls_back_to_grid():
    s = SumOfSines(offset=[0.0], amplitude=[[1.0, 0.2]], omega=[[0.2, 1.0]], phase=[[0.0, 0.0]])
    (m,), (tm,) = s.minimum(30.0)
    grid = torch.linspace(0.0, 30.0, 300001, dtype=F64)
    assert m == pytest.approx(float(s.value(grid).min()), abs=1e-4)
    assert float(s.value(torch.tensor([tm], dtype=F64))[0, 0]) == pytest.approx(m, abs=1e-12)


def test_function_signal_passes_through_and_checks_shape():
    fs = FunctionSignal(value_fn=lambda t: torch.stack([t * t, -t], -1),
                        rate_fn=lambda t: torch.stack([2 * t, -torch.ones_like(t)], -1), n=2)
    t = _t(5)
    torch.testing.assert_close(fs.value(t), torch.stack([t * t, -t], -1))
    torch.testing.assert_close(fs.rate(t)[:, 1], -torch.ones(5, dtype=F64))
    mins, times = fs.minimum(2.0)
    assert mins[0] == pytest.approx(0.0, abs=1e-12) and times[0] == pytest.approx(0.0)
    assert mins[1] == pytest.approx(-2.0) and times[1] == pytest.approx(2.0)
    with pytest.raises(ct.ScenarioError, match=r"value_fn.*\(3, 2\)"):
        FunctionSignal(value_fn=lambda t: t, rate_fn=lambda t: torch.stack([t, t], -1), n=2)
    with pytest.raises(ct.ScenarioError, match="rate_fn"):
        FunctionSignal(value_fn=lambda t: torch.stack([t, t], -1), rate_fn=lambda t: 0.0, n=2)


def test_sum_of_sines_rejects_bad_input():
    with pytest.raises(ct.ScenarioError, match="non-finite"):
        ct.sines([1.0], [float("nan")], [1.0])
    with pytest.raises(ct.ScenarioError, match="offset"):
        ct.sines([float("inf")], [1.0], [1.0])
    with pytest.raises(ct.ScenarioError, match="amplitude"):
        SumOfSines(offset=[0.0, 1.0], amplitude=[[1.0], [1.0], [1.0]], omega=[[1.0], [1.0]], phase=[[0.0], [0.0]])
    with pytest.raises(ct.ScenarioError, match="number of terms"):
        SumOfSines(offset=[0.0], amplitude=[[1.0, 2.0]], omega=[[1.0]], phase=[[0.0]])
