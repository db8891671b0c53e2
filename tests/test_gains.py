"""Design gains: validation, broadcasting, populations and JSON round-trip."""

from __future__ import annotations

import json

import pytest
import torch

import cfc_torch as ct
from cfc_torch.gains import default_zeta_m

F64 = torch.float64
PAPER1 = dict(c=[5.7] * 3, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=20.0)


def test_default_zeta_m_is_levant_rule():
    assert float(default_zeta_m(torch.tensor(20.0, dtype=F64))) == pytest.approx(1.1 * (20 / 1.5) ** 2, rel=1e-15)
    g = ct.Gains(**PAPER1)
    *_, zeta, zeta_m = g.broadcast(3, dtype=F64, device="cpu")
    assert float(zeta_m) == pytest.approx(1.1 * (20.0 / 1.5) ** 2, rel=1e-15)
    # an explicit ζ_m overrides the rule
    *_, zm2 = ct.Gains(**PAPER1, zeta_m=7.0).broadcast(3, dtype=F64, device="cpu")
    assert float(zm2) == 7.0


def test_broadcast_shapes_and_scalars():
    g = ct.Gains(c=5.7, a=[1.0, 2.0, 3.0], gamma=1.0, sigma=[0.1, 0.2, 0.3], zeta=20.0)
    c, a, gamma, sigma, zeta, zeta_m = g.broadcast(3, dtype=F64, device="cpu")
    for t in (c, a, gamma, sigma):
        assert t.shape == (1, 3) and t.dtype == F64
    assert zeta.shape == (1, 1) and zeta_m.shape == (1, 1)
    assert c.tolist() == [[5.7, 5.7, 5.7]]
    assert a.tolist() == [[1.0, 2.0, 3.0]]
    assert g.population is None


def test_population_shapes_select_and_stack():
    c = torch.tensor([[5.7] * 3, [3.0] * 3], dtype=F64)
    g = ct.Gains(c=c, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=torch.tensor([20.0, 15.0], dtype=F64))
    assert g.population == 2
    c_b, a_b, *_, zeta, zeta_m = g.broadcast(3, dtype=F64, device="cpu")
    assert c_b.shape == (2, 3) and a_b.shape == (2, 3) and zeta.shape == (2, 1) and zeta_m.shape == (2, 1)
    torch.testing.assert_close(zeta_m[:, 0], default_zeta_m(torch.tensor([20.0, 15.0], dtype=F64)))
    one = g.select(1)
    assert one.population is None
    assert one.c.tolist() == [3.0] * 3 and float(one.zeta) == 15.0
    back = ct.Gains.stack([g.select(0), g.select(1)])
    assert back.population == 2
    assert torch.equal(back.c, g.c) and torch.equal(back.zeta, g.zeta) and back.zeta_m is None
    with pytest.raises(ct.GainsError, match="population"):
        ct.Gains(**PAPER1).select(0)


def test_stack_mixes_default_and_explicit_zeta_m():
    g = ct.Gains.stack([ct.Gains(**PAPER1), ct.Gains(**PAPER1, zeta_m=50.0)])
    torch.testing.assert_close(g.zeta_m, torch.tensor([1.1 * (20 / 1.5) ** 2, 50.0], dtype=F64))
    with pytest.raises(ct.GainsError, match="at least one"):
        ct.Gains.stack([])


def test_population_size_disagreement_is_an_error():
    g = ct.Gains(c=torch.ones(2, 3, dtype=F64) * 5, a=torch.ones(3, 3, dtype=F64), gamma=1.0, sigma=0.1, zeta=20.0)
    with pytest.raises(ct.GainsError, match=r"population size P: \[2, 3\]"):
        _ = g.population


def test_wrong_channel_count():
    g = ct.Gains(c=[5.7, 5.7], a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=20.0)
    with pytest.raises(ct.GainsError, match=r"Gains\.c has 2 channels.*n = 3"):
        g.broadcast(3, dtype=F64, device="cpu")


@pytest.mark.parametrize("field", ["c", "a", "gamma", "sigma", "zeta", "zeta_m"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 0.0, -1.0])
def test_bad_gain_values_name_field_and_value(field, bad):
    kw = dict(PAPER1, zeta_m=100.0)
    if field in ("zeta", "zeta_m"):
        kw[field] = bad
    else:
        kw[field] = [1.0, bad, 1.0]
    with pytest.raises(ct.GainsError) as info:
        ct.Gains(**kw)
    msg = str(info.value)
    assert f"Gains.{field} = " in msg
    assert repr(bad) in msg or str(bad) in msg
    assert isinstance(info.value, ValueError)


