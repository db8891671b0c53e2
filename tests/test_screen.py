"""Float32 screening with float64 re-runs (tuning.screen): the counts and fates equal a plain
float64 run's on designs with violations and barrier crossings, only the band near the bounds
is re-run, and verification reports say how they were computed."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import cfc_torch as C
from tuning.screen import SCREEN_MARGIN, flagged_paths, simulate_screened, worst_ratio
from tuning.verify import VerificationSettings, verify_population

T, DT = 0.6, 1e-3


def _designs(ex1):
    """Designs whose paths straddle the bounds within T: example 1 with kc_3 at 0.55 of the paper's
    (the paper's gains reach about 0.55 kc_3 in median by 0.6 s), and example 2's barrier crossings."""
    tight = dataclasses.replace(ex1, kc=C.sines([4.0, 4.0, 3.575], [0.3, 1.0, 1.1], [0.22, 1.0, 2.0]))
    ex2 = C.presets.paper_example_2(kc3_offset=4.5)
    calm = dataclasses.replace(ex1.paper_gains, c=[3.6, 2.0, 2.0], zeta=12.0)  # fewer paths near the bound
    return {"ex1 tight kc_3, paper gains": (tight, ex1.paper_gains), "ex1 tight kc_3, c = [3.6, 2, 2]": (tight, calm),
            "ex2 amended, paper gains": (ex2, ex2.paper_gains)}


@pytest.mark.parametrize("name", ["ex1 tight kc_3, paper gains", "ex1 tight kc_3, c = [3.6, 2, 2]",
                                  "ex2 amended, paper gains"])
@pytest.mark.parametrize("seed", [11])
@pytest.mark.slow
def test_screened_fates_equal_float64(ex1, name, seed):
    sc, g = _designs(ex1)[name]
    kw = dict(t_final=T, dt=DT, record_every=None)
    with torch.no_grad():
        exact = C.simulate(sc, g, n_paths=100, seed=seed, **kw)
        screened, rerun = simulate_screened(sc, g, paths=100, seed=seed, t_final=T, dt=DT)
    for field in ("violated", "failed", "status"):
        assert torch.equal(getattr(screened, field), getattr(exact, field)), field
    assert 0 < rerun <= 100
    # every path's W is float64's where it was re-run, and close to it elsewhere
    torch.testing.assert_close(worst_ratio(screened), worst_ratio(exact), rtol=0, atol=SCREEN_MARGIN)


@pytest.mark.slow
def test_a_population_screens_the_union_of_its_flagged_paths(ex1):
    sc = _designs(ex1)["ex1 tight kc_3, paper gains"][0]
    pop = C.Gains.stack([ex1.paper_gains, dataclasses.replace(ex1.paper_gains, c=[1.6] * 3)])
    with torch.no_grad():
        exact = C.simulate(sc, pop, t_final=T, dt=DT, n_paths=64, seed=3, record_every=None)
        screened, rerun = simulate_screened(sc, pop, paths=64, seed=3, t_final=T, dt=DT)
    assert torch.equal(screened.violated, exact.violated)
    assert screened.int_e2.dtype == torch.float64 and screened.int_e2.shape == exact.int_e2.shape
    torch.testing.assert_close(screened.int_e2, exact.int_e2, rtol=1e-4, atol=1e-9)
    assert 0 < rerun < 64 and 0 < int(exact.violated.sum()) < 128


def test_only_the_band_near_the_bounds_and_failures_are_rerun(ex1):
    sc, g = _designs(ex1)["ex1 tight kc_3, c = [3.6, 2, 2]"]
    with torch.no_grad():
        r32 = C.simulate(sc, g, t_final=T, dt=DT, n_paths=200, seed=5, dtype=torch.float32, record_every=None)
    W = worst_ratio(r32)
    idx = set(flagged_paths(r32, 0.1).tolist())
    assert idx == {m for m in range(200) if bool(r32.failed[m]) or abs(float(W[m]) - 1.0) < 0.1}
    assert len(flagged_paths(r32, 0.01)) <= len(idx)  # a narrower band re-runs fewer paths


@pytest.mark.slow
def test_verification_counts_equal_exact_and_say_how_they_were_made(ex1):
    sc, g = _designs(ex1)["ex1 tight kc_3, c = [3.6, 2, 2]"]
    base = dict(paths=200, batch=100, t_final=T, dt=DT, seed=4)
    exact, = verify_population(sc, [g], VerificationSettings(precision="exact", **base))
    screened, = verify_population(sc, [g], VerificationSettings(**base))
    assert (screened.violations, screened.failed, screened.upper) == (exact.violations, exact.failed, exact.upper)
    assert exact.precision == "exact" and exact.float64_reruns == 0
    assert screened.precision == "screened" and screened.float64_reruns > 0
    assert screened.metrics["rms_e_late"] == pytest.approx(exact.metrics["rms_e_late"], rel=1e-4)


def test_bad_precision_settings_are_refused():
    with pytest.raises(ValueError, match="precision = 'fast'; use 'screened'"):
        VerificationSettings(precision="fast")
    with pytest.raises(ValueError, match=r"screen_margin = 1\.5; give δ in \(0, 1\)"):
        VerificationSettings(screen_margin=1.5)
