"""`simulate`: result shapes, recording, summaries, reproducibility, populations, failures,
errors and the SPEC §6 metrics."""

from __future__ import annotations

import dataclasses
import math
import warnings

import pytest
import torch

import cfc_torch as ct
from cfc_torch.noise import make_noise

F64 = torch.float64
TRAJ = ("x", "xi", "r", "theta", "w", "v", "u")
SUMMARIES = ("failed", "t_failed", "violated", "t_violated", "int_e2", "int_e2_late", "int_u2", "int_v2",
             "barrier_x", "barrier_xi", "max_abs_e", "max_abs_u", "max_abs_v", "peak_x", "peak_xi",
             "min_margin_x", "min_margin_xi")


def _assert_same(a: ct.Result, b: ct.Result, fields=TRAJ + SUMMARIES):
    for name in fields:
        ta, tb = getattr(a, name), getattr(b, name)
        assert torch.equal(ta, tb), name


# ---------------------------------------------------------------- shapes and recording
def test_result_shapes(ex1):
    steps, M = 120, 3
    res = ct.simulate(ex1, ex1.paper_gains, t_final=steps * 1e-3, n_paths=M, seed=0)
    assert res.steps == steps and res.dt == 1e-3 and res.t_final == pytest.approx(0.12)
    assert res.t.shape == (steps + 1,)
    torch.testing.assert_close(res.t, torch.arange(steps + 1, dtype=F64) * 1e-3)
    for name in ("x", "xi", "r", "theta", "w"):
        assert getattr(res, name).shape == (steps + 1, M, 3), name
        assert getattr(res, name).dtype == F64
    assert res.v.shape == (steps + 1, M) and res.u.shape == (steps + 1, M)
    for name in SUMMARIES:
        want = (M, 3) if name.startswith(("peak", "min_margin")) else (M,)
        assert getattr(res, name).shape == want, name
    assert res.failed.dtype == torch.bool and res.violated.dtype == torch.bool
    assert res.bridge_crossing is None and res.warnings == ()
    # the first recorded row is the initial state; w[..., 0] is x_d(t)
    assert torch.equal(res.x[0], ex1.initial.x.expand(M, 3))
    torch.testing.assert_close(res.w[:, 0, 0], 0.4 * torch.sin(res.t), rtol=0, atol=1e-15)
    assert torch.equal(res.r[0], ex1.initial.r.expand(M, 3))
    assert torch.equal(res.theta[0], ex1.initial.theta.expand(M, 3))
    assert torch.equal(res.u, ex1.dead_zone(res.v))


def test_population_result_shapes(ex1):
    P, M, steps = 2, 3, 50
    g = ct.Gains.stack([ex1.paper_gains, ct.Gains.uniform(3, c=3.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)])
    res = ct.simulate(ex1, g, t_final=steps * 1e-3, n_paths=M, seed=1)
    assert res.x.shape == (steps + 1, P, M, 3) and res.v.shape == (steps + 1, P, M)
    assert res.int_e2.shape == (P, M) and res.peak_x.shape == (P, M, 3) and res.failed.shape == (P, M)
    m = res.metrics_per_candidate()
    assert isinstance(m, list) and len(m) == P and m[0]["paths"] == M


@pytest.mark.parametrize("every", [1, 7, 25, 200])
def test_record_every_thins_rows(ex1, every):
    steps = 100
    full = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, n_paths=2, seed=4)
    thin = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, n_paths=2, seed=4, record_every=every)
    rows = sorted(set(range(0, steps, every)) | {steps})
    assert thin.t.shape == (len(rows),)
    torch.testing.assert_close(thin.t, torch.tensor(rows, dtype=F64) * 1e-3)
    for name in TRAJ:
        assert torch.equal(getattr(thin, name), getattr(full, name)[rows]), name
    _assert_same(thin, full, SUMMARIES)


def test_record_every_none_keeps_summaries(ex1):
    full = ct.simulate(ex1, ex1.paper_gains, t_final=0.15, n_paths=3, seed=5)
    bare = ct.simulate(ex1, ex1.paper_gains, t_final=0.15, n_paths=3, seed=5, record_every=None)
    assert bare.t is None
    for name in TRAJ:
        assert getattr(bare, name) is None, name
    _assert_same(bare, full, SUMMARIES)
    assert bare.metrics() == full.metrics()


