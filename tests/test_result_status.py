"""Result's vocabulary: why each path stopped (PathStatus), which engine ran (EngineInfo), and
the metrics' one return type."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import cfc_torch as C
from cfc_torch import EngineKind, PathStatus
from cfc_torch.noise import make_noise

F64 = torch.float64


def _kicked(ex1, value: float, path: int, k: int = 50, paths: int = 3, steps: int = 100, **kw):
    """Noise with one huge increment ε_k of one path (the others untouched)."""
    eps = make_noise(steps, paths, 1, seed=3)
    eps[k, path, 0] = value
    return C.simulate(ex1, ex1.paper_gains, t_final=steps * 1e-3, noise=eps, record_every=None, **kw)


def _agree(res):
    assert res.status.dtype == torch.int64 and res.status.shape == res.failed.shape
    assert torch.equal(res.failed, res.status != PathStatus.OK)


def _exploding_drift(t, x):
    """Paper example 1's drift until t = 0.05 s, then +inf: every Euler candidate after it is inf."""
    f = C.presets.example_1_drift(t, x)
    return torch.where(t >= 0.05, torch.full_like(f, torch.inf), f)


def test_a_noise_kick_past_the_barrier_is_barrier_crossed(ex1):
    res = _kicked(ex1, 1e4, path=1)
    assert res.status.tolist() == [PathStatus.OK, PathStatus.BARRIER_CROSSED, PathStatus.OK]
    assert float(res.t_failed[1]) == pytest.approx(0.051, abs=1e-12)
    _agree(res)


def test_a_state_beyond_the_limit_is_state_limit_before_barrier(ex1):
    # the kick puts x_1 near 2e6 at t_51: beyond state_limit = 1e6, and beyond its barrier too;
    # the state limit is the reason reported
    res = _kicked(ex1, 1e9, path=0)
    assert res.status.tolist() == [PathStatus.STATE_LIMIT, PathStatus.OK, PathStatus.OK]
    _agree(res)
    # with the limit raised the same path stops at its barrier
    high = _kicked(ex1, 1e9, path=0, state_limit=1e12)
    assert high.status.tolist() == [PathStatus.BARRIER_CROSSED, PathStatus.OK, PathStatus.OK]
    _agree(high)


def test_a_plant_that_explodes_is_non_finite(ex1):
    sc = dataclasses.replace(ex1, plant=dataclasses.replace(ex1.plant, drift=_exploding_drift))
    res = C.simulate(sc, sc.paper_gains, t_final=0.1, n_paths=3, seed=0)
    assert (res.status == PathStatus.NON_FINITE).all()
    # the candidate from t = 0.05 is non-finite: failed at t_{k+1}, frozen at its last finite state
    assert torch.allclose(res.t_failed, torch.full_like(res.t_failed, 0.051), rtol=0, atol=1e-12)
    assert torch.isfinite(res.x).all() and torch.isfinite(res.int_e2).all()
    _agree(res)


def _population_with_a_narrow_barrier(sc):
    """Two candidates: the paper's gains, and the same gains with kb_1 = 0.05 < |ξ_1(0)| = 0.09."""
    kb = C.BarrierBounds(offset=torch.tensor([[3.4, 3.9, 6.5], [0.05, 3.9, 6.5]], dtype=F64),
                         amplitude=torch.zeros(2, 3, 1, dtype=F64), omega=torch.ones(3, 1, dtype=F64))
    return dataclasses.replace(sc.paper_gains, kb=kb)


def test_gains_whose_barrier_is_crossed_at_the_start(ex1):
    res = C.simulate(ex1, _population_with_a_narrow_barrier(ex1), t_final=0.02, n_paths=4, seed=0, record_every=None)
    assert res.status.shape == (2, 4)
    assert (res.status[0] == PathStatus.OK).all() and (res.status[1] == PathStatus.BARRIER_CROSSED).all()
    assert (res.t_failed[1] == 0).all()
    _agree(res)
    stopped = [m["stopped"] for m in res.metrics_per_candidate()]
    assert stopped == [{"BARRIER_CROSSED": 0, "NON_FINITE": 0, "STATE_LIMIT": 0},
                       {"BARRIER_CROSSED": 4, "NON_FINITE": 0, "STATE_LIMIT": 0}]


# ------------------------------------------------------------------------ the packed engines
def test_status_goes_through_the_packed_engines(ex1, fake_compiler):
    """The engines carry the status row in their packed state: forward and adjoint give the eager codes."""
    sc = dataclasses.replace(ex1)  # its own object: its own engine
    g = _population_with_a_narrow_barrier(sc)
    eps = make_noise(60, 3, 1, seed=3)
    eps[30, 1, 0] = 1e4
    kw = dict(t_final=0.06, noise=eps, record_every=None)
    with torch.no_grad():
        plain = C.simulate(sc, g, **kw)
        fast = C.simulate(sc, g, compile=True, **kw)
    c = sc.paper_gains.c.clone().requires_grad_(True)
    adj = C.simulate(sc, dataclasses.replace(g, c=c), compile=True, **kw)
    assert fast.engine.kind is EngineKind.COMPILED and adj.engine.kind is EngineKind.COMPILED_ADJOINT
    assert plain.status.tolist() == [[0, 1, 0], [1, 1, 1]]
    for res in (fast, adj):
        assert torch.equal(res.status, plain.status)
        _agree(res)


