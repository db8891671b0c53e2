"""A plant may build its (paths, n) outputs either way: the step's results do not depend on it.

The presets take columns as rows of x.T and return torch.stack(..., dim=0).T (channels first in
memory, faster under torch.compile, see Plant's docstring); the plain way is x.unbind(-1) and
torch.stack(..., dim=-1). Both must give the same plant values, gradients and closed loop.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import cfc_torch as C
from cfc_torch.plant import Plant

F64 = torch.float64


def plain_drift(t, x):
    x1, x2, x3 = x.unbind(-1)
    return torch.stack([0.2 * (x2 + x3) + torch.cos(x2), 0.1 * torch.cos((x1 + x3) * x2) + torch.sin(x1 * x3),
                        x2 * x3 + torch.sin(x2) * torch.cos(x1)], dim=-1)


def plain_diffusion(t, x):
    x1, x2, x3 = x.unbind(-1)
    return torch.stack([0.3 * (0.2 + torch.sin(x1)), 0.3 * x1 * x2, 0.1 * (1.0 + torch.cos(x3))], dim=-1)[..., None]


def _plain_scenario():
    sc = C.presets.paper_example_1()
    return sc, dataclasses.replace(sc, plant=Plant(drift=plain_drift, diffusion=plain_diffusion, n=3, r=1, name="plain"))


def test_preset_plant_equals_the_plain_formulas_with_gradients():
    x = torch.randn(37, 3, dtype=F64, generator=torch.Generator().manual_seed(3)) * 2.0
    t = torch.zeros((), dtype=F64)
    for preset, plain in ((C.presets.example_1_drift, plain_drift), (C.presets.example_1_diffusion, plain_diffusion)):
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        a, b = preset(t, xa), plain(t, xb)
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        w = torch.randn_like(a)
        (a * w).sum().backward()
        (b * w).sum().backward()
        torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-15, atol=1e-15)


def _run(sc, compile):
    pg = sc.paper_gains
    leaves = {k: getattr(pg, k).clone().requires_grad_(True) for k in ("c", "a", "gamma", "sigma", "zeta")}
    res = C.simulate(sc, C.Gains(**leaves), t_final=0.1, n_paths=5, seed=11, record_every=None, dtype=F64,
                     compile=compile)
    (res.int_e2.mean() + 1e-3 * res.int_u2.mean() + res.barrier_x.mean()).backward()
    return res, {k: v.grad for k, v in leaves.items()}


def _agree(a, b):
    (ra, ga), (rb, gb) = a, b
    for name in ("int_e2", "int_u2", "barrier_x", "max_abs_e", "peak_x"):
        torch.testing.assert_close(getattr(ra, name), getattr(rb, name), rtol=1e-12, atol=1e-14)
    for k in ga:
        torch.testing.assert_close(ga[k], gb[k], rtol=1e-10, atol=1e-14)


def test_closed_loop_does_not_depend_on_the_plant_layout_eager():
    preset, plain = _plain_scenario()
    _agree(_run(preset, compile=False), _run(plain, compile=False))


@pytest.mark.slow
def test_closed_loop_does_not_depend_on_the_plant_layout_compiled():
    """The compiled step with a plain-layout plant (strided outputs) equals the eager one."""
    _, plain = _plain_scenario()
    fast = _run(plain, compile=True)
    assert fast[0].engine.startswith("compiled"), fast[0].engine
    _agree(fast, _run(plain, compile=False))