# ---------------------------------------------------------------- summaries vs trajectories
def test_summaries_agree_with_trajectories(ex1):
    # kc_1 = 0.075: x_1 follows x_d = 0.4 sin t across it near t = 0.05 (noise decides when)
    sc = dataclasses.replace(ex1, kc=ct.sines([0.075, 4.0, 6.5], [0.0, 1.0, 2.0], [0.22, 1.0, 2.0]))
    steps, dt = 200, 1e-3
    res = ct.simulate(sc, sc.paper_gains, t_final=steps * dt, n_paths=4, seed=6, barrier_onset=0.5)
    assert not res.failed.any()
    e = res.x[..., 0] - res.w[..., 0]
    torch.testing.assert_close(res.int_e2, dt * (e[:-1] ** 2).sum(0), rtol=1e-12, atol=0)
    torch.testing.assert_close(res.int_e2_late, dt * (e[steps // 2 : -1] ** 2).sum(0), rtol=1e-12, atol=0)
    torch.testing.assert_close(res.int_u2, dt * (res.u[:-1] ** 2).sum(0), rtol=1e-12, atol=0)
    torch.testing.assert_close(res.int_v2, dt * (res.v[:-1] ** 2).sum(0), rtol=1e-12, atol=0)
    assert torch.equal(res.max_abs_e, e.abs().max(0).values)
    assert torch.equal(res.max_abs_u, res.u.abs().max(0).values)
    assert torch.equal(res.max_abs_v, res.v.abs().max(0).values)
    kc, kb = sc.kc.value(res.t)[:, None, :], sc.kb.value(res.t)[:, None, :]
    q = res.x.abs() / kc
    torch.testing.assert_close(res.peak_x, q.max(0).values, rtol=1e-15, atol=0)
    torch.testing.assert_close(res.peak_xi, (res.xi.abs() / kb).max(0).values, rtol=1e-15, atol=0)
    torch.testing.assert_close(res.min_margin_x, (kc - res.x.abs()).min(0).values, rtol=0, atol=1e-15)
    torch.testing.assert_close(res.min_margin_xi, (kb - res.xi.abs()).min(0).values, rtol=0, atol=1e-15)
    bx = (torch.relu(q - 0.5) ** 2).sum(-1)
    torch.testing.assert_close(res.barrier_x, dt * bx[:-1].sum(0), rtol=1e-12, atol=1e-300)
    hit = (q >= 1).any(-1)
    assert torch.equal(res.violated, hit.any(0))
    assert res.violated.any() and len(set(res.t_violated.tolist())) > 1
    first = torch.where(hit.any(0), res.t[hit.to(torch.int8).argmax(0)], torch.full((4,), math.inf, dtype=F64))
    assert torch.equal(res.t_violated, first)
    assert torch.isinf(res.t_failed).all()


def test_metrics(ex1):
    res = ct.simulate(ex1, ex1.paper_gains, t_final=0.2, n_paths=5, seed=7, record_every=None)
    m = res.metrics()
    T = 0.2
    assert m["paths"] == 5
    assert m["rms_e"] == pytest.approx(math.sqrt(float(res.int_e2.mean()) / T), rel=1e-14)
    assert m["rms_e_late"] == pytest.approx(math.sqrt(float(res.int_e2_late.mean()) / res.late_duration), rel=1e-14)
    assert res.late_duration == pytest.approx(0.1)
    assert m["violations"] == int(res.violated.sum())
    assert m["tracked_paths"] == 5
    assert m["violation_fraction"] == m["violations"] / 5
    assert m["violation_upper"] == pytest.approx(ct.clopper_pearson_upper(m["violations"], 5))
    assert m["rms_u"] == pytest.approx(math.sqrt(float(res.int_u2.mean()) / T), rel=1e-14)
    assert m["max_abs_v"] == float(res.max_abs_v.max())
    assert m["peak_x"] == res.peak_x.max(0).values.tolist()


def test_metrics_leave_failed_paths_out_of_the_tracking_means(ex2):
    # Printed example 2: every path crosses a barrier within ~0.1 s (SPEC §7); its frozen
    # integrals must not enter rms_e as if it had tracked well.
    res = ct.simulate(ex2, ex2.paper_gains, t_final=0.3, n_paths=4, seed=0, record_every=None)
    m = res.metrics()
    assert m["failed_fraction"] == 1.0 and m["tracked_paths"] == 0
    assert math.isnan(m["rms_e"]) and math.isnan(m["rms_e_late"]) and math.isnan(m["rms_u"])


@pytest.mark.parametrize("k, n", [(0, 10), (1, 10), (5, 100), (50, 100), (3, 3000), (0, 1)])
@pytest.mark.parametrize("conf", [0.95, 0.99])
def test_clopper_pearson_against_scipy(k, n, conf):
    beta = pytest.importorskip("scipy.stats").beta
    assert ct.clopper_pearson_upper(k, n, conf) == pytest.approx(float(beta.ppf(conf, k + 1, n - k)), rel=1e-10)


def test_clopper_pearson_edges_and_paths_needed():
    assert ct.clopper_pearson_upper(4, 4) == 1.0
    assert ct.clopper_pearson_upper(0, 1000) == pytest.approx(1 - 0.05 ** (1 / 1000))
    assert ct.paths_needed(1e-3) == 2995 and ct.paths_needed(1e-3, 0.99) == 4603  # NUMERICS.md
    for bad in (dict(k=-1, n=3), dict(k=4, n=3), dict(k=0, n=0), dict(k=0, n=3, confidence=1.0)):
        with pytest.raises(ValueError):
            ct.clopper_pearson_upper(**bad)
    with pytest.raises(ValueError, match="p_max"):
        ct.paths_needed(0.0)


# ---------------------------------------------------------------- randomness
def test_same_seed_same_result_and_different_seed_differs(ex1):
    a = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, n_paths=3, seed=11)
    b = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, n_paths=3, seed=11)
    _assert_same(a, b)
    c = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, n_paths=3, seed=12)
    assert not torch.equal(a.x, c.x)


