"""Small pieces of tuning/ on their own: the risk-constrained minibatch loss, the thread probe's
choice, and the command lines' recompile limit."""

import time

import pytest
import torch

import cfc_torch
from tuning import process
from tuning.cost import CostWeights, augmented_lagrangian, cost, worst_ratio_cvar
from tuning.gradient import RiskState, minibatch_loss
from tuning.settings import RiskConstraint
from tuning.threads import intra_op_threads, probe_threads


@pytest.fixture(scope="module")
def result(ex1):
    gains = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
    return cfc_torch.simulate(ex1, gains, t_final=0.05, n_paths=6, seed=3, record_every=None)


def test_without_a_risk_constraint_the_loss_is_the_cost(result):
    w = CostWeights()
    assert torch.equal(minibatch_loss(result, w, None, None).total, cost(result, w).total)


def test_the_risk_loss_is_tracking_without_the_barrier_terms_plus_the_lagrangian(result):
    w = CostWeights(barrier=5.0, peak=2.0)
    risk = RiskConstraint(beta=0.5)
    base = cost(result, CostWeights(barrier=0.0, peak=0.0))
    unset = minibatch_loss(result, w, risk, RiskState(target=None, multiplier=0.0, penalty=10.0))
    assert torch.equal(unset.total, base.total) and float(unset.parts["risk"]) == 0.0
    cvar = worst_ratio_cvar(result, 0.5)
    for target, lam in ((float(cvar) - 0.1, 0.0), (float(cvar) - 0.1, 2.0), (float(cvar) + 0.5, 1.0)):
        v = minibatch_loss(result, w, risk, RiskState(target=target, multiplier=lam, penalty=10.0))
        psi = augmented_lagrangian(cvar - target, lam, 10.0)
        torch.testing.assert_close(v.total, base.total + psi)
        torch.testing.assert_close(v.parts["risk"], psi)
    # above the target the term pushes: positive; far below it with λ > 0 it is −λ²/(2μ)
    above = minibatch_loss(result, w, risk, RiskState(target=float(cvar) - 0.1, multiplier=0.0, penalty=10.0))
    assert float(above.parts["risk"]) == pytest.approx(0.5 * 10.0 * 0.1**2, rel=1e-9)
    below = minibatch_loss(result, w, risk, RiskState(target=float(cvar) + 5.0, multiplier=1.0, penalty=10.0))
    assert float(below.parts["risk"]) == pytest.approx(-1.0 / 20.0, rel=1e-12)


def test_the_probe_keeps_the_fastest_count_and_the_fewest_threads_within_ten_percent():
    def timed(seconds):
        calls = []

        def run():
            calls.append(torch.get_num_threads())
            time.sleep(seconds.get(torch.get_num_threads(), 0.0))
        return run, calls

    before = torch.get_num_threads()
    run, calls = timed({1: 0.12, 2: 0.02})
    best, times = probe_threads(run, (1, 2))
    assert best == 2 and calls[1:] == [1, 2] and set(times) == {1, 2} and times[2] < times[1]
    run, _ = timed({1: 0.05, 2: 0.048})  # two threads only 4 % faster: one is kept
    assert probe_threads(run, (1, 2))[0] == 1
    assert torch.get_num_threads() == before  # the probe leaves the count as it found it


def test_intra_op_threads_restores_the_count_after_an_error():
    before = torch.get_num_threads()
    with pytest.raises(RuntimeError), intra_op_threads(1):
        assert torch.get_num_threads() == 1
        raise RuntimeError
    assert torch.get_num_threads() == before


def test_the_command_lines_raise_dynamos_recompile_limit(monkeypatch):
    import torch._dynamo

    cfg = torch._dynamo.config
    monkeypatch.setattr(cfg, "recompile_limit", 8)
    process.allow_recompiles(False)
    assert cfg.recompile_limit == 8
    process.allow_recompiles(True)
    assert cfg.recompile_limit == 64
    monkeypatch.setattr(cfg, "recompile_limit", 100)
    process.allow_recompiles(True)  # never lowered
    assert cfg.recompile_limit == 100
