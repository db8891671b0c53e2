"""cfc_torch against the independent NumPy loop in benchmarks/numpy_loop.py (written from SPEC.md
only) on identical noise, and the SPEC §7 figures for example 1 with the paper's gains."""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import cfc_torch as ct
from cfc_torch.noise import make_noise

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from numpy_loop import paper_gains, simulate_numpy  # noqa: E402

TRAJ = ("x", "xi", "r", "theta", "w", "v", "u")
PRESET = {1: ct.presets.paper_example_1, 2: ct.presets.paper_example_2}


def _compare(example: int, steps: int, paths: int, seed: int, dt: float = 1e-3, atol: float = 1e-9):
    sc = PRESET[example]()
    eps = make_noise(steps, paths, 1, seed=seed)
    if example == 2 and steps * dt > 3 * math.pi / 4:
        # example 2's kc_3 reaches 0 at 3π/4 ≈ 2.356 s: the preset runs, and says so
        with pytest.warns(ct.ScenarioWarning, match=r"kc_3\(t\) reaches 0"):
            res = ct.simulate(sc, sc.paper_gains, t_final=steps * dt, dt=dt, noise=eps)
        assert len(res.warnings) == 1
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # and nothing else warns
            res = ct.simulate(sc, sc.paper_gains, t_final=steps * dt, dt=dt, noise=eps)
        assert res.warnings == ()
    ref = simulate_numpy(example, paper_gains(example), eps.numpy(), dt)
    worst = {}
    for name in TRAJ:
        ours = getattr(res, name).numpy()
        assert ours.shape == ref[name].shape, name
        worst[name] = float(np.abs(ours - ref[name]).max())
        assert worst[name] <= atol, (name, worst[name])
    np.testing.assert_array_equal(res.failed.numpy(), ref["failed"])
    np.testing.assert_array_equal(res.violated.numpy(), ref["violated"])
    np.testing.assert_array_equal(res.t_failed.numpy(), ref["t_failed"])
    np.testing.assert_array_equal(res.t_violated.numpy(), ref["t_violated"])
    return res, ref, worst


def test_example_1_matches_numpy_reference():
    res, ref, worst = _compare(1, steps=400, paths=5, seed=101)
    assert max(worst.values()) < 1e-11  # observed ~1e-14 (x) to ~1e-12 (v)


def test_example_2_matches_numpy_reference_including_failures():
    # Example 2 with the paper's gains: ξ_3 crosses its barrier early on most paths (SPEC §7),
    # so failure and violation times are compared too
    res, ref, worst = _compare(2, steps=400, paths=6, seed=1)
    assert ref["failed"].any() and not ref["failed"].all()
    assert np.isfinite(ref["t_failed"]).any()


def test_example_2_past_the_infeasible_time_warns_and_matches():
    sc = ct.presets.paper_example_2()
    dt, steps = 0.01, 250  # 2.5 s > 3π/4: the ScenarioWarning is raised
    eps = make_noise(steps, 3, 1, seed=5)
    with pytest.warns(ct.ScenarioWarning, match="kc_3"):
        res = ct.simulate(sc, sc.paper_gains, t_final=steps * dt, dt=dt, noise=eps)
    assert res.warnings
    ref = simulate_numpy(2, paper_gains(2), eps.numpy(), dt)
    np.testing.assert_array_equal(res.failed.numpy(), ref["failed"])
    np.testing.assert_array_equal(res.t_violated.numpy(), ref["t_violated"])
    np.testing.assert_allclose(res.x.numpy(), ref["x"], rtol=0, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("example", [1, 2])
def test_full_horizon_matches_numpy_reference(example):
    res, ref, worst = _compare(example, steps=30_000, paths=32, seed=200 + example)
    if example == 1:
        assert ref["violated"].mean() > 0.5  # the long run exercises the violation bookkeeping


@pytest.mark.slow
def test_spec_section_7_example_1_paper_gains():
    """SPEC §7: 30 s, dt = 1e-3: rms_e_late ≈ 0.11, |x_3| exceeds kc_3 on ~98% of paths, no
    other state and no barrier is violated."""
    sc = ct.presets.paper_example_1()
    res = ct.simulate(sc, sc.paper_gains, n_paths=64, seed=7, record_every=None)
    m = res.metrics()
    assert res.steps == 30_000 and res.t_final == pytest.approx(30.0)
    assert m["rms_e_late"] == pytest.approx(0.11, abs=0.03)
    assert m["violation_fraction"] > 0.8
    assert m["failed_fraction"] == 0.0  # no barrier crossed
    peak = res.peak_x  # (paths, 3): max |x_i| / kc_i
    violated = res.violated
    assert bool((peak[violated, 2] >= 1.0).all())  # every violation is x_3 ...
    assert bool((peak[:, :2] < 1.0).all())  # ... and x_1, x_2 never reach their bounds
    assert float(res.peak_xi.max()) < 1.0
    assert math.isfinite(m["rms_e"]) and m["violation_upper"] >= m["violation_fraction"]
