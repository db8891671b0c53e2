"""Float32 screening with float64 counts: held-out paths run in float32, and the paths that come
near a bound run again in float64 on the same noise.

A path's fate (violated or not, failed or not) is decided by its worst constraint ratio
W = max_i max_t max(|x_i|/kc_i, |ξ_i|/kb_i) against 1, and by failures. A float32 rollout's W
differs from float64's: by ~1e-6 on most paths, but the command filter's |w − α|^(1/2) turns
float32's rounding of α into a much larger change of ẇ, and on some paths the two trajectories
part by up to a few 1e-2 in W (`benchmarks/screening_margin.py`, docs/performance.md). So every
path whose float32 W lies within `margin` of 1, or that failed in float32, is simulated again in
float64 on its own noise (the seeded ε of the batch, column by column), and its float64
summaries replace the float32 ones. Counts then equal a float64 run's whenever |W32 − W64| <
margin on the paths left in float32: those with W32 <= 1 − margin are clear in float64 too, those
with W32 >= 1 + margin violate there too. The paths left in float32 keep float32 sums (rms_e_late
and the like, relative error ~1e-6) and violation times; reports say so.

The re-run's path count is padded to a power of two (at least 16) with copies of its last
path, so that a compiled engine serves many batches instead of compiling for every count.
"""

from __future__ import annotations

import dataclasses
import math

import torch

import cfc_torch
from cfc_torch import Gains, Scenario
from cfc_torch.noise import BLOCK, NoiseStream

__all__ = ["SCREEN_MARGIN", "flagged_paths", "simulate_screened", "worst_ratio"]

#: The half-width δ of the band |W32 − 1| < δ whose paths are re-run in float64 (with every failed
#: path). benchmarks/screening_margin.py gives the largest |W32 − W64| it saw and δ's factor over
#: it (docs/performance.md).
SCREEN_MARGIN = 0.2

# Per-path fields of a Result (path axis after the optional population axis), merged path by path.
_PATH_FIELDS = ("status", "failed", "t_failed", "violated", "t_violated", "int_e2", "int_e2_late", "int_e_late",
                "int_u2", "int_v2", "barrier_x", "barrier_xi", "max_abs_e", "max_abs_u", "max_abs_v", "peak_x",
                "peak_xi", "min_margin_x", "min_margin_xi", "bridge_crossing")


def worst_ratio(res: cfc_torch.Result) -> torch.Tensor:
    """W per path, ([P], M) float64: the largest |x_i|/kc_i and |ξ_i|/kb_i over channels and time."""
    return torch.maximum(res.peak_x.max(-1).values, res.peak_xi.max(-1).values).to(torch.float64)


def flagged_paths(res: cfc_torch.Result, margin: float) -> torch.Tensor:
    """Indices of the paths to re-run (any candidate): failed, or |W − 1| < margin (or W not finite).

    A path that did not fail violated exactly when W >= 1 (its ξ ratios stay below 1, else a
    barrier would have been crossed, and |x_i| >= kc_i is |x_i|/kc_i >= 1 in floating point), so
    one with W <= 1 − margin is clear in float64 too and one with W >= 1 + margin violates there too.
    """
    W = worst_ratio(res)
    flag = res.failed | ~((W - 1.0).abs() >= margin)
    if flag.dim() == 2:  # a population: a path is re-run for every candidate if any needs it
        flag = flag.any(dim=0)
    return flag.nonzero().flatten()


def _noise_columns(paths: int, r: int, seed: int, steps: int, idx: torch.Tensor, width: int) -> torch.Tensor:
    """ε of the seeded batch (the stream simulate draws) at the paths idx, padded to width columns
    with copies of the last one: (steps, width, r) float64."""
    cols = torch.cat([idx, idx[-1:].expand(width - idx.numel())])
    out = torch.empty(steps, width, r, dtype=torch.float64)
    with NoiseStream(paths, r, seed, dtype=torch.float64, device="cpu", steps=steps) as stream:
        for k in range(0, steps, BLOCK):
            k1 = min(steps, k + BLOCK)
            out[k:k1] = stream.take(k1 - k)[:, cols]
    return out


def path_block(res: cfc_torch.Result, start: int, length: int) -> cfc_torch.Result:
    """The result of the paths start .. start + length − 1 alone (per-path fields narrowed, the
    population axis kept): what a run of those paths on their own noise gives, path by path."""
    if start == 0 and length == res.violated.shape[-1]:
        return res
    dim = 1 if res.population is not None else 0
    kw = {name: getattr(res, name).narrow(dim, start, length) for name in _PATH_FIELDS
          if getattr(res, name) is not None}
    return dataclasses.replace(res, **kw)


def _merge(r32: cfc_torch.Result, r64: cfc_torch.Result, idx: torch.Tensor) -> cfc_torch.Result:
    """r32's per-path fields in float64, with r64's (its first len(idx) paths) at the paths idx."""
    dim = 1 if r32.population is not None else 0
    r64 = path_block(r64, 0, idx.numel())
    kw = {}
    for name in _PATH_FIELDS:
        a = getattr(r32, name)
        if a is None:
            continue
        b = getattr(r64, name)
        a = a.to(torch.float64) if a.is_floating_point() else a.clone()
        kw[name] = a.index_copy(dim, idx, b.to(a.dtype))
    return dataclasses.replace(r32, **kw)


def simulate_screened(scenario: Scenario, gains: Gains, *, paths: int, seed: int | None, t_final: float, dt: float,
                      margin: float = SCREEN_MARGIN, brownian_bridge: bool = False, compile: bool = False,
                      noise: torch.Tensor | None = None) -> tuple[cfc_torch.Result, int]:
    """(the result with float64 fates, the number of paths re-run in float64) for one batch.

    Runs `cfc_torch.simulate` with record_every=None in float32, then the flagged paths in
    float64 on their own noise; see the module docstring. The noise is the seeded ε of `seed`,
    or ``noise`` (float64, (steps, paths, r)) when given (seed None).
    """
    if not (0.0 < margin < 1.0):
        raise ValueError(f"screening margin = {margin!r}; give δ in (0, 1) (default {SCREEN_MARGIN})")
    kw = dict(t_final=t_final, dt=dt, record_every=None, brownian_bridge=brownian_bridge, compile=compile)
    if noise is None:
        r32 = cfc_torch.simulate(scenario, gains, n_paths=paths, seed=seed, dtype=torch.float32, **kw)
    else:
        r32 = cfc_torch.simulate(scenario, gains, noise=noise.to(torch.float32), **kw)
    idx = flagged_paths(r32, margin)
    if idx.numel() == 0:
        return _merge(r32, r32, idx), 0
    width = max(16, 1 << math.ceil(math.log2(idx.numel())))
    if noise is None:
        eps = _noise_columns(paths, scenario.plant.r, seed, r32.steps, idx, width)
    else:
        eps = noise[:, torch.cat([idx, idx[-1:].expand(width - idx.numel())])].to(torch.float64)
    r64 = cfc_torch.simulate(scenario, gains, noise=eps, **kw)
    return _merge(r32, r64, idx), int(idx.numel())
