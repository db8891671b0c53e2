"""The dead-zone input of eq. (2)."""

from __future__ import annotations

import pytest
import torch

import cfc_torch as ct

F64 = torch.float64


def _reference(v: float, c_r: float, c_l: float, m_r: float, m_l: float) -> float:
    if v >= c_r:
        return m_r * (v - c_r)
    if v <= c_l:
        return m_l * (v - c_l)
    return 0.0


@pytest.mark.parametrize("params", [(0.4, -1.9, 1.0, 1.2), (1.0, -3.0, 1.5, 2.0)])
def test_dead_zone_matches_eq2(params):
    dz = ct.DeadZone(c_r=params[0], c_l=params[1], m_r=params[2], m_l=params[3])
    v = torch.linspace(-6.0, 6.0, 241, dtype=F64)
    v = torch.cat([v, torch.tensor(params[:2], dtype=F64)])  # the corners themselves
    u = dz(v)
    want = torch.tensor([_reference(float(x), *params) for x in v], dtype=F64)
    assert u.shape == v.shape and u.dtype == F64
    torch.testing.assert_close(u, want, rtol=0, atol=1e-15)
    # continuous at the corners, zero inside the band
    assert float(dz(torch.tensor(params[0], dtype=F64))) == 0.0
    assert float(dz(torch.tensor(params[1], dtype=F64))) == 0.0


def test_dead_zone_keeps_shape_and_gradient():
    dz = ct.DeadZone(c_r=0.4, c_l=-1.9, m_r=1.0, m_l=1.2)
    v = torch.tensor([[-5.0, 0.0], [0.2, 3.0]], dtype=F64, requires_grad=True)
    u = dz(v)
    assert u.shape == (2, 2)
    u.sum().backward()
    # slopes m_l left of the band, 0 inside, m_r right of it
    assert torch.equal(v.grad, torch.tensor([[1.2, 0.0], [0.0, 1.0]], dtype=F64))


def test_dead_zone_with_huge_values_stays_finite():
    dz = ct.DeadZone(c_r=1e12, c_l=-1e12, m_r=1.0, m_l=1.0)
    v = torch.tensor([-1e6, 0.0, 1e6], dtype=F64, requires_grad=True)
    u = dz(v)
    assert torch.equal(u, torch.zeros(3, dtype=F64))
    u.sum().backward()
    assert torch.isfinite(v.grad).all()


@pytest.mark.parametrize(
    "field, value",
    [("c_r", 0.0), ("c_r", -1.0), ("c_l", 0.0), ("c_l", 0.5), ("m_r", 0.0), ("m_l", -1.0),
     ("c_r", float("nan")), ("m_r", float("inf")), ("c_l", float("-inf"))],
)
def test_dead_zone_rejects_bad_parameters(field, value):
    kw = dict(c_r=0.4, c_l=-1.9, m_r=1.0, m_l=1.2)
    kw[field] = value
    with pytest.raises(ct.ScenarioError, match=rf"DeadZone\.{field} = {value!r}"):
        ct.DeadZone(**kw)
