"""The fast path (torch.compile + fused VJP adjoint) equals the plain eager path.

Values and gradients on a short horizon, in float64. One scenario object is shared so
that the compiled functions are built once for the module (compiling costs ~30-60 s).
"""

from __future__ import annotations

import pytest
import torch

import cfc_torch as C

STEPS, PATHS = 150, 6
BOOKKEEPING_STEPS = 60  # the adjoint's bookkeeping tests: several segments, no long horizon needed


@pytest.fixture(scope="module")
def scenario():
    return C.presets.paper_example_1()


def _gains(sc, requires_grad: bool):
    pg = sc.paper_gains
    leaves = {k: getattr(pg, k).clone().requires_grad_(requires_grad) for k in ("c", "a", "gamma", "sigma", "zeta")}
    leaves["zeta_m"] = C.gains.default_zeta_m(pg.zeta).clone().requires_grad_(requires_grad)
    base = C.BarrierBounds.from_signal(sc.kb)
    kb = {"kb_offset": base.offset.clone().requires_grad_(requires_grad),
          "kb_amplitude": base.amplitude.clone().requires_grad_(requires_grad)}
    bounds = C.BarrierBounds(offset=kb["kb_offset"], amplitude=kb["kb_amplitude"], omega=base.omega, phase=base.phase)
    return {**leaves, **kb}, C.Gains(**leaves, kb=bounds)


def _cost(res):
    # Every differentiable summary enters, so every part of the adjoint is exercised.
    return (res.int_e2.mean() + 1e-3 * res.int_u2.mean() + 1e-4 * res.int_v2.mean() + res.barrier_x.mean()
            + res.barrier_xi.mean() + res.peak_x.sum() + res.peak_xi.sum() + res.max_abs_e.mean()
            + 1e-3 * res.max_abs_u.mean() - res.min_margin_x.sum() * 1e-2 + res.int_e2_late.mean())


SUMMARIES = ("int_e2", "int_e2_late", "int_u2", "int_v2", "barrier_x", "barrier_xi", "max_abs_e", "max_abs_u",
             "max_abs_v", "peak_x", "peak_xi", "min_margin_x", "min_margin_xi", "t_failed", "t_violated")


# The two tests that compile the forward at PATHS paths run in one pytest-xdist worker
# (scripts/test.sh: --dist loadgroup), which compiles that graph once for both.
COMPILED_FORWARD = pytest.mark.xdist_group("compiled-forward-f64")


@COMPILED_FORWARD
def test_forward_values_agree(scenario, process_state):
    kw = dict(t_final=STEPS * 1e-3, n_paths=PATHS, seed=3, record_every=None)
    before = process_state()
    with torch.no_grad():
        plain = C.simulate(scenario, scenario.paper_gains, **kw)
        fast = C.simulate(scenario, scenario.paper_gains, compile=True, **kw)
    assert str(fast.engine) == "compiled", fast.engine
    assert str(plain.engine) == "eager"
    for name in SUMMARIES:
        torch.testing.assert_close(getattr(fast, name), getattr(plain, name), rtol=1e-10, atol=1e-10, msg=name)
    assert torch.equal(fast.violated, plain.violated) and torch.equal(fast.failed, plain.failed)
    assert process_state() == before  # simulate, and its compiling where this test compiles, left the process as it was


@pytest.mark.slow
def test_gradients_agree(scenario):
    kw = dict(t_final=STEPS * 1e-3, n_paths=PATHS, seed=4, record_every=None)
    grads = []
    for compile in (False, True):
        leaves, G = _gains(scenario, True)
        res = C.simulate(scenario, G, compile=compile, checkpoint_every=40, **kw)
        _cost(res).backward()
        grads.append({k: v.grad.clone() for k, v in leaves.items()})
        if compile:
            assert str(res.engine) == "compiled + adjoint", res.engine
    for k in grads[0]:
        assert torch.isfinite(grads[0][k]).all()
        assert grads[0][k].abs().sum() > 0, f"d cost / d {k} is zero: the test would not see a wrong adjoint"
        torch.testing.assert_close(grads[1][k], grads[0][k], rtol=1e-8, atol=1e-12, msg=k)


