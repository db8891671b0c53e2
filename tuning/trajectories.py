"""Recorded paths of several designs on the same noise, and the transient of the tracking error.

`record_designs` runs designs of any controller structure on the same held-out noise with
trajectories recorded (one population per structure) and keeps what the trajectories figure
draws (`tuning.plots.plot_trajectories`) and what `transient` measures. `with_transients` adds
the transient statistics to verification reports (docs/guide.md, "Verification statistics"):

    E(t)      the median over the recorded paths of |e(t)|, e = x_1 − x_d (a failed path
              counts until its failure)
    L         the late-window level: the mean of E over the recorded times in [T/2, T]
    A         the reference amplitude max_t |x_d(t)|
    overshoot max(0, max of E(t) − L over t < T/2)
    settling  the earliest recorded time t_s with |E(t) − L| <= 0.02·A for every t >= t_s
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

import cfc_torch
from cfc_torch import Design, Gains, Scenario, ScenarioWarning

from .verify import VerificationReport, as_designs, structure_groups

__all__ = ["SETTLING_BAND", "TRANSIENT_PATHS", "RecordedRun", "TransientStats", "record_designs", "transient",
           "with_transients"]

#: Paths of the recorded run of a report's transient statistics (and of the trajectories figure).
TRANSIENT_PATHS = 32
#: The settling band: a share of the reference amplitude max|x_d|.
SETTLING_BAND = 0.02


@dataclass(frozen=True, kw_only=True, eq=False)
class RecordedRun:
    """Designs on the same noise, trajectories recorded every `record_every` steps (float64 numpy).

    Attributes:
        names: the D designs' labels.  seed, paths: the noise.
        t: (T',) times.  x, xi: (T', D, M, n) states and filter errors ξ.  u, v: (T', D, M) the
        control after and before the dead zone.  xd: (T', M) the reference.  kc: (T', n) the
        constraints.  kb: (T', D, n) each design's barrier bounds (its own where it has them,
        else the scenario's).  dead_zone: (c_l, c_r), the dead zone's thresholds on v.
        alive: (T', D, M) whether the path had not failed by that row.
    """

    names: tuple[str, ...]
    seed: int
    paths: int
    t: np.ndarray
    x: np.ndarray
    xi: np.ndarray
    u: np.ndarray
    v: np.ndarray
    xd: np.ndarray
    kc: np.ndarray
    kb: np.ndarray
    dead_zone: tuple[float, float]
    alive: np.ndarray

    @property
    def e(self) -> np.ndarray:
        """(T', D, M) the tracking error x_1 − x_d."""
        return self.x[..., 0] - self.xd[:, None, :]


def record_designs(scenario: Scenario, designs: Mapping[str, Gains | Design], *, paths: int = TRANSIENT_PATHS,
                   seed: int = 0, t_final: float | None = None, dt: float | None = None, record_every: int = 10,
                   compile: bool = False) -> RecordedRun:
    """Run `designs` ({label: gains or design}) on the same noise with trajectories recorded.

    Args:
        paths, seed: the noise (use a held-out seed, tuning.seeds.seed_for(s, "verify", j)).
        t_final, dt: the horizon and step (default: the scenario's).
        record_every: record every m-th step (and the last).
        compile: simulate's fused path (the first call of a shape compiles: 30-70 s).
    """
    names = list(designs)
    ds = as_designs(scenario, [designs[k] for k in names])
    out: dict[str, dict[int, torch.Tensor]] = {k: {} for k in ("x", "xi", "u", "v", "alive")}
    kb: dict[int, torch.Tensor] = {}
    first = None
    for group in structure_groups(ds, list(range(len(ds)))):
        pop = Gains.stack([ds[i].gains for i in group], kb_default=scenario.kb)
        sc = ds[group[0]].scenario(scenario)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", ScenarioWarning)
            res = cfc_torch.simulate(sc, pop, t_final=t_final, dt=dt, n_paths=paths, seed=seed,
                                     record_every=record_every, compile=compile)
        first = first or res
        t = res.t.to(torch.float64)
        for slot, i in enumerate(group):
            out["x"][i] = res.x[:, slot].to(torch.float64)
            out["xi"][i] = res.xi[:, slot].to(torch.float64)
            out["u"][i] = res.u[:, slot].to(torch.float64)
            out["v"][i] = res.v[:, slot].to(torch.float64)
            out["alive"][i] = t[:, None] < res.t_failed[slot].to(torch.float64)[None, :]
            bounds = ds[i].gains.kb if ds[i].gains.kb is not None else sc.kb
            kb[i] = bounds.value(t).to(torch.float64)

    def stack(parts: dict[int, torch.Tensor]) -> np.ndarray:
        return torch.stack([parts[i] for i in range(len(ds))], dim=1).numpy()

    t = first.t.to(torch.float64)
    return RecordedRun(names=tuple(names), seed=seed, paths=paths, t=t.numpy(), x=stack(out["x"]),
                       xi=stack(out["xi"]), u=stack(out["u"]), v=stack(out["v"]),
                       xd=first.w[:, 0, :, 0].to(torch.float64).numpy() if first.population is not None
                       else first.w[:, :, 0].to(torch.float64).numpy(),
                       kc=scenario.kc.value(t).to(torch.float64).numpy(), kb=stack(kb),
                       dead_zone=(float(scenario.dead_zone.c_l), float(scenario.dead_zone.c_r)),
                       alive=stack(out["alive"]))


@dataclass(frozen=True, kw_only=True)
class TransientStats:
    """The tracking error's transient (module docstring): late level L, overshoot, settling time
    t_s (None: E leaves the band again up to the last recorded time), reference amplitude A, paths."""

    e_late_level: float
    e_overshoot: float
    e_settling_s: float | None
    reference_amplitude: float
    paths: int


def transient(run: RecordedRun, index: int) -> TransientStats:
    """The transient statistics of design `index` of a recorded run."""
    t = run.t
    abs_e = np.where(run.alive[:, index], np.abs(run.e[:, index]), np.nan)  # (T', M)
    with warnings.catch_warnings():  # rows where every path has failed: no median there
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(abs_e, axis=1)
    T = float(t[-1])
    late = t >= T / 2
    level = float(np.nanmean(med[late])) if np.isfinite(med[late]).any() else math.nan
    early = med[~late]
    over = float(max(0.0, np.nanmax(early) - level)) if early.size and np.isfinite(early).any() else 0.0
    amp = float(np.max(np.abs(run.xd)))
    outside = ~(np.abs(med - level) <= SETTLING_BAND * amp)  # NaN rows count as outside
    if not outside.any():
        settle: float | None = float(t[0])
    elif outside[-1]:
        settle = None
    else:
        settle = float(t[np.nonzero(outside)[0][-1] + 1])
    return TransientStats(e_late_level=level, e_overshoot=over, e_settling_s=settle, reference_amplitude=amp,
                          paths=run.paths)


def with_transients(reports: Sequence[VerificationReport], run: RecordedRun) -> list[VerificationReport]:
    """The reports with design i's transient statistics of `run` in their metrics (report i: design i)."""
    out = []
    for i, rep in enumerate(reports):
        st = transient(run, i)
        metrics = dataclasses.replace(rep.metrics, e_late_level=st.e_late_level, e_overshoot=st.e_overshoot,
                                      e_settling_s=st.e_settling_s, transient_paths=st.paths)
        out.append(dataclasses.replace(rep, metrics=metrics))
    return out
