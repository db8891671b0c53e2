"""A plant written the natural way (x.unbind(-1), torch.stack(..., dim=-1)) gives the closed loop of
the same plant written channels first (x.T, torch.stack(..., dim=0).T): values, failures and
gradients, eagerly and compiled (forward and fused adjoint)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest
import torch

import cfc_torch as C
from cfc_torch import EngineKind
from cfc_torch.noise import make_noise

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from plant_layout import channels_first_diffusion, channels_first_drift  # the same plant, channels first

F64 = torch.float64
SUMMARIES = ("int_e2", "int_e2_late", "int_u2", "int_v2", "barrier_x", "barrier_xi", "max_abs_e", "max_abs_u",
             "peak_x", "peak_xi", "min_margin_x", "min_margin_xi", "t_failed", "t_violated")


def natural_drift(t, x):
    x1, x2, x3 = x.unbind(-1)
    return torch.stack([0.2 * (x2 + x3) + torch.cos(x2), 0.1 * torch.cos((x1 + x3) * x2) + torch.sin(x1 * x3),
                        x2 * x3 + torch.sin(x2) * torch.cos(x1)], dim=-1)


def natural_diffusion(t, x):
    return torch.stack([0.3 * (0.2 + torch.sin(x[..., 0])), 0.3 * x[..., 0] * x[..., 1],
                        0.1 * (1.0 + torch.cos(x[..., 2]))], dim=-1)[..., None]


def _scenarios():
    base = C.presets.paper_example_1()
    return {layout: dataclasses.replace(base, plant=C.Plant(drift=f, diffusion=h, n=3, r=1, name=layout))
            for layout, f, h in (("natural", natural_drift, natural_diffusion),
                                 ("channels-first", channels_first_drift, channels_first_diffusion))}


def test_the_preset_plant_is_written_in_the_natural_layout_and_equals_the_channels_first_one(gen):
    x = torch.randn(37, 3, dtype=F64, generator=gen) * 2.0
    t = torch.zeros((), dtype=F64)
    for preset, cf in ((C.presets.example_1_drift, channels_first_drift),
                       (C.presets.example_1_diffusion, channels_first_diffusion)):
        assert torch.equal(preset(t, x), cf(t, x))


def _noise(steps: int, paths: int) -> torch.Tensor:
    eps = make_noise(steps, paths, 1, seed=11)
    eps[steps // 2, 1, 0] = 1e4  # path 1 crosses its barrier: its freezing must agree too
    return eps


def _run(sc, eps, compile: bool, grad: bool):
    pg = sc.paper_gains
    leaves = {k: getattr(pg, k).clone().requires_grad_(grad) for k in ("c", "a", "gamma", "sigma", "zeta")}
    with torch.set_grad_enabled(grad):
        res = C.simulate(sc, C.Gains(**leaves), t_final=eps.shape[0] * 1e-3, noise=eps, record_every=None,
                         compile=compile)
    grads = {}
    if grad:
        (res.int_e2.mean() + 1e-3 * res.int_u2.mean() + res.barrier_x.mean() + res.peak_x.sum()).backward()
        grads = {k: v.grad for k, v in leaves.items()}
    return res, grads


def _agree(a, b, rtol):
    """Same statuses and flags; summaries to rtol and gradients to 1000 rtol (rtol = 0: bit for bit)."""
    (ra, ga), (rb, gb) = a, b
    assert torch.equal(ra.status, rb.status) and torch.equal(ra.failed, rb.failed)
    assert torch.equal(ra.violated, rb.violated)
    atol = 1e-14 if rtol else 0.0
    for name in SUMMARIES:
        torch.testing.assert_close(getattr(ra, name), getattr(rb, name), rtol=rtol, atol=atol, msg=name)
    for k in ga:
        assert ga[k].abs().sum() > 0, k
        torch.testing.assert_close(ga[k], gb[k], rtol=1e3 * rtol, atol=atol, msg=k)


def test_closed_loop_does_not_depend_on_the_plant_layout_eager():
    scs = _scenarios()
    eps = _noise(100, 5)
    runs = {k: _run(sc, eps, compile=False, grad=True) for k, sc in scs.items()}
    assert runs["natural"][0].status.tolist() == [0, C.PathStatus.BARRIER_CROSSED, 0, 0, 0]
    _agree(runs["natural"], runs["channels-first"], rtol=0.0)  # the same ops in the same order


@pytest.mark.slow
def test_closed_loop_does_not_depend_on_the_plant_layout_compiled():
    """Compiled forward and fused adjoint: natural = channels first bit for bit (inductor generates the
    same forward loop for both), and = eager to round-off."""
    scs = _scenarios()
    eps = _noise(100, 5)
    for grad, kind in ((False, EngineKind.COMPILED), (True, EngineKind.COMPILED_ADJOINT)):
        runs = {k: _run(sc, eps, compile=True, grad=grad) for k, sc in scs.items()}
        for res, _ in runs.values():
            assert res.engine.kind is kind, str(res.engine)
        _agree(runs["natural"], runs["channels-first"], rtol=0.0)
        _agree(runs["natural"], _run(scs["natural"], eps, compile=False, grad=grad), rtol=1e-10)