def test_make_noise_is_what_simulate_draws(ex1):
    steps, M = 150, 3
    eps = make_noise(steps, M, 1, seed=13)
    assert eps.shape == (steps, M, 1) and eps.dtype == F64
    seeded = ct.simulate(ex1, ex1.paper_gains, t_final=steps * 1e-3, n_paths=M, seed=13)
    given = ct.simulate(ex1, ex1.paper_gains, t_final=steps * 1e-3, noise=eps)
    _assert_same(seeded, given)
    # chunking the loop (segments of 7 steps) draws the same numbers
    chunked = ct.simulate(ex1, ex1.paper_gains, t_final=steps * 1e-3, n_paths=M, seed=13, checkpoint_every=7)
    _assert_same(chunked, given)


def test_make_noise_properties():
    a = make_noise(2500, 4, 2, seed=3)
    assert a.shape == (2500, 4, 2)
    assert torch.equal(make_noise(700, 4, 2, seed=3), a[:700])  # a prefix of the same stream
    assert torch.equal(make_noise(10, 4, 2, seed=3, dtype=torch.float32), a[:10].float())
    assert not torch.equal(make_noise(10, 4, 2, seed=4), a[:10])
    assert abs(float(a.mean())) < 0.05 and abs(float(a.std()) - 1.0) < 0.05  # standard normal
    before = torch.random.get_rng_state()
    make_noise(10, 2, seed=1)
    assert torch.equal(before, torch.random.get_rng_state())  # nothing seeds or draws globally
    with pytest.raises(ct.NoiseError, match=r"seed = -1"):
        make_noise(10, 2, seed=-1)
    with pytest.raises(ct.NoiseError, match=r"n_paths = 0"):
        make_noise(10, 0, seed=1)


# ---------------------------------------------------------------- populations
def test_population_equals_separate_runs_on_the_same_noise(ex1):
    c = torch.tensor([[5.7] * 3, [3.0] * 3, [2.0, 4.0, 6.0]], dtype=F64)
    g = ct.Gains(c=c, a=[2.0] * 3, gamma=torch.tensor([[1.0] * 3, [2.0] * 3, [0.5] * 3], dtype=F64),
                 sigma=[0.1] * 3, zeta=torch.tensor([20.0, 15.0, 25.0], dtype=F64))
    eps = make_noise(200, 4, 1, seed=21)
    pop = ct.simulate(ex1, g, t_final=0.2, noise=eps)
    for i in range(3):
        one = ct.simulate(ex1, g.select(i), t_final=0.2, noise=eps)
        for name in TRAJ:
            assert torch.equal(getattr(pop, name)[:, i], getattr(one, name)), (i, name)
        for name in SUMMARIES:
            assert torch.equal(getattr(pop, name)[i], getattr(one, name)), (i, name)
    assert not torch.equal(pop.x[:, 0], pop.x[:, 1])