def test_non_numeric_and_badly_shaped_gains():
    with pytest.raises(ct.GainsError, match=r"Gains\.c = 'abc' is not numeric"):
        ct.Gains(**dict(PAPER1, c="abc"))
    with pytest.raises(ct.GainsError, match=r"Gains\.a has shape \(2, 2, 3\)"):
        ct.Gains(**dict(PAPER1, a=torch.ones(2, 2, 3, dtype=F64)))
    with pytest.raises(ct.GainsError, match=r"Gains\.zeta has shape \(2, 2\)"):
        ct.Gains(**dict(PAPER1, zeta=torch.full((2, 2), 20.0, dtype=F64)))
    with pytest.raises(ct.GainsError, match="not finite"):
        ct.Gains.uniform(3, c=float("nan"), a=1.0, gamma=1.0, sigma=1.0, zeta=1.0)


def test_uniform_gains():
    g = ct.Gains.uniform(3, c=5.0, a=7.0, gamma=1.0, sigma=1.2, zeta=25.0)
    assert g.c.tolist() == [5.0] * 3 and g.sigma.tolist() == [1.2] * 3 and float(g.zeta) == 25.0 and g.zeta_m is None


@pytest.mark.parametrize("zeta_m", [None, 123.5])
def test_json_round_trip(zeta_m):
    g = ct.Gains(c=[5.7, 4.1, 3.3], a=[2.0, 0.5, 1.5], gamma=[1.0, 2.0, 3.0], sigma=[0.1, 1.2, 1.4], zeta=20.0,
                 zeta_m=zeta_m)
    text = g.to_json()
    data = json.loads(text)
    assert set(data) == {"c", "a", "gamma", "sigma", "zeta", "zeta_m"}
    back = ct.Gains.from_json(text)
    for name in ("c", "a", "gamma", "sigma", "zeta"):
        assert torch.equal(getattr(back, name), getattr(g, name))
    if zeta_m is None:
        assert back.zeta_m is None
    else:
        assert float(back.zeta_m) == zeta_m
    # a cfc-tune output file wraps the gains
    wrapped = ct.Gains.from_json(json.dumps({"gains": data, "cost": 0.3}))
    assert torch.equal(wrapped.c, g.c)
    assert ct.Gains.from_dict(g.to_dict()).to_dict() == g.to_dict()


def test_json_round_trip_population_and_grad_tensors():
    c = torch.tensor([[5.7] * 3, [3.0] * 3], dtype=F64, requires_grad=True)
    g = ct.Gains(c=c, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=torch.tensor([20.0, 15.0], dtype=F64))
    back = ct.Gains.from_json(g.to_json())
    assert back.population == 2
    assert torch.equal(back.c, c.detach()) and torch.equal(back.zeta, g.zeta)


def test_json_errors():
    with pytest.raises(ct.GainsError, match="does not parse"):
        ct.Gains.from_json("{not json")
    with pytest.raises(ct.GainsError, match=r"lacks keys \['zeta'\]"):
        ct.Gains.from_dict({k: v for k, v in PAPER1.items() if k != "zeta"})
    with pytest.raises(ct.GainsError, match=r"unknown keys \['kappa'\]"):
        ct.Gains.from_dict(dict(PAPER1, kappa=1.0))
    with pytest.raises(ct.GainsError, match="must be an object"):
        ct.Gains.from_json("[1, 2, 3]")


def test_broadcast_keeps_the_autograd_graph():
    c = torch.tensor([5.7, 5.7, 5.7], dtype=F64, requires_grad=True)
    zeta = torch.tensor(20.0, dtype=F64, requires_grad=True)
    g = ct.Gains(c=c, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=zeta)
    cb, *_, zb, zmb = g.broadcast(3, dtype=F64, device="cpu")
    (cb.sum() + zmb.sum()).backward()
    assert c.grad.tolist() == [1.0, 1.0, 1.0]
    assert float(zeta.grad) == pytest.approx(2 * 1.1 * 20.0 / 1.5**2, rel=1e-14)  # d ζ_m / d ζ


def test_paper_gains_of_both_presets():
    g1 = ct.presets.paper_example_1().paper_gains
    assert g1.c.tolist() == [5.7] * 3 and g1.a.tolist() == [2.0] * 3 and g1.gamma.tolist() == [1.0] * 3
    assert g1.sigma.tolist() == [0.1] * 3 and float(g1.zeta) == 20.0 and g1.zeta_m is None
    g2 = ct.presets.paper_example_2().paper_gains
    assert g2.c.tolist() == [5.0] * 3 and g2.a.tolist() == [7.0] * 3 and g2.sigma.tolist() == [1.0, 1.2, 1.4]
    assert float(g2.zeta) == 25.0 and g2.zeta_m is None
