"""benchmarks/risk_calibration.py --pool: check batches merged into larger checks, exactly or not at all."""

from __future__ import annotations

import random
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import risk_calibration as rc  # noqa: E402


def _batch(rng: random.Random, n: int, keep: int) -> tuple[dict, list[float]]:
    """One check batch's record (the `keep` largest ratios, as the ledger keeps them) and all its ratios."""
    W = sorted((rng.expovariate(8.0) + 0.2 for _ in range(n)), reverse=True)
    return {"k": sum(w >= 1 for w in W), "failed": 0, "n": n, "W": W[:keep]}, W


def test_pooled_checks_are_the_merged_batches():
    rng = random.Random(7)
    made = [_batch(rng, 400, 80) for _ in range(5)]  # the remainder (the fifth) is dropped at size 2
    pooled = rc.pool_checks([rec for rec, _ in made], 2)
    assert len(pooled) == 2
    for g, p in enumerate(pooled):
        everything = sorted(made[2 * g][1] + made[2 * g + 1][1], reverse=True)
        assert p["n"] == 800 and p["k"] == sum(w >= 1 for w in everything)
        top = p["n"] // 10 + 1
        assert p["W"][:top] == everything[:top]  # the exact pooled top n/10 the estimator reads
        assert rc.estimators(p["W"], p["n"]) == rc.estimators(everything, p["n"])


def test_kept_ratios_that_stop_above_the_pooled_cut_are_refused():
    rng = random.Random(3)
    low, _ = _batch(rng, 400, 80)
    high = {"k": 0, "failed": 0, "n": 400, "W": [0.99 - 1e-3 * j for j in range(40)]}  # all far above low's
    with pytest.raises(SystemExit, match="--pool 2"):
        rc.pool_checks([high, low], 2)