# ---------------------------------------------------------------- failures
def _huge_noise_run(ex1, value, path=2, k=100, paths=4, steps=300):
    eps = make_noise(steps, paths, 1, seed=3)
    eps[k, path, 0] = value
    return eps, ct.simulate(ex1, ex1.paper_gains, t_final=steps * 1e-3, noise=eps)


def test_forced_barrier_crossing_is_flagged_and_isolated(ex1):
    eps_clean = make_noise(300, 4, 1, seed=3)
    eps, bad = _huge_noise_run(ex1, 1e4)
    clean = ct.simulate(ex1, ex1.paper_gains, t_final=0.3, noise=eps_clean)
    assert not clean.failed.any()
    # the kick at step 100 puts ξ beyond kb at t_101: failed (and violated) at that time
    assert bad.failed.tolist() == [False, False, True, False]
    assert float(bad.t_failed[2]) == pytest.approx(0.101, abs=1e-12)
    assert float(bad.t_violated[2]) == pytest.approx(0.101, abs=1e-12)
    assert torch.isinf(bad.t_failed[[0, 1, 3]]).all()
    # the failed path is frozen, with v = u = 0 from its failure on, and all values finite
    for name in TRAJ:
        assert torch.isfinite(getattr(bad, name)).all(), name
    assert (bad.x[101:, 2] == bad.x[101, 2]).all()
    assert (bad.v[101:, 2] == 0).all() and (bad.u[101:, 2] == 0).all()
    # its integrals stop at the failure
    e = bad.x[:101, 2, 0] - bad.w[:101, 2, 0]
    assert float(bad.int_e2[2]) == pytest.approx(1e-3 * float((e**2).sum()), rel=1e-12)
    # the other paths are bit-identical to a run without the kick, and to a run without that path
    keep = [0, 1, 3]
    for name in TRAJ:
        assert torch.equal(getattr(bad, name)[:, keep], getattr(clean, name)[:, keep]), name
    for name in SUMMARIES:
        assert torch.equal(getattr(bad, name)[keep], getattr(clean, name)[keep]), name
    dropped = ct.simulate(ex1, ex1.paper_gains, t_final=0.3, noise=eps_clean[:, keep].contiguous())
    for name in TRAJ:
        assert torch.equal(getattr(bad, name)[:, keep], getattr(dropped, name)), name
    m = bad.metrics()
    assert m["failed_fraction"] == 0.25 and m["violations"] >= 1


def test_state_limit_failure(ex1):
    # a kick that leaves x finite but beyond state_limit: the path fails at the next index
    _, res = _huge_noise_run(ex1, 1e9, path=1, k=50, paths=3, steps=100)
    assert res.failed.tolist() == [False, True, False]
    assert float(res.t_failed[1]) == pytest.approx(0.051, abs=1e-12)
    assert torch.isfinite(res.v).all() and (res.v[51:, 1] == 0).all()