def test_engine_kinds_and_their_text(ex1, fake_compiler, monkeypatch):
    sc = dataclasses.replace(ex1)
    kw = dict(t_final=0.02, n_paths=2, seed=0, record_every=None)
    with torch.no_grad():
        eager = C.simulate(sc, sc.paper_gains, **kw)
        compiled = C.simulate(sc, sc.paper_gains, compile=True, **kw)
    c = sc.paper_gains.c.clone().requires_grad_(True)
    adjoint = C.simulate(sc, dataclasses.replace(sc.paper_gains, c=c), compile=True, **kw)
    recorded = C.simulate(sc, dataclasses.replace(sc.paper_gains, c=c), compile=True, **{**kw, "record_every": 1})
    cases = [(eager, EngineKind.EAGER, None, "eager"),
             (compiled, EngineKind.COMPILED, None, "compiled"),
             (adjoint, EngineKind.COMPILED_ADJOINT, None, "compiled + adjoint")]
    for res, kind, reason, text in cases:
        assert (res.engine.kind, res.engine.fallback_reason, str(res.engine)) == (kind, reason, text)
    assert recorded.engine.kind is EngineKind.EAGER
    assert "record_every=None" in recorded.engine.fallback_reason
    assert str(recorded.engine) == f"eager ({recorded.engine.fallback_reason})"
    monkeypatch.setenv("CFC_TORCH_NO_COMPILE", "1")
    with torch.no_grad():
        off = C.simulate(sc, sc.paper_gains, compile=True, **kw)
    assert (off.engine.kind, off.engine.fallback_reason) == (EngineKind.EAGER, "compile disabled by CFC_TORCH_NO_COMPILE")
    assert str(off.engine) == "eager (compile disabled by CFC_TORCH_NO_COMPILE)"
    # with a gradient the adjoint runs on the eager step and says so, with the same gradient
    c_off = c.detach().clone().requires_grad_(True)
    grad_off = C.simulate(sc, dataclasses.replace(sc.paper_gains, c=c_off), compile=True, **kw)
    assert (grad_off.engine.kind, grad_off.engine.fallback_reason) == (EngineKind.EAGER,
                                                                       "compile disabled by CFC_TORCH_NO_COMPILE")
    (g_off,) = torch.autograd.grad(grad_off.int_e2.mean(), [c_off])
    c_ref = c.detach().clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad(C.simulate(sc, dataclasses.replace(sc.paper_gains, c=c_ref), **kw).int_e2.mean(),
                                   [c_ref])
    torch.testing.assert_close(g_off, g_ref, rtol=1e-9, atol=1e-14)


def test_a_compiler_failure_falls_back_with_its_reason(ex1, fake_compiler):
    fake_compiler(fail_cpp=True, fail_python=True)
    sc = dataclasses.replace(ex1)
    with torch.no_grad():
        res = C.simulate(sc, sc.paper_gains, t_final=0.02, n_paths=2, seed=0, record_every=None, compile=True)
    assert res.engine.kind is EngineKind.EAGER
    assert res.engine.fallback_reason == "compile failed: RuntimeError: C++ compile failed: no compiler (simulated)"
    assert str(res.engine) == f"eager ({res.engine.fallback_reason})"


def test_engine_text_comparisons_still_work_with_a_deprecation_warning():
    info = C.EngineInfo(kind=EngineKind.COMPILED_ADJOINT)
    with pytest.warns(DeprecationWarning, match="EngineInfo"):
        assert info == "compiled + adjoint"
    with pytest.warns(DeprecationWarning):
        assert info.startswith("compiled")
    with pytest.warns(DeprecationWarning):
        assert "adjoint" in info
    assert info == C.EngineInfo(kind=EngineKind.COMPILED_ADJOINT) and info != C.EngineInfo(kind=EngineKind.COMPILED)
    with pytest.raises(TypeError, match="EngineKind"):
        C.EngineInfo(kind="compiled")


# ------------------------------------------------------------------------------- metrics
def test_metrics_have_one_type_per_method(ex1):
    one = C.simulate(ex1, ex1.paper_gains, t_final=0.02, n_paths=3, seed=0, record_every=None)
    pop = C.simulate(ex1, _population_with_a_narrow_barrier(ex1), t_final=0.02, n_paths=3, seed=0, record_every=None)
    per_one, per_pop = one.metrics_per_candidate(), pop.metrics_per_candidate()
    assert isinstance(per_one, list) and len(per_one) == 1 and isinstance(per_pop, list) and len(per_pop) == 2
    assert one.metrics() == per_one[0]
    assert per_pop[0]["failed_fraction"] == 0.0 and per_pop[1]["failed_fraction"] == 1.0
    with pytest.warns(DeprecationWarning, match="metrics_per_candidate"):
        old = pop.metrics()
    assert old == per_pop
    assert (one.population, pop.population) == (None, 2)


def test_metrics_print_as_a_short_rounded_table_and_keep_the_numbers():
    sc = C.presets.paper_example_1()
    res = C.simulate(sc, sc.paper_gains, t_final=0.1, n_paths=4, seed=0, compile=False, record_every=None)
    m = res.metrics()
    d = m.to_dict()
    assert type(d) is dict and d == dict(m) and isinstance(m, C.Metrics)
    lines = str(m).splitlines()
    assert [ln.split()[0] for ln in lines] == list(d)  # one metric per line, in order
    rms = next(ln for ln in lines if ln.startswith("rms_e "))
    assert rms.split()[1] == f"{d['rms_e']:.4g}" and len(rms.split()[1]) <= 8  # rounded, the dict keeps all digits
    assert repr(m) == str(m) and max(map(len, lines)) <= 80
