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
    """x_i(t) of each gain set (same noise) with ±kc_i(t), and e = x_1 - x_d, to a PNG.

    Args:
        gains: {label: gains}, e.g. {"paper": ..., "tuned": ...}.
        paths: paths drawn per gain set (thin lines; the same noise for every set).
        seed: noise seed (use a held-out one, tuning.seeds.seed_for(s, "verify", j)).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(gains)
    pop = Gains.stack([gains[k] for k in names])
    with torch.no_grad():
        res = cfc_torch.simulate(scenario, pop, t_final=t_final, dt=dt, n_paths=paths, seed=seed,
                                 record_every=record_every)
    t = res.t.numpy()
    kc = scenario.kc.value(res.t.to(torch.float64)).numpy()
    n = scenario.n
    fig, axes = plt.subplots(n + 1, 1, figsize=(9, 2.2 * (n + 1)), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i in range(n):
        ax = axes[i]
        ax.plot(t, kc[:, i], "k--", lw=1, label="±kc" if i == 0 else None)
        ax.plot(t, -kc[:, i], "k--", lw=1)
        for p, name in enumerate(names):
            x = res.x[:, p, :, i].numpy()
            for m in range(x.shape[1]):
                ax.plot(t, x[:, m], color=colours[p % len(colours)], lw=0.7, alpha=0.8,
                        label=name if (m == 0 and i == 0) else None)
        ax.set_ylabel(f"x_{i + 1}")
    ax = axes[n]
    xd = res.w[:, 0, :, 0].numpy()
    for p, name in enumerate(names):
        e = res.x[:, p, :, 0].numpy() - xd
        for m in range(e.shape[1]):
            ax.plot(t, e[:, m], color=colours[p % len(colours)], lw=0.7, alpha=0.8)
    ax.set_ylabel("e = x_1 - x_d")
    ax.set_xlabel("t [s]")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{scenario.name}: {paths} paths per gain set, same noise (seed {seed})")
    fig.tight_layout()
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