def test_barrier_crossing_from_a_start_near_the_barrier(ex1):
    """ξ_1(0) = 3.39 just inside kb_1(0) = 3.4, and kb_1 = 3.4 - 3 sin 5t falls fast. With the
    derived kb-rate sign (E3) ξ_1 follows the barrier down; with the printed sign it crosses at
    once: that path is flagged, frozen and finite."""
    kw = dict(kb=ct.sines([3.4, 3.9, 6.5], [-3.0, 0.9, 1.0], [5.0, 1.0, 2.0]),
              initial=ct.InitialState(x=[3.39, 0.01, 0.01], theta=[0.25, 1.1, 0.5], r=[0.0, 0.1, 0.1]))
    zeros = torch.zeros(100, 2, 1, dtype=F64)
    derived = dataclasses.replace(ex1, **kw)
    ok = ct.simulate(derived, derived.paper_gains, t_final=0.1, noise=zeros)
    assert not ok.failed.any() and float(ok.peak_xi[0, 0]) < 1.0
    printed = dataclasses.replace(ex1, options=ct.ControllerOptions(kb_rate_sign=-1.0), **kw)
    res = ct.simulate(printed, printed.paper_gains, t_final=0.1, noise=zeros)
    assert res.failed.all()
    t_f = float(res.t_failed[0])
    assert t_f == pytest.approx(0.002, abs=1e-12) and torch.equal(res.t_failed[0], res.t_failed[1])
    k = round(t_f / 1e-3)
    kb1 = printed.kb.value(res.t)[:, 0]
    assert float(res.xi[k, 0, 0].abs()) >= float(kb1[k])  # crossed at the flagged index ...
    assert (res.xi[:k, 0, 0].abs() < kb1[:k]).all()  # ... and not before
    assert torch.isfinite(res.v).all() and (res.v[k:] == 0).all()
    assert (res.x[k:] == res.x[k]).all()


# ---------------------------------------------------------------- options and dtypes
def test_float32_run_is_close_to_float64(ex1):
    eps = make_noise(100, 3, 1, seed=31)
    r64 = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, noise=eps)
    r32 = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, noise=eps.float())
    assert r32.x.dtype == torch.float32 and r32.int_e2.dtype == torch.float32
    torch.testing.assert_close(r32.x.double(), r64.x, rtol=1e-3, atol=1e-4)
    r32b = ct.simulate(ex1, ex1.paper_gains, t_final=0.1, n_paths=3, seed=31, dtype=torch.float32)
    assert torch.equal(r32b.x, r32.x)


@pytest.mark.parametrize("kind", [ct.ImplicitLevantFilter, ct.FirstOrderFilter])
def test_the_loop_steps_w_with_the_chosen_filter(ex1, kind):
    # Every step's w_{i,k+1} is the configured filter's update of (w_{i,k}, α_{i-1,k}); for the
    # first-order filter that is the lag w + dt/τ (α - w).
    calls = []

    @dataclasses.dataclass(frozen=True)
    class Spy(kind):
        def update(self, w, z2, alpha_prev, wdot, zeta, zeta_m, dt):
            out = super().update(w, z2, alpha_prev, wdot, zeta, zeta_m, dt)
            calls.append((w.detach().clone(), alpha_prev.detach().clone(), out[0].detach().clone()))
            return out

    filt = Spy(tau=0.02) if kind is ct.FirstOrderFilter else Spy()
    sc = dataclasses.replace(ex1, command_filter=filt)
    steps = 300
    res = ct.simulate(sc, sc.paper_gains, t_final=steps * 1e-3, n_paths=2, seed=32)
    assert not res.failed.any()
    n_filters = sc.n - 1
    assert len(calls) == steps * n_filters
    for k in range(0, steps, 37):
        for j in range(n_filters):
            w, alpha, w_next = calls[k * n_filters + j]
            torch.testing.assert_close(res.w[k, :, j + 1], w.reshape(-1), rtol=0, atol=0)
            torch.testing.assert_close(res.w[k + 1, :, j + 1], w_next.reshape(-1), rtol=0, atol=0)
            if kind is ct.FirstOrderFilter:
                torch.testing.assert_close(w_next, w + 1e-3 / 0.02 * (alpha - w), rtol=1e-12, atol=1e-12)
    assert float(res.w[-1, :, 1:].abs().max()) > 0.0  # the filters moved


def test_checkpointing_gives_the_same_values_and_gradients(ex1):
    eps = make_noise(120, 2, 1, seed=33)

    def run(ckpt):
        c = torch.tensor([5.7] * 3, dtype=F64, requires_grad=True)
        zeta = torch.tensor(20.0, dtype=F64, requires_grad=True)
        g = ct.Gains(c=c, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=zeta)
        res = ct.simulate(ex1, g, t_final=0.12, noise=eps, checkpoint_every=ckpt)
        (res.int_e2.mean() + 1e-3 * res.int_u2.mean() + res.x[-1].sum()).backward()
        return res, c.grad, zeta.grad

    r0, gc0, gz0 = run(None)
    r1, gc1, gz1 = run(25)
    torch.testing.assert_close(r1.x, r0.x, rtol=0, atol=0)
    torch.testing.assert_close(gc1, gc0, rtol=1e-12, atol=0)
    torch.testing.assert_close(gz1, gz0, rtol=1e-12, atol=0)


