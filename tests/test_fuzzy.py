"""Fuzzy basis of Lemma 3, eqs. (73)-(74): φ_l = Π_j μ_l(X_j) / Σ_l' Π_j μ_l'(X_j), S = Σ φ_l²."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

import cfc_torch as ct

F64 = torch.float64
CENTRES = [-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0]


def _direct_phi(X: torch.Tensor, centres=CENTRES, width=1.0) -> torch.Tensor:
    """The plain quotient of eq. (74), written independently of the library."""
    c = torch.tensor(centres, dtype=F64)
    mu = torch.exp(-((X[..., None] - c) ** 2) / (2 * width**2))  # (..., d, N): μ_l(X_j)
    prod = mu.prod(dim=-2)  # (..., N)
    return prod / prod.sum(-1, keepdim=True)


def test_phi_equals_direct_quotient(gen):
    fb = ct.FuzzyBasis()
    X = 4.0 * torch.randn(500, 4, generator=gen, dtype=F64)  # |X| up to ~15: quotient still finite
    direct = _direct_phi(X)
    assert torch.isfinite(direct).all()
    phi = fb.phi(X)
    assert phi.shape == (500, 7)
    torch.testing.assert_close(phi, direct, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(fb.S(X), (direct * direct).sum(-1), rtol=1e-10, atol=1e-14)


def test_phi_is_a_partition_of_unity_and_S_in_unit_interval(gen):
    fb = ct.FuzzyBasis()
    X = 10.0 * torch.randn(2, 300, 4, generator=gen, dtype=F64)
    phi = fb.phi(X)
    assert (phi >= 0).all()
    torch.testing.assert_close(phi.sum(-1), torch.ones(2, 300, dtype=F64), rtol=0, atol=1e-13)
    S = fb.S(X)
    assert S.shape == (2, 300)
    assert (S > 0).all() and (S <= 1.0 + 1e-15).all()
    assert (S >= 1.0 / 7 - 1e-15).all()  # Σ φ² >= 1/N by Cauchy-Schwarz


@pytest.mark.parametrize("scale", [40.0, 1e3, 1e5])
def test_large_inputs_stay_finite(scale, gen):
    fb = ct.FuzzyBasis()
    X = scale * (2 * torch.rand(200, 4, generator=gen, dtype=F64) - 1)
    X[0] = torch.tensor([scale, -scale, scale, -scale], dtype=F64)
    X[1] = scale
    assert torch.isnan(_direct_phi(X[:2])).any()  # the quotient is 0/0 here: why softmax is used
    phi, S = fb.phi(X), fb.S(X)
    assert torch.isfinite(phi).all() and torch.isfinite(S).all()
    assert (S > 0).all() and (S <= 1.0 + 1e-15).all()
    # all inputs far right: the rule centred at 3 wins outright, S -> 1
    assert float(S[1]) == pytest.approx(1.0, abs=1e-12)
    assert float(phi[1, -1]) == pytest.approx(1.0, abs=1e-12)
    # gradients stay finite too
    Xg = X.clone().requires_grad_(True)
    fb.S(Xg).sum().backward()
    assert torch.isfinite(Xg.grad).all()


def test_S_at_origin_hand_value():
    fb = ct.FuzzyBasis()
    # Π_j μ_l(0) = exp(-4 (l-4)² / 2): logits -2 m², m = -3..3
    w = torch.tensor([math.exp(-2.0 * m * m) for m in range(-3, 4)], dtype=F64)
    phi = w / w.sum()
    assert float(fb.S(torch.zeros(4, dtype=F64))) == pytest.approx(float((phi**2).sum()), rel=1e-14)


def test_custom_centres_and_width(gen):
    centres = torch.tensor([[-1.0, 0.0, 1.0, 2.0], [0.5, 0.5, -0.5, 0.0], [2.0, -2.0, 0.0, 1.0]], dtype=F64)
    fb = ct.FuzzyBasis(centres=centres, width=0.7)
    X = torch.randn(50, 4, generator=gen, dtype=F64)
    mu = torch.exp(-((X[:, None, :] - centres) ** 2) / (2 * 0.7**2))  # (50, N, d)
    prod = mu.prod(-1)
    direct = prod / prod.sum(-1, keepdim=True)
    torch.testing.assert_close(fb.phi(X), direct, rtol=1e-10, atol=1e-14)
    assert fb.rules == 3


def test_S_gradcheck(gen):
    fb = ct.FuzzyBasis()
    X = (2.0 * torch.randn(6, 4, generator=gen, dtype=F64)).requires_grad_(True)
    assert gradcheck(fb.S, (X,), eps=1e-6, atol=1e-5, rtol=1e-3)
    assert gradcheck(fb.phi, (X,), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_fuzzy_rejects_bad_parameters():
    with pytest.raises(ct.ScenarioError, match="width"):
        ct.FuzzyBasis(width=0.0)
    with pytest.raises(ct.ScenarioError, match="centres"):
        ct.FuzzyBasis(centres=[0.0, float("nan")])
    with pytest.raises(ct.ScenarioError, match="centres"):
        ct.FuzzyBasis(centres=[])


@pytest.mark.parametrize("basis", [ct.FuzzyBasis(),
                                   ct.FuzzyBasis(centres=[[-1.0, 0.0, 2.0, 0.5], [0.0, 1.0, -2.0, 0.0],
                                                          [1.5, -0.5, 0.0, 3.0]], width=0.7)],
                         ids=["default", "per-input-centres"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_stacked_and_the_rule_by_rule_forms_agree(basis, dtype, gen):
    # S_cols runs stacked eagerly and rule by rule under torch.compile: the same S and gradients,
    # with broadcast inputs (a scalar column, as x_d is) and inputs far from every centre.
    cols = [torch.randn(5, 3, generator=gen, dtype=torch.float64).to(dtype) * s for s in (1.0, 4.0, 60.0)]
    cols = [c.requires_grad_() for c in cols] + [torch.tensor(0.3, dtype=dtype)]
    by_rule = basis._S_by_rule(cols)
    stacked = basis._S_stacked(cols)
    tol = dict(rtol=1e-12, atol=1e-14) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-6)
    assert stacked.shape == by_rule.shape == (5, 3) and bool(torch.isfinite(stacked).all())
    torch.testing.assert_close(stacked, by_rule, **tol)
    g_rule = torch.autograd.grad(by_rule.sum(), cols[:3])
    g_stacked = torch.autograd.grad(stacked.sum(), cols[:3])
    for a, b in zip(g_stacked, g_rule, strict=True):
        torch.testing.assert_close(a, b, **tol)
    torch.testing.assert_close(basis.S_cols(cols), stacked, rtol=0, atol=0)  # eagerly S_cols is the stacked form
