"""The compiled engine against the eager loop beyond paper example 1 in float64 with one candidate.

Three shapes, each compiled once (compiling costs 15-60 s, more on a busy machine): a population
of P = 3 in float32 (forward); a user plant with n = 2 states and r = 2 Wiener channels under
the implicit Levant filter, P = 2 (forward and the fused adjoint's gradient); the same kind of
plant with r = 1 under the first-order filter (forward and gradient). Each also checks that simulate leaves the
process as it found it (compiler stance, warning filters, threads, dynamo limits, umask). All
three are slow tests (each a graph of its own); the fast suite compiles one graph, in
tests/test_fast_path.py, which checks the process state too.
"""

from __future__ import annotations

import pytest
import torch

import cfc_torch as C

SUMMARIES = ("int_e2", "int_e2_late", "int_u2", "int_v2", "barrier_x", "barrier_xi", "max_abs_e", "max_abs_u",
             "peak_x", "peak_xi", "min_margin_x", "min_margin_xi")


def _plant_n2(r: int) -> C.Plant:
    def drift(t, x):
        x1, x2 = x.T
        return torch.stack([0.1 * torch.sin(x1), -x1 - 0.5 * x2 + 0.2 * x1 * x2], dim=0).T

    def diffusion(t, x):
        x1, x2 = x.T
        if r == 1:
            return torch.stack([0.05 * torch.cos(x1), 0.1 + 0.0 * x2], dim=0).T[..., None]
        rows = [0.05 * torch.cos(x1), 0.02 + 0.0 * x1, 0.1 + 0.0 * x2, 0.05 * torch.sin(x2)]
        return torch.stack(rows, dim=0).T.reshape(-1, 2, 2)  # row i is h_i^T over the 2 channels

    return C.Plant(drift=drift, diffusion=diffusion, n=2, r=r, name=f"n2-r{r}")


def _scenario_n2(r: int, command_filter) -> C.Scenario:
    return C.Scenario(
        plant=_plant_n2(r),
        reference=C.sines([0.0], [0.5], [1.0]),
        kc=C.sines([2.0, 4.0], [0.2, 0.5], [0.5, 1.0]),
        kb=C.sines([1.5, 3.0], [0.1, 0.3], [0.5, 1.0]),
        dead_zone=C.DeadZone(c_r=0.3, c_l=-0.5, m_r=1.0, m_l=1.2),
        initial=C.InitialState(x=[0.3, -0.2], theta=[0.1, 0.1], r=[0.0, 0.0]),
        command_filter=command_filter,
        name=f"matrix-n2-r{r}-{type(command_filter).__name__}",
    )


def _population(values: dict[str, list], requires_grad: bool) -> tuple[dict[str, torch.Tensor], C.Gains]:
    leaves = {k: torch.tensor(v, dtype=torch.float64, requires_grad=requires_grad) for k, v in values.items()}
    return leaves, C.Gains(**leaves)


def _cost(res) -> torch.Tensor:
    return (res.int_e2.mean() + 1e-3 * res.int_u2.mean() + res.barrier_x.mean() + res.barrier_xi.mean()
            + res.peak_x.sum() + res.max_abs_e.mean())


def _compare(fast, plain, rtol, atol):
    for name in SUMMARIES:
        torch.testing.assert_close(getattr(fast, name), getattr(plain, name), rtol=rtol, atol=atol, msg=name)
    assert torch.equal(fast.violated, plain.violated) and torch.equal(fast.failed, plain.failed)


@pytest.mark.slow  # a graph of its own: a cold compile costs the fast suite about a minute
def test_a_float32_population_of_three(process_state):
    sc = C.presets.paper_example_1()
    pg = sc.paper_gains
    gains = C.Gains(c=[[5.7] * 3, [2.0] * 3, [1.6] * 3], a=pg.a, gamma=pg.gamma, sigma=pg.sigma,
                    zeta=[20.0, 9.0, 12.0])
    kw = {"t_final": 0.12, "n_paths": 5, "seed": 13, "record_every": None, "dtype": torch.float32}
    before = process_state()
    with torch.no_grad():
        plain = C.simulate(sc, gains, **kw)
        fast = C.simulate(sc, gains, compile=True, **kw)
    assert str(fast.engine) == "compiled", fast.engine
    assert fast.int_e2.shape == (3, 5) and fast.int_e2.dtype == torch.float32
    assert not torch.equal(fast.int_e2[0], fast.int_e2[1]), "the candidates should differ"
    _compare(fast, plain, rtol=2e-4, atol=1e-6)  # float32: the fused kernels round differently
    assert process_state() == before


@pytest.mark.parametrize("r,command_filter,values", [
    (2, C.ImplicitLevantFilter(), {"c": [[3.0, 3.0], [2.0, 2.5]], "a": [2.0, 2.0], "gamma": [[1.0, 1.0], [0.5, 2.0]],
                                   "sigma": [0.1, 0.1], "zeta": [20.0, 12.0], "zeta_m": [180.0, 70.0]}),
    pytest.param(1, C.FirstOrderFilter(tau=0.02), {"c": [3.0, 2.0], "a": [2.0, 1.5], "gamma": [1.0, 1.0],
                                                   "sigma": [0.1, 0.2], "zeta": 20.0}, marks=pytest.mark.slow),
], ids=["n2-r2-implicit-P2", "n2-r1-first-order"])
@pytest.mark.slow
def test_values_and_gradients_on_a_two_state_plant(r, command_filter, values, process_state):
    sc = _scenario_n2(r, command_filter)
    kw = {"t_final": 0.15, "n_paths": 4, "seed": 21, "record_every": None}
    before = process_state()
    with torch.no_grad():
        plain = C.simulate(sc, C.Gains(**values), **kw)
        fast = C.simulate(sc, C.Gains(**values), compile=True, **kw)
    assert str(fast.engine) == "compiled", fast.engine
    _compare(fast, plain, rtol=1e-10, atol=1e-10)
    grads = []
    for compile in (False, True):
        leaves, gains = _population(values, requires_grad=True)
        res = C.simulate(sc, gains, compile=compile, **kw)
        _cost(res).backward()
        grads.append({k: v.grad for k, v in leaves.items()})
        assert str(res.engine) == ("compiled + adjoint" if compile else "eager"), res.engine
    unused = {"zeta", "zeta_m"} if isinstance(command_filter, C.FirstOrderFilter) else set()  # no ζ in it
    for k, g in grads[0].items():
        if k in unused:  # eager autograd leaves no gradient, the fused adjoint a zero one
            assert g is None and (grads[1][k] is None or not bool(grads[1][k].any())), k
            continue
        assert bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0, k
        torch.testing.assert_close(grads[1][k], g, rtol=1e-8, atol=1e-12, msg=k)
    assert process_state() == before