# ---------------------------------------------------------------- errors
@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan"), float("inf")])
def test_bad_dt(ex1, dt):
    with pytest.raises(ct.ScenarioError, match=rf"dt = {dt!r}"):
        ct.simulate(ex1, ex1.paper_gains, t_final=0.1, dt=dt, n_paths=1, seed=0)


def test_bad_horizon(ex1):
    with pytest.raises(ct.ScenarioError, match=r"t_final = -1\.0"):
        ct.simulate(ex1, ex1.paper_gains, t_final=-1.0, n_paths=1, seed=0)
    with pytest.raises(ct.ScenarioError, match=r"t_final = 0\.1005 is not a whole number of steps"):
        ct.simulate(ex1, ex1.paper_gains, t_final=0.1005, n_paths=1, seed=0)


def test_bad_noise(ex1):
    g = ex1.paper_gains
    shape_2d = r"noise has shape \(10, 2\); expected \(steps, paths, r\) = \(10, paths, 1\)"
    with pytest.raises(ct.NoiseError, match=shape_2d):
        ct.simulate(ex1, g, t_final=0.01, noise=torch.zeros(10, 2, dtype=F64))
    with pytest.raises(ct.NoiseError, match=r"noise has shape \(9, 2, 1\); expected \(10, paths, 1\)"):
        ct.simulate(ex1, g, t_final=0.01, noise=torch.zeros(9, 2, 1, dtype=F64))
    with pytest.raises(ct.NoiseError, match=r"noise has shape \(10, 2, 2\); expected \(10, paths, 1\)"):
        ct.simulate(ex1, g, t_final=0.01, noise=torch.zeros(10, 2, 2, dtype=F64))
    with pytest.raises(ct.NoiseError, match="noise has dtype torch.int64"):
        ct.simulate(ex1, g, t_final=0.01, noise=torch.zeros(10, 2, 1, dtype=torch.int64))
    with pytest.raises(ct.NoiseError, match="noise has dtype torch.float64 but dtype = torch.float32"):
        ct.simulate(ex1, g, t_final=0.01, noise=torch.zeros(10, 2, 1, dtype=F64), dtype=torch.float32)
    with pytest.raises(ct.NoiseError, match="n_paths = 3 but noise has 2 paths"):
        ct.simulate(ex1, g, t_final=0.01, noise=torch.zeros(10, 2, 1, dtype=F64), n_paths=3)
    with pytest.raises(ct.NoiseError, match="noise has shape list"):
        ct.simulate(ex1, g, t_final=0.01, noise=[[0.0]])
    with pytest.raises(ct.NoiseError, match="both n_paths and seed"):
        ct.simulate(ex1, g, t_final=0.01, n_paths=2)
    with pytest.raises(ct.NoiseError, match=r"seed = -3"):
        ct.simulate(ex1, g, t_final=0.01, n_paths=2, seed=-3)
    with pytest.raises(ct.NoiseError, match=r"n_paths = 0"):
        ct.simulate(ex1, g, t_final=0.01, n_paths=0, seed=1)


def test_bad_options(ex1):
    g = ex1.paper_gains
    with pytest.raises(ct.ScenarioError, match=r"record_every = 0"):
        ct.simulate(ex1, g, t_final=0.01, n_paths=1, seed=0, record_every=0)
    with pytest.raises(ct.ScenarioError, match=r"checkpoint_every = -5"):
        ct.simulate(ex1, g, t_final=0.01, n_paths=1, seed=0, checkpoint_every=-5)
    with pytest.raises(ct.ScenarioError, match=r"dtype = torch.float16"):
        ct.simulate(ex1, g, t_final=0.01, n_paths=1, seed=0, dtype=torch.float16)
    with pytest.raises(ct.ScenarioError, match="scenario is a str"):
        ct.simulate("paper-example-1", g, t_final=0.01, n_paths=1, seed=0)
    with pytest.raises(ct.ScenarioError, match="gains is a dict"):
        ct.simulate(ex1, g.to_dict(), t_final=0.01, n_paths=1, seed=0)


