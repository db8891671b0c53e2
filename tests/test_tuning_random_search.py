"""tuning.random_search: the baseline uses the tuner's box, budget and check."""

import pytest

from tuning.cost import CostWeights
from tuning.optimise import TunerSettings
from tuning.params import GainSpace
from tuning.random_search import baseline_budget, random_search
from tuning.verify import VerificationSettings


def test_budget_matches_the_tuner():
    s = TunerSettings(iterations=60, paths=256)
    paths_each, total = baseline_budget(s, steps=30_000, candidates=100)
    assert paths_each == 154 and total == 60 * 256 * 30_000
    assert abs(paths_each * 100 - 60 * 256) <= 50


def test_tiny_random_search(ex1):
    space = GainSpace(start=ex1.paper_gains, n=3, tune="c,zeta")
    s = TunerSettings(iterations=3, paths=4, horizon=0.1, check_every=3, check_paths=4, seed=1)
    vs = VerificationSettings(t_final=0.1, batch=4)
    a = random_search(ex1, space, candidates=6, settings=s, weights=CostWeights(),
                      verification=vs, group=3)
    assert len(a.candidates) == 6 and a.paths_each == 2
    assert len(a.checks) == 2  # as many as the tuner's checks: 3 // 3 + 1
    lo, hi = space.bounds("zeta")
    assert all(lo <= row["zeta"] <= hi for row in a.candidates)
    ranked = sorted(a.candidates, key=lambda r: r["cost"])
    assert {c["index"] for c in a.checks} == {r["index"] for r in ranked[:2]}
    b = random_search(ex1, space, candidates=6, settings=s, verification=vs, group=6)
    assert [r["cost"] for r in a.candidates] == pytest.approx([r["cost"] for r in b.candidates], rel=1e-12)
    assert a.source == b.source