def test_adjoint_segment_length_does_not_change_the_gradient(scenario, fake_compiler):
    # The adjoint's bookkeeping (segments, stores, recomputation) is the same for compiled and
    # uncompiled step functions: the stand-in compiler keeps this test free of a VJP compile.
    kw = dict(t_final=BOOKKEEPING_STEPS * 1e-3, n_paths=PATHS, seed=5, record_every=None, compile=True)
    out = []
    for seg in (7, 1000, 1, None):  # None: auto, which stores every state (segment 1) at this size
        leaves, G = _gains(scenario, True)
        _cost(C.simulate(scenario, G, checkpoint_every=seg, **kw)).backward()
        out.append(leaves["c"].grad.clone())
    for o in out[1:]:
        torch.testing.assert_close(o, out[0], rtol=1e-12, atol=1e-14)


def test_two_rollouts_alive_at_once_keep_their_own_states(scenario, fake_compiler):
    # (The stand-in compiler: this is the adjoint's bookkeeping, not the kernels.)
    # A finished backward hands its state store to the next rollout (cfc_torch._adjoint._SPARE):
    # two rollouts whose backward has not run yet must not share it.
    from cfc_torch import _adjoint

    kw = dict(t_final=BOOKKEEPING_STEPS * 1e-3, n_paths=PATHS, record_every=None, compile=True)
    alone = []
    for seed in (11, 12):
        leaves, G = _gains(scenario, True)
        _cost(C.simulate(scenario, G, seed=seed, **kw)).backward()
        alone.append(leaves["c"].grad.clone())
    assert _adjoint._SPARE, "a finished backward should leave its store as the spare"
    leaves, G = _gains(scenario, True)
    both = _cost(C.simulate(scenario, G, seed=11, **kw)) + _cost(C.simulate(scenario, G, seed=12, **kw))
    both.backward()
    torch.testing.assert_close(leaves["c"].grad, alone[0] + alone[1], rtol=1e-12, atol=1e-14)
    leaves, G = _gains(scenario, True)
    _cost(C.simulate(scenario, G, seed=11, **kw)).backward()  # reuses the spare store
    assert torch.equal(leaves["c"].grad, alone[0])
    C.release_workspace()
    assert not _adjoint._SPARE