def test_bad_gains(ex1):
    with pytest.raises(ct.GainsError, match=r"Gains\.c has 2 channels, but the scenario has n = 3"):
        ct.simulate(ex1, ct.Gains(c=[5.7, 5.7], a=2.0, gamma=1.0, sigma=0.1, zeta=20.0), t_final=0.01,
                    n_paths=1, seed=0)
    with pytest.raises(ct.GainsError, match=r"Gains\.sigma = \[0\.1, nan, 0\.1\]"):
        ct.Gains(c=5.7, a=2.0, gamma=1.0, sigma=[0.1, float("nan"), 0.1], zeta=20.0)
    with pytest.raises(ct.GainsError, match=r"Gains\.zeta = -20\.0 has entries <= 0"):
        ct.Gains(c=5.7, a=2.0, gamma=1.0, sigma=0.1, zeta=-20.0)


@pytest.mark.parametrize("call,cls,names", [
    (lambda sc: ct.simulate(sc, ct.Gains(c=[5.7, 5.7], a=2.0, gamma=1.0, sigma=0.1, zeta=20.0), t_final=0.01,
                            n_paths=1, seed=0), ct.GainsError, "Gains.c has 2 channels"),
    (lambda sc: ct.DeadZone(c_r=-1.0, c_l=-1.9, m_r=1.0, m_l=1.2), ct.ScenarioError, "DeadZone.c_r = -1.0"),
    (lambda sc: ct.simulate(sc, sc.paper_gains, t_final=0.01, n_paths=0, seed=0), ct.NoiseError, "n_paths = 0"),
    (lambda sc: ct.simulate(sc, sc.paper_gains, t_final=0.015, dt=0.01, n_paths=1, seed=0), ct.ScenarioError,
     "t_final = 0.015"),
    (lambda sc: dataclasses.replace(ct.presets.paper_example_2(), allow_infeasible=False), None, None),
], ids=["gains", "dead zone", "noise", "horizon", "infeasible"])
def test_bad_input_is_caught_by_except_value_error_with_its_own_class(ex1, call, cls, names):
    # What a user's `except ValueError` sees: every input error of the public API, as its own class
    # (an infeasible scenario is refused when it is simulated).
    with pytest.raises(ValueError) as info:
        if cls is None:
            sc = call(ex1)
            cls, names = ct.InfeasibleScenarioError, "kc_3(t) reaches 0"
            ct.simulate(sc, sc.paper_gains, t_final=2.4, dt=0.01, n_paths=1, seed=0)
        else:
            call(ex1)
    assert type(info.value) is cls and names in str(info.value), (type(info.value), str(info.value))


def test_infeasible_example_2_warns_and_runs(ex2):
    # kc_3 = 2 + 2 sin 2t reaches 0 at 3π/4 ≈ 2.356 s: a 2.4 s horizon contains it
    with pytest.warns(ct.ScenarioWarning, match=r"kc_3\(t\) reaches 0 <= 0 at t = 2\.3562"):
        res = ct.simulate(ex2, ex2.paper_gains, t_final=2.4, dt=0.01, n_paths=2, seed=0, record_every=None)
    assert len(res.warnings) == 1 and "kc_3" in res.warnings[0]
    # a horizon that stops before 3π/4 is feasible: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        short = ct.simulate(ex2, ex2.paper_gains, t_final=0.05, n_paths=2, seed=0)
    assert short.warnings == ()


def test_infeasible_scenario_is_refused_unless_allowed(ex2):
    strict = dataclasses.replace(ex2, allow_infeasible=False)
    with pytest.raises(ct.InfeasibleScenarioError, match=r"kc_3.*t = 2\.3562 s"):
        ct.simulate(strict, strict.paper_gains, t_final=3.0, n_paths=1, seed=0)


def test_plant_is_checked_in_the_run_dtype(ex1):
    def drift(t, x):  # always float64, whatever x is
        return torch.zeros(x.shape, dtype=F64)

    def diffusion(t, x):
        return torch.zeros(*x.shape, 1, dtype=F64)

    sc = dataclasses.replace(ex1, plant=ct.Plant(drift=drift, diffusion=diffusion, n=3))
    with pytest.raises(ct.ScenarioError, match="dtype"):
        ct.simulate(sc, sc.paper_gains, t_final=0.01, n_paths=2, seed=0, dtype=torch.float32)
