"""The scalar C loop of benchmarks/c_loop.c (the speed bar of the compiled forward) runs the same
scheme as the independent NumPy loop: final states, violation and failure times and the late ∫ e²
agree on identical noise, with and without violating and failing paths."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import c_loop  # noqa: E402
from numpy_loop import paper_gains, simulate_numpy  # noqa: E402

DT = 1e-3


@pytest.fixture(scope="module")
def dll(tmp_path_factory):
    if shutil.which(c_loop.os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler (CC, default cc) on this machine")
    return c_loop.build(tmp_path_factory.mktemp("c_loop"))


def _both(dll, eps: np.ndarray) -> tuple[dict, dict]:
    ref = simulate_numpy(1, paper_gains(1), eps, DT)
    return ref, c_loop.run_c(dll, c_loop.paper_design(), eps[:, :, 0].T, DT)


def test_states_and_late_error_agree_on_the_same_noise(dll):
    eps = np.random.default_rng(3).standard_normal((600, 8, 1))
    ref, c = _both(dll, eps)
    assert not ref["violated"].any()
    layout = {"x": slice(0, 3), "r": slice(7, 10), "theta": slice(10, 13)}
    for name, cols in layout.items():
        np.testing.assert_allclose(c["state"][:, cols], ref[name][-1], rtol=0, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(c["state"][:, 3:5], ref["w"][-1][:, 1:], rtol=0, atol=1e-12)
    e = ref["x"][:, :, 0] - ref["w"][:, :, 0]
    late = np.sum(e[300:600] ** 2, axis=0) * DT  # [T/2, T), the rectangle rule
    np.testing.assert_allclose(c["int_e2_late"], late, rtol=1e-12, atol=0)
    assert (c["violated_at"] == 601).all() and (c["failed_at"] == 601).all()


def test_violations_and_failures_happen_at_the_same_steps(dll):
    # twenty-fold noise drives paths through kc_i and through the barrier (K_i <= 0)
    eps = 20.0 * np.random.default_rng(11).standard_normal((400, 12, 1))
    ref, c = _both(dll, eps)
    steps = eps.shape[0]
    assert ref["violated"].sum() >= 6 and ref["failed"].sum() >= 2
    vio = np.where(ref["violated"], np.round(ref["t_violated"] / DT), steps + 1).astype(np.int64)
    fail = np.where(ref["failed"], np.round(ref["t_failed"] / DT), steps + 1).astype(np.int64)
    np.testing.assert_array_equal(c["violated_at"], vio)
    np.testing.assert_array_equal(c["failed_at"], fail)
    np.testing.assert_allclose(c["state"][:, :3], ref["x"][-1], rtol=0, atol=1e-9)
