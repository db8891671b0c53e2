"""Figures: trajectories of several gain sets against the bounds, and the cost history.

matplotlib is imported inside the functions only (the library and the CLI never need it).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import torch

import cfc_torch
from cfc_torch import Gains, Scenario

__all__ = ["plot_history", "plot_trajectories"]


def plot_trajectories(
    scenario: Scenario,
    gains: Mapping[str, Gains],
    path: str | os.PathLike,
    *,
    t_final: float | None = None,
    dt: float | None = None,
    paths: int = 3,
    seed: int = 0,
    record_every: int = 10,
) -> None:
    """x_i(t) of each gain set (same noise) between the time-varying bounds ±kc_i(t), and e = x_1 - x_d, to a PNG.

    Recorded rows where |x_i| >= kc_i(t) (a constraint violation) are marked with a red x; the
    reference x_d is drawn on the x_1 panel.

    Args:
        gains: {label: gains}, e.g. {"paper": ..., "tuned": ...}.
        paths: paths drawn per gain set (thin lines; the same noise for every set).
        seed: noise seed (use a held-out one, tuning.seeds.seed_for(s, "verify", j)).
        record_every: plot every m-th step.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(gains)
    pop = Gains.stack([gains[k] for k in names])
    with torch.no_grad():
        res = cfc_torch.simulate(scenario, pop, t_final=t_final, dt=dt, n_paths=paths, seed=seed,
                                 record_every=record_every)
    t = res.t.to(torch.float64)
    kc = scenario.kc.value(t).numpy()  # (T', n): the constraint bounds at the recorded times
    x = res.x.to(torch.float64).numpy()  # (T', P, M, n)
    xd = res.w[:, 0, :, 0].to(torch.float64).numpy()
    t = t.numpy()
    n = scenario.n
    fig, axes = plt.subplots(n + 1, 1, figsize=(9, 2.2 * (n + 1)), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    marked = False
    for i in range(n):
        ax = axes[i]
        ax.plot(t, kc[:, i], "k--", lw=1, label="±kc_i(t)" if i == 0 else None)
        ax.plot(t, -kc[:, i], "k--", lw=1)
        if i == 0:
            ax.plot(t, xd[:, 0], "k-", lw=0.8, label="x_d")
        for p, name in enumerate(names):
            for m in range(x.shape[2]):
                ax.plot(t, x[:, p, m, i], color=colours[p % len(colours)], lw=0.7, alpha=0.8,
                        label=name if (m == 0 and i == 0) else None)
        out = abs(x[..., i]) >= kc[:, i, None, None]  # (T', P, M)
        rows = out.nonzero()[0]
        if rows.size:
            ax.plot(t[rows], x[..., i][out], "rx", ms=4, label="|x_i| >= kc_i" if not marked else None)
            marked = True
        ax.set_ylabel(f"x_{i + 1}")
    ax = axes[n]
    for p in range(len(names)):
        e = x[:, p, :, 0] - xd
        for m in range(e.shape[1]):
            ax.plot(t, e[:, m], color=colours[p % len(colours)], lw=0.7, alpha=0.8)
    ax.set_ylabel("e = x_1 - x_d")
    ax.set_xlabel("t [s]")
    handles = [h for a in axes for h in a.get_legend_handles_labels()[0]]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(f"{scenario.name}: {paths} paths per gain set, same noise (seed {seed})")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_history(history: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> None:
    """Cost and its parts, violation fraction and gradient norm per iteration, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [h["iteration"] for h in history]
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax = axes[0]
    for key in ("cost", "tracking_late", "tracking", "barrier", "peak", "failure"):
        vals = [max(float(h.get(key, 0.0)), 1e-12) for h in history]
        ax.semilogy(it, vals, label=key, lw=1.2 if key == "cost" else 0.8)
    checks = [(h["iteration"], h["check_score"]) for h in history if h.get("check_passed")]
    if checks:
        ax.semilogy(*zip(*checks, strict=True), "k*", label="check passed (score)")
    ax.legend(fontsize=7, ncol=2)
    ax.set_ylabel("cost")
    axes[1].plot(it, [h["violation_fraction"] for h in history])
    axes[1].set_ylabel("violation fraction\n(minibatch)")
    axes[2].semilogy(it, [max(float(h["grad_norm"]), 1e-12) for h in history])
    axes[2].set_ylabel("grad norm")
    axes[2].set_xlabel("iteration")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
