"""The minibatch gradient: one simulate call with autodiff, CRN central differences where autodiff is biased.

θ -> gains (tuning.params) -> simulate a minibatch of paths on one noise seed (every path of
the minibatch and every finite-difference probe share its noise: common random numbers) ->
the minibatch loss -> backward; the entries of θ named in TunerSettings.zeroth_order (ζ, ζ_m:
autodiff ignores how the filter's sign() switching instants move, NUMERICS.md) are replaced by
central differences of the same loss on the same noise.

The loss is tuning.cost.cost with the weights of the iteration (the margin-penalty objective),
or, with a risk constraint, the tracking, effort and failure parts plus the augmented
Lagrangian term of CVaR_β(ρ) <= ρ̄ (tuning.settings.RiskConstraint).

Under torchrun the minibatch is split over the ranks: every rank draws the union batch's noise
from the iteration's seed and simulates its own contiguous share of the paths
(tuning.distributed.path_slice); the loss is a mean over paths, so the path-count-weighted mean
of the ranks' gradients, losses and probe losses (tuning.distributed.weighted_mean_grad) is the
union batch's, to float rounding, and bit-identical on every rank. The risk constraint's CVaR is
not a mean over paths: with it every rank runs the whole minibatch.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import torch

import cfc_torch
from cfc_torch import Result, Scenario, ScenarioWarning

from . import distributed
from .cost import CostValue, CostWeights, augmented_lagrangian, cost, worst_ratio_cvar
from .params import GainSpace
from .settings import RiskConstraint

__all__ = ["Minibatch", "MinibatchGradient", "RiskState", "minibatch_gradient", "minibatch_loss"]


@dataclass(frozen=True, kw_only=True)
class RiskState:
    """The risk constraint's outer-loop values: target ρ̄ (None: not yet set), multiplier λ, penalty μ."""

    target: float | None
    multiplier: float
    penalty: float

    @classmethod
    def start(cls, risk: RiskConstraint) -> RiskState:
        return cls(target=risk.target, multiplier=risk.multiplier, penalty=risk.penalty)


@dataclass(frozen=True, kw_only=True)
class Minibatch:
    """What one minibatch simulates: horizon, step, paths, noise seed, dtype, checkpointing."""

    horizon: float
    dt: float
    paths: int
    seed: int
    dtype: torch.dtype
    checkpoint_every: int | None
    compile: bool


@dataclass
class MinibatchGradient:
    """The outcome of one minibatch.

    Attributes:
        grad: dL/dθ (dim,) float64, with the zeroth-order entries replaced (not clipped).
        value: the loss and its parts (tuning.cost.CostValue; with a risk constraint the part
            "risk" is ψ).
        record: history columns (autodiff and central-difference entries, the engine, the paths
            this rank simulated, and with a risk constraint "cvar", the minibatch's CVaR_β(ρ)).
    """

    grad: torch.Tensor
    value: CostValue
    record: dict


@dataclass(frozen=True)
class _Share:
    """This rank's part of a minibatch: its noise (steps, paths_r, r), or None for the whole seeded batch."""

    noise: torch.Tensor | None
    paths: int

    @property
    def split(self) -> bool:
        return self.noise is not None


def _share(scenario: Scenario, batch: Minibatch, risk: RiskConstraint | None) -> _Share:
    """The whole batch in one process (or with a risk constraint), else this rank's path_slice."""
    if distributed.world_size() <= 1 or risk is not None:
        return _Share(noise=None, paths=batch.paths)
    steps = round(batch.horizon / batch.dt)
    eps = cfc_torch.noise.make_noise(steps, batch.paths, scenario.plant.r, seed=batch.seed, dtype=batch.dtype)
    sl = distributed.path_slice(batch.paths)
    return _Share(noise=eps[:, sl].contiguous(), paths=sl.stop - sl.start)


def _simulate(scenario: Scenario, gains, batch: Minibatch, share: _Share, q0: float,
              grad_ckpt: int | None) -> Result:
    noise = {"noise": share.noise} if share.split else {"n_paths": batch.paths, "seed": batch.seed}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioWarning)  # refused or overridden by the caller
        return cfc_torch.simulate(scenario, gains, t_final=batch.horizon, dt=batch.dt, **noise, dtype=batch.dtype,
                                  record_every=None, barrier_onset=q0, checkpoint_every=grad_ckpt,
                                  compile=batch.compile)


