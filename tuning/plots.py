"""Figures: trajectories of several gain sets against the bounds, the cost history, the paper's
figures 2-7 as bands over paths, the filter comparison and the sensitivity bars.

matplotlib is imported inside the functions only (the library and the CLI never need it).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

import cfc_torch
from cfc_torch import Design, Gains, Scenario

from .records import IterationRecord
from .sensitivity import CENTRAL, METRICS, MetricSensitivity, SensitivityReport
from .trajectories import TRANSIENT_PATHS, RecordedRun, record_designs, transient
from .verify import as_designs, structure_groups

__all__ = ["plot_comparison_errors", "plot_history", "plot_paper_figures", "plot_sensitivity", "plot_trajectories",
           "simulate_designs"]


def simulate_designs(scenario: Scenario, candidates: Sequence[Gains | Design], **kwargs: Any
                     ) -> tuple[cfc_torch.Result, torch.Tensor]:
    """Simulate candidates of any controller structure on the same noise (one population per structure).

    Returns (the result of the first structure's population, for the shared signals, and x of
    every candidate in order, float64, shape (T', P, M, n)). kwargs go to `cfc_torch.simulate`.
    """
    designs = as_designs(scenario, list(candidates))
    xs: dict[int, torch.Tensor] = {}
    first = None
    for group in structure_groups(designs, list(range(len(designs)))):
        pop = Gains.stack([designs[i].gains for i in group], kb_default=scenario.kb)
        with torch.no_grad():
            res = cfc_torch.simulate(designs[group[0]].scenario(scenario), pop, **kwargs)
        first = first or res
        for slot, i in enumerate(group):
            xs[i] = res.x[:, slot].to(torch.float64)
    return first, torch.stack([xs[i] for i in range(len(designs))], dim=1)


#: Line styles of the designs' medians (with their colours), so that overlapping curves stay apart.
_STYLES = ("-", "--", "-.", ":")


def plot_trajectories(
    scenario: Scenario,
    gains: Mapping[str, Gains | Design] | None,
    path: str | os.PathLike,
    *,
    t_final: float | None = None,
    dt: float | None = None,
    paths: int = TRANSIENT_PATHS,
    seed: int = 0,
    record_every: int = 10,
    compile: bool = False,
    recorded: RecordedRun | None = None,
    returned: str | None = None,
) -> None:
    """The designs on the same noise against their bounds, to a PNG.

    Left: each state x_i(t) against ±kc_i(t), the tracking error e = x_1 - x_d and the control
    u(t); right: each filter error ξ_i(t) against the design's ±kb_i(t) (its own bounds where it
    has them, drawn in its colour; the scenario's in black), v(t) with the dead zone's thresholds
    c_l, c_r, and the median |e| with its late level and the 2 % settling band (the transient of
    the reports, tuning.trajectories). Every signal is drawn as its median and 5-95 % band over
    the paths, each design in its own colour and line style; recorded rows where some path has
    |x_i| >= kc_i are marked with a red x. The states are the model's, without units ("[-]").

    Args:
        gains: {label: gains or design}, e.g. {"paper": ..., "tuned": ...}; None with `recorded`.
        paths: paths per design (the same noise for every design).
        seed: noise seed (use a held-out one, tuning.seeds.seed_for(s, "verify", j)).
        record_every: plot every m-th step.
        compile: simulate's fused path (for long horizons; the first call of a shape compiles).
        recorded: a run of `tuning.trajectories.record_designs` to draw instead of simulating.
        returned: the label of the returned design, marked in the legend.
    """
    import warnings

    import numpy as np

    plt = _pyplot()
    run = recorded if recorded is not None else record_designs(
        scenario, gains, paths=paths, seed=seed, t_final=t_final, dt=dt, record_every=record_every, compile=compile)
    names = list(run.names)
    t, n = run.t, scenario.n
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(n + 2, 2, figsize=(13, 2.3 * (n + 2) + 0.8), sharex=True, squeeze=False)

    def style(d: int) -> dict[str, Any]:
        return {"color": colours[d % len(colours)], "ls": _STYLES[d % len(_STYLES)]}

    def label(d: int) -> str:
        return f"{names[d]} (returned)" if names[d] == returned else names[d]

    def band(ax, values, d: int, legend: bool = False) -> None:  # values (T', M), NaN after a failure
        with warnings.catch_warnings():  # rows where every path has failed: no band there
            warnings.simplefilter("ignore", RuntimeWarning)
            lo, med, hi = np.nanquantile(values, [0.05, 0.5, 0.95], axis=1)
        st = style(d)
        ax.fill_between(t, lo, hi, color=st["color"], alpha=0.18, lw=0)
        ax.plot(t, med, lw=1.3, label=label(d) if legend else None, **st)

    alive = run.alive
    x = np.where(alive[..., None], run.x, np.nan)
    xi = np.where(alive[..., None], run.xi, np.nan)
    marked = False
    scenario_kb = scenario.kb.value(torch.as_tensor(t, dtype=torch.float64)).numpy()
    own_kb = [d for d in range(len(names)) if not np.allclose(run.kb[:, d], scenario_kb)]
    for i in range(n):
        ax = axes[i, 0]
        ax.plot(t, run.kc[:, i], "k--", lw=1, label="±kc_i(t)" if i == 0 else None)
        ax.plot(t, -run.kc[:, i], "k--", lw=1)
        if i == 0:
            ax.plot(t, run.xd[:, 0], "k-", lw=0.9, label="x_d")
        for d in range(len(names)):
            band(ax, x[:, d, :, i], d, legend=i == 0)
        out = np.abs(x[..., i]) >= run.kc[:, i, None, None]  # (T', D, M)
        rows, ds, ms = np.nonzero(out)
        if rows.size:
            ax.plot(t[rows], x[rows, ds, ms, i], "rx", ms=4, label="|x_i| >= kc_i" if not marked else None)
            marked = True
        ax.set_ylabel(f"x_{i + 1} [-]")
        ax = axes[i, 1]
        shared = [d for d in range(len(names)) if d not in own_kb]
        if shared:
            ax.plot(t, run.kb[:, shared[0], i], "k-.", lw=1, label="±kb_i(t)" + (" (scenario)" if own_kb else ""))
            ax.plot(t, -run.kb[:, shared[0], i], "k-.", lw=1)
        for d in own_kb:
            c = style(d)["color"]
            ax.plot(t, run.kb[:, d, i], color=c, ls=(0, (5, 1, 1, 1)), lw=1.1, label=f"±kb_i(t) of {names[d]}")
            ax.plot(t, -run.kb[:, d, i], color=c, ls=(0, (5, 1, 1, 1)), lw=1.1)
        for d in range(len(names)):
            band(ax, xi[:, d, :, i], d)
        ax.set_ylabel(f"ξ_{i + 1} [-]")
    ax_e, ax_u = axes[n, 0], axes[n + 1, 0]
    ax_v, ax_zoom = axes[n, 1], axes[n + 1, 1]
    e = np.where(alive, run.e, np.nan)
    u = np.where(alive, run.u, np.nan)
    v = np.where(alive, run.v, np.nan)
    for d in range(len(names)):
        band(ax_e, e[:, d], d)
        band(ax_u, u[:, d], d)
        band(ax_v, v[:, d], d)
        st = transient(run, d)  # the report's transient: late level of the median |e| and settling time
        ax_e.axhline(st.e_late_level, color=style(d)["color"], lw=0.7, ls=":")
        if st.e_settling_s is not None:
            ax_e.axvline(st.e_settling_s, color=style(d)["color"], lw=0.8, ls=style(d)["ls"])
    ax_e.axhline(0.0, color="k", lw=0.6)
    ax_e.set_ylabel("e = x_1 - x_d [-]")
    ax_e.set_title("dotted: late level of the median |e|; vertical: its 2 % settling time", fontsize=8)
    ax_u.set_ylabel("u = D(v) [-]")
    c_l, c_r = run.dead_zone
    for ax in (ax_v, ax_zoom):
        ax.axhspan(c_l, c_r, color="0.5", alpha=0.25, lw=0,
                   label=f"dead zone [c_l, c_r] = [{c_l:g}, {c_r:g}]" if ax is ax_v else None)
        for c in run.dead_zone:
            ax.axhline(c, color="k", lw=0.9, ls=":")
    ax_v.set_ylabel("v [-]")
    # the dead zone at its own scale: the medians of v (the design's style) and u (thin) within a few widths of it
    width = max(abs(c_l), abs(c_r))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for d in range(len(names)):
            ax_zoom.plot(t, np.nanmedian(v[:, d], axis=1), lw=1.2, **style(d))
            ax_zoom.plot(t, np.nanmedian(u[:, d], axis=1), lw=0.6, color=style(d)["color"], alpha=0.7)
    ax_zoom.set_ylim(c_l - 3 * width, c_r + 3 * width)
    ax_zoom.set_ylabel("v, u near the\ndead zone [-]")
    ax_zoom.set_title("medians: v (design's line) and u = D(v) (thin), between the thresholds c_l, c_r", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    handles, labels = [], []
    for a in axes.flat:
        for h, lab in zip(*a.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=8, frameon=False)
    fig.suptitle(f"{scenario.name}: {run.paths} paths per design on the same noise (seed {run.seed}); "
                 "median and 5-95 % band", fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 0.98))
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: The cost and its parts, as the history names them (those present and not zero throughout are drawn).
_COST_TERMS = ("cost", "tracking_late", "tracking", "effort", "barrier", "peak", "failure", "risk", "violation")


def _positive(v: Any) -> float:
    """v where a log axis can draw it, else NaN (a gap, not a floor)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if f > 0 and math.isfinite(f) else math.nan


def plot_history(history: Sequence[IterationRecord | Mapping[str, Any]], path: str | os.PathLike) -> None:
    """Cost and its parts, violation fraction and gradient norm per iteration, to a PNG.

    `history`: the tuner's records (tuning.records.IterationRecord), or their dict forms (a
    gains.json's "history"). Only the cost terms the history has are drawn, and of those only
    the ones not zero throughout; a zero or missing value is a gap on the log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    history = [h if isinstance(h, IterationRecord) else IterationRecord.from_dict(h) for h in history]
    import numpy as np

    it = [h.iteration for h in history]
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax = axes[0]
    for key in _COST_TERMS:
        vals = [_positive(h.columns.get(key)) for h in history]
        if all(np.isnan(vals)):  # a term the history lacks, or zero throughout: not drawn
            continue
        ax.semilogy(it, vals, label=key, lw=1.2 if key == "cost" else 0.8, marker="." if len(it) < 30 else None)
    checks = [(h.iteration, h.check.score) for h in history if h.check is not None and h.check.passed]
    if checks:
        ax.semilogy(*zip(*checks, strict=True), "k*", label="check passed (score)")
    ax.legend(fontsize=7, ncol=2)
    ax.set_ylabel("minibatch cost [-]")
    axes[1].plot(it, [h.violation_fraction for h in history])
    axes[1].set_ylabel("violation fraction\n(minibatch) [-]")
    axes[2].semilogy(it, [_positive(h.columns.get("grad_norm")) for h in history])
    axes[2].set_ylabel("grad norm [-]")
    axes[2].set_xlabel("iteration")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------- bands over paths
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(ax, t, paths, colour: str, label: str, sample: int | None = 0) -> None:
    """Median and 5-95 % band over paths of one signal, and one sample path.

    Args:
        t: (T',) times.  paths: (T', M) values; NaN where a path is gone (after its failure),
            so the band is over the paths still running.  sample: index of the sample path, or
            None for none.
    """
    import warnings

    import numpy as np

    with warnings.catch_warnings():  # rows where every path has failed stay NaN: no band there
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, med, hi = np.nanquantile(paths, [0.05, 0.5, 0.95], axis=1)
    ax.fill_between(t, lo, hi, color=colour, alpha=0.25, lw=0)
    ax.plot(t, med, color=colour, lw=1.4, label=f"{label}: median, 5-95 %")
    if sample is not None:
        ax.plot(t, paths[:, sample], color=colour, lw=0.6, alpha=0.9, ls=":", label=f"{label}: sample path")


def _bounds(ax, t, k, label: str) -> None:
    ax.plot(t, k, "k--", lw=1, label=label)
    ax.plot(t, -k, "k--", lw=1)


def _save(fig, path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    fig.clf()


def plot_paper_figures(
    t,
    traj: Mapping[str, Any],
    designs: Sequence[str],
    kc,
    folder: str | os.PathLike,
    *,
    dead_zone: tuple[float, float] | None = None,
    sample: int = 0,
    title: str = "",
) -> list[str]:
    """The paper's figures 2-7 as bands over paths, one PNG each, every design on one axis.

    Args:
        t: (T',) times.
        traj: numpy arrays, shape (T', D, M) for "xd", "u", "v" and (T', D, M, n) for "x",
            "theta", "r" (D = len(designs), M paths, the same noise for every design); NaN
            where a path is gone (after its failure), so each band is over the running paths.
        designs: the D labels, e.g. ["paper", "tuned"].
        kc: (T', n) constraints kc_i(t).
        folder: where the PNGs go (created).
        dead_zone: (c_l, c_r) drawn on the v panel of figure 7.
        sample: index of the sample path (the same path, i.e. the same noise, for each design).
        title: prefix of every figure title (e.g. the scenario and the number of paths).

    Returns:
        The paths written: fig2_x1.png, fig3_x2.png, fig4_x3.png, fig5_theta.png, fig6_r.png,
        fig7_u_v.png.
    """
    plt = _pyplot()
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    n = traj["x"].shape[-1]
    written = []

    def fig_of(rows: int, name: str, caption: str):
        fig, axes = plt.subplots(rows, 1, figsize=(9, 2.6 * rows + 0.6), sharex=True, squeeze=False)
        fig.suptitle(f"{title}{caption}", fontsize=10)
        written.append(str(out / name))
        return fig, axes[:, 0]

    # Fig. 2: x_1 against x_d under ±kc_1, and the tracking error.
    fig, (ax, ax_e) = fig_of(2, "fig2_x1.png", "Fig. 2: output x_1 and reference x_d, constraint ±kc_1")
    _bounds(ax, t, kc[:, 0], "±kc_1")
    ax.plot(t, traj["xd"][:, 0, 0], "k", lw=1.2, label="x_d")
    for d, name in enumerate(designs):
        _band(ax, t, traj["x"][:, d, :, 0], colours[d], name, sample)
        _band(ax_e, t, traj["x"][:, d, :, 0] - traj["xd"][:, d], colours[d], name, sample)
    ax.set_ylabel("x_1")
    ax_e.set_ylabel("e = x_1 - x_d")
    ax.legend(fontsize=7, ncol=3, loc="upper right")
    ax_e.set_xlabel("t [s]")
    _save(fig, written[-1])
    # Figs. 3-4 (and further states): x_i under ±kc_i.
    for i in range(1, n):
        fig, (ax,) = fig_of(1, f"fig{i + 2}_x{i + 1}.png", f"Fig. {i + 2}: state x_{i + 1}, constraint ±kc_{i + 1}")
        _bounds(ax, t, kc[:, i], f"±kc_{i + 1}")
        for d, name in enumerate(designs):
            _band(ax, t, traj["x"][:, d, :, i], colours[d], name, sample)
        ax.set_ylabel(f"x_{i + 1}")
        ax.set_xlabel("t [s]")
        ax.legend(fontsize=7, ncol=3, loc="upper right")
        _save(fig, written[-1])
    # Figs. 5-6: adaptive estimates and compensation signals, one panel per channel.
    for key, num, sym, caption in (("theta", n + 2, "θ̂", "adaptive estimates"), ("r", n + 3, "r", "error compensation signals")):
        fig, axes = fig_of(n, f"fig{num}_{key}.png", f"Fig. {num}: {caption} " + ", ".join(f"{sym}_{i + 1}" for i in range(n)))
        for i, ax in enumerate(axes):
            for d, name in enumerate(designs):
                _band(ax, t, traj[key][:, d, :, i], colours[d], name, sample)
            ax.set_ylabel(f"{sym}_{i + 1}")
        axes[0].legend(fontsize=7, ncol=2, loc="upper right")
        axes[-1].set_xlabel("t [s]")
        _save(fig, written[-1])
    # Fig. 7: the virtual control v (dead-zone input) and the actual control u.
    fig, (ax_v, ax_u) = fig_of(2, f"fig{n + 4}_u_v.png", f"Fig. {n + 4}: control v (before the dead zone) and u")
    for d, name in enumerate(designs):
        _band(ax_v, t, traj["v"][:, d], colours[d], name, sample)
        _band(ax_u, t, traj["u"][:, d], colours[d], name, sample)
    if dead_zone is not None:
        for c in dead_zone:
            ax_v.axhline(c, color="k", lw=0.8, ls="--")
    ax_v.set_ylabel("v")
    ax_u.set_ylabel("u = D(v)")
    ax_u.set_xlabel("t [s]")
    ax_v.legend(fontsize=7, ncol=2, loc="upper right")
    _save(fig, written[-1])
    plt.close("all")
    return written


def plot_comparison_errors(t, errors: Mapping[str, Any], path: str | os.PathLike, *, title: str = "",
                           sample: int | None = None) -> None:
    """Tracking error bands of several designs on the same noise, one panel per group.

    Args:
        t: (T',) times.
        errors: {panel title: {variant label: (T', M) array of e = x_1 - x_d, NaN after a
            path's failure}}.
        sample: index of a sample path to draw too (default none).
    """
    plt = _pyplot()
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(len(errors), 1, figsize=(9, 2.8 * len(errors) + 0.6), sharex=True, squeeze=False)
    for ax, (panel, series) in zip(axes[:, 0], errors.items(), strict=True):
        for k, (label, e) in enumerate(series.items()):
            _band(ax, t, e, colours[k], label, sample)
        ax.set_title(panel, fontsize=9)
        ax.set_ylabel("e = x_1 - x_d [-]")
        ax.legend(fontsize=7, ncol=2, loc="upper right")  # each panel its own: colours follow the panel's order
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    _save(fig, path)
    plt.close(fig)


def _bars(cells: Sequence[MetricSensitivity]) -> tuple[list[float], list[list[float]]]:
    """Bar lengths (NaN where a value is missing) and matplotlib's xerr arms [below, above]: an
    arm from the estimate to each end of its interval, none where the end is missing or lies on
    the other side of the estimate."""
    est, err = [], [[], []]
    for cell in cells:
        e = math.nan if cell.estimate is None else cell.estimate
        lo, hi = (math.nan if v is None else v for v in cell.ci)
        est.append(e)
        err[0].append(max(e - lo, 0.0) if math.isfinite(lo) else 0.0)
        err[1].append(max(hi - e, 0.0) if math.isfinite(hi) else 0.0)
    return est, err


def plot_sensitivity(report: SensitivityReport, path: str | os.PathLike) -> None:
    """Bars of d metric / d log p with their intervals, one panel per metric (a cfc-sensitivity report).

    The metrics are those of `tuning.sensitivity.METRICS` that every row has (a report read back
    from an older file may hold fewer); rows estimated by central differences are marked "*".
    """
    plt = _pyplot()
    rows = report.sensitivity
    labels = list(rows)
    metrics = [m for m in METRICS if all(m in r.metrics for r in rows.values())]
    central = [rows[k].estimate_from == CENTRAL for k in labels]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 0.32 * len(labels) + 1.6), sharey=True,
                             squeeze=False)
    for ax, name in zip(axes[0], metrics, strict=True):
        est, err = _bars([rows[k].metrics[name] for k in labels])
        ax.barh(range(len(labels)), est, xerr=err, color=["C1" if c else "C0" for c in central], capsize=2)
        ax.axvline(0.0, color="k", lw=0.6)
        ax.set_title(f"d {name} / d log p", fontsize=9)
        # A linear axis, each bar labelled with its value: the many near-zero rows (a_i, γ_i, σ_i)
        # read as what they are, and their size is in the label.
        for y, e in enumerate(est):
            ax.annotate(f"{e:.2g}", (0.0, y), xytext=(3 if not e < 0 else -3, 0), textcoords="offset points",
                        ha="left" if not e < 0 else "right", va="center", fontsize=7)
    axes[0, 0].set_yticks(range(len(labels)), [k + (" *" if c else "") for k, c in zip(labels, central, strict=True)])
    axes[0, 0].invert_yaxis()
    fig.suptitle(f"{report.scenario}: {report.paths} paths of {report.t_final:g} s "
                 f"(* central difference; others autodiff; bars: {report.confidence:.0%} intervals)", fontsize=9)
    _save(fig, path)
    plt.close(fig)