@COMPILED_FORWARD
def test_one_engine_serves_several_path_counts_and_strided_noise(scenario):
    # Compiled loops skip dynamo's guards after one guarded call (Engine.unguarded); calls with
    # another number of paths, and noise that is not contiguous, must still pick the right graph.
    kw = dict(t_final=0.04, record_every=None)
    with torch.no_grad():
        for M in (PATHS, 5, PATHS):  # PATHS: the graph test_forward_values_agree compiles
            eps = C.make_noise(40, M, seed=M, dtype=torch.float64)
            strided = eps.transpose(0, 1).contiguous().transpose(0, 1)  # same values, other strides
            assert not strided.is_contiguous()
            fast = C.simulate(scenario, scenario.paper_gains, noise=strided, compile=True, **kw)
            plain = C.simulate(scenario, scenario.paper_gains, noise=eps, **kw)
            assert str(fast.engine) == "compiled"
            torch.testing.assert_close(fast.int_e2, plain.int_e2, rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(fast.peak_x, plain.peak_x, rtol=1e-10, atol=1e-12)


def test_auto_segment_stores_all_states_only_within_the_budget(scenario, monkeypatch):
    from cfc_torch import _adjoint
    from cfc_torch.simulate import _initial_state

    st = _initial_state(scenario, 1, 256, torch.float64, "cpu")
    per_step = sum(t.numel() * t.element_size() for t in st)
    assert _adjoint.auto_segment(st, 30_000) == (1 if per_step * 30_000 <= _adjoint.STORE_ALL_BYTES else 100)
    monkeypatch.setattr(_adjoint, "STORE_ALL_BYTES", per_step * 10)
    assert _adjoint.auto_segment(st, 10) == 1 and _adjoint.auto_segment(st, 11) == 100


def test_disabling_compile_says_so(scenario, monkeypatch):
    monkeypatch.setenv("CFC_TORCH_NO_COMPILE", "1")
    with torch.no_grad():
        res = C.simulate(scenario, scenario.paper_gains, t_final=0.02, n_paths=2, seed=0, compile=True)
    assert "compile disabled" in str(res.engine)


@pytest.mark.slow
def test_recorded_trajectories_agree(scenario):
    kw = dict(t_final=STEPS * 1e-3, n_paths=PATHS, seed=6, record_every=5)
    with torch.no_grad():
        plain = C.simulate(scenario, scenario.paper_gains, **kw)
        fast = C.simulate(scenario, scenario.paper_gains, compile=True, **kw)
    for name in ("t", "x", "xi", "r", "theta", "w", "v", "u"):
        torch.testing.assert_close(getattr(fast, name), getattr(plain, name), rtol=1e-10, atol=1e-10, msg=name)


@pytest.mark.parametrize("fail_cpp,fail_python,expect", [(True, False, "compiled"), (True, True, "eager (compile failed")])
def test_compiler_failures_fall_back_and_say_so(scenario, fake_compiler, fail_cpp, fail_python, expect):
    sc = C.presets.paper_example_1()  # its own object: a fresh engine cache entry
    fake_compiler(fail_cpp=fail_cpp, fail_python=fail_python)
    kw = dict(t_final=0.05, n_paths=3, seed=4, record_every=None)
    with torch.no_grad():
        res = C.simulate(sc, sc.paper_gains, compile=True, **kw)
        plain = C.simulate(sc, sc.paper_gains, **kw)
    assert str(res.engine).startswith(expect), res.engine
    if fail_python:
        assert "no compiler (simulated)" in str(res.engine)
    torch.testing.assert_close(res.int_e2, plain.int_e2, rtol=1e-12, atol=0)


def test_engines_are_cached_by_content_and_the_cache_is_bounded(scenario, monkeypatch):
    import dataclasses

    from cfc_torch import _engine
    from cfc_torch._step import StepConfig

    def cfg(sc, dt=1e-3):
        return StepConfig(scenario=sc, dt=dt, barrier_onset=0.8, state_limit=1e6, brownian_bridge=False)

    monkeypatch.setattr(_engine, "_CACHE", type(_engine._CACHE)())
    eng = _engine.get_engine(cfg(scenario), True)  # torch.compile is lazy: nothing compiles here
    same = dataclasses.replace(scenario, t_final=12.0, kb=C.sines([3.0, 4.0, 6.0], [0.1, 0.2, 0.3], [1, 1, 2]))
    assert _engine.get_engine(cfg(same), True) is eng  # signals and horizon are data, not graph
    other_dz = dataclasses.replace(scenario, dead_zone=C.DeadZone(c_r=0.5, c_l=-1.9, m_r=1.0, m_l=1.2))
    assert _engine.get_engine(cfg(other_dz), True) is not eng  # constants of the graph differ
    assert _engine.get_engine(cfg(scenario, dt=2e-3), True) is not eng
    for k in range(_engine.CACHE_SIZE + 3):
        _engine.get_engine(cfg(scenario, dt=1e-3 * (k + 3)), True)
    assert len(_engine._CACHE) == _engine.CACHE_SIZE


def test_a_second_backward_through_the_fused_adjoint_is_a_clear_error(scenario, fake_compiler):
    leaves, G = _gains(scenario, True)
    res = C.simulate(scenario, G, t_final=0.02, n_paths=2, seed=1, record_every=None, compile=True)
    assert str(res.engine) == "compiled + adjoint"
    loss = res.int_e2.sum()
    loss.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="second backward"):
        loss.backward()