def _union_value(value: CostValue, share: _Share) -> CostValue:
    """The union batch's loss and parts from the ranks' (weighted by paths; detached)."""
    if not share.split:
        return value
    names = list(value.parts)
    local = torch.stack([value.total.detach(), *(value.parts[k].detach() for k in names),
                         value.violation_fraction, value.failed_fraction]).to(torch.float64)
    mean = distributed.weighted_mean_grad(local, share.paths)
    return CostValue(total=mean[0], parts={k: mean[1 + i] for i, k in enumerate(names)},
                     violation_fraction=mean[-2], failed_fraction=mean[-1])


def minibatch_loss(result: Result, weights: CostWeights, risk: RiskConstraint | None,
                   risk_state: RiskState | None) -> CostValue:
    """The loss of a minibatch result: the cost, or tracking + ψ(CVaR_β(ρ) − ρ̄) with a risk constraint."""
    if risk is None:
        return cost(result, weights)
    base = cost(result, replace(weights, barrier=0.0, peak=0.0))
    if risk_state.target is None:  # no check has set the level yet
        return CostValue(total=base.total, parts={**base.parts, "risk": torch.zeros_like(base.total)},
                         violation_fraction=base.violation_fraction, failed_fraction=base.failed_fraction)
    cvar = worst_ratio_cvar(result, risk.beta)
    psi = augmented_lagrangian(cvar - risk_state.target, risk_state.multiplier, risk_state.penalty)
    return CostValue(total=base.total + psi, parts={**base.parts, "risk": psi},
                     violation_fraction=base.violation_fraction, failed_fraction=base.failed_fraction)


def minibatch_gradient(scenario: Scenario, space: GainSpace, theta: torch.Tensor, batch: Minibatch, *,
                       weights: CostWeights, fd_index: list[int], fd_step: float,
                       risk: RiskConstraint | None = None, risk_state: RiskState | None = None) -> MinibatchGradient:
    """dL/dθ on one minibatch (module docstring). theta: (dim,) float64 (not modified)."""
    share = _share(scenario, batch, risk)
    th = theta.detach().clone().requires_grad_(True)
    res = _simulate(scenario, space.to_gains(th), batch, share, weights.barrier_onset, batch.checkpoint_every)
    value = minibatch_loss(res, weights, risk, risk_state)
    value.total.backward()
    grad = th.grad.detach().to(torch.float64).clone()
    if share.split:
        grad = distributed.weighted_mean_grad(grad, share.paths)
        value = _union_value(value, share)
    record: dict = {"engine": str(res.engine), "paths_simulated": share.paths}
    if risk is not None:
        record["cvar"] = float(worst_ratio_cvar(res, risk.beta).detach())
    if fd_index:
        labels = space.labels()
        fd = _central_differences(scenario, space, theta.detach(), fd_index, fd_step, batch, share, weights, risk,
                                  risk_state)
        for j, i in enumerate(fd_index):
            record[f"grad_autodiff_{labels[i]}"] = float(grad[i])
            record[f"grad_fd_{labels[i]}"] = float(fd[j])
        grad[fd_index] = fd
    return MinibatchGradient(grad=grad, value=value, record=record)


def _central_differences(scenario, space, theta, index, h, batch, share, weights, risk, risk_state) -> torch.Tensor:
    """Central differences of the minibatch loss in θ[index], on the minibatch's own noise.

    All 2·len(index) probes run as one population on the same seed (common random numbers),
    without autograd. Returns (len(index),) float64.
    """
    probes = []
    for i in index:
        for sign in (1.0, -1.0):
            p = theta.clone()
            p[i] += sign * h
            probes.append(p)
    with torch.no_grad():
        res = _simulate(scenario, space.to_gains(torch.stack(probes)), batch, share, weights.barrier_onset, None)
        j = minibatch_loss(res, weights, risk, risk_state).total.to(torch.float64)
    if share.split:
        j = distributed.weighted_mean_grad(j, share.paths)
    return ((j[0::2] - j[1::2]) / (2.0 * h)).to(torch.float64)
