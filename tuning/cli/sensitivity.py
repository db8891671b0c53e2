"""cfc-sensitivity: d metric / d log p of a gains file for every design parameter (tuning.sensitivity).

    python -m tuning.cli.sensitivity GAINS --preset NAME ...    (the same as the installed script)
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

import torch

from cfc_torch import Gains, Scenario

from ..config import load_config
from ..job import ScenarioRequest, feasible_scenario, gains_bound_reasons, load_gains_file, resolve_scenario
from ..job import with_file_structure
from ..process import allow_recompiles
from ..seeds import SeedError, seed_for
from ..sensitivity import SensitivityError, SensitivityReport, SensitivitySettings, check_inputs, format_table
from ..sensitivity import sensitivity
from .exits import fail, interrupted
from .parsers import as_request, sensitivity_parser
from .preflight import check_output_file, check_threads
from .progress import Progress

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of `cfc-sensitivity`. Returns 0, 2 on bad input (before any simulation), 130 on Ctrl-C."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = sensitivity_parser().parse_args(argv)
    try:
        scenario, gains, settings, reasons = _inputs(args)
    except (ValueError, SeedError) as exc:
        return fail(str(exc))
    torch.set_num_threads(args.threads or 1)
    allow_recompiles(settings.compile)
    structure = scenario.options.variant.name if scenario.options.variant is not None else "the paper's structure"
    print(f"cfc-sensitivity: {args.gains} ({structure}) on {scenario.name}, {settings.paths} paths of "
          f"{scenario.t_final:g} s (dt {scenario.dt:g}) in {settings.n_groups} groups, seed {settings.seed}",
          file=sys.stderr)
    for reason in reasons:
        print(f"note: {reason} (--allow-infeasible: running anyway)", file=sys.stderr)
    bar = Progress(2 * settings.n_groups, label="sensitivity", enabled=not args.no_progress)
    try:
        report = sensitivity(scenario, gains, settings, progress=lambda d, t: bar.update(d))
    except KeyboardInterrupt:
        bar.close()
        print("\ninterrupted", file=sys.stderr)
        return interrupted()
    report = dataclasses.replace(report, gains_file=str(args.gains), command=shlex.join(["cfc-sensitivity", *argv]),
                                 warnings=tuple(reasons))
    print(format_table(report))
    _write(report, args.json, args.plot)
    return 0


def _feasibility(scenario: Scenario, gains: Gains, allow: bool) -> tuple[Scenario, list[str]]:
    """(the scenario to run, why its or the gains' own bounds are infeasible); refused unless allowed."""
    scenario, reasons = feasible_scenario(scenario, allow)
    reasons = reasons + gains_bound_reasons(gains, scenario.t_final)
    if reasons and not allow:
        raise SensitivityError("; ".join(reasons) + ": the barrier is undefined there; give the gains file bounds "
                               "> 0 over the horizon (kb offset above the sum of its |amplitude|), or pass "
                               "--allow-infeasible")
    if reasons and not scenario.allow_infeasible:  # allowed: simulate runs the loop as it stands
        scenario = dataclasses.replace(scenario, allow_infeasible=True)
    return scenario, reasons


def _inputs(args: argparse.Namespace) -> tuple[Scenario, Gains, SensitivitySettings, list[str]]:
    """(scenario in the gains file's structure, gains, settings, infeasibility reasons) from the
    command line; ValueError (or SeedError) on bad input, before any simulation."""
    check_threads(args.threads)
    check_output_file("--json", args.json, "sens.json")
    check_output_file("--plot", args.plot, "sens.png")
    cfg = load_config(args.config) if args.config else None
    scenario, _ = resolve_scenario(as_request(ScenarioRequest, args), cfg)
    if not args.gains.is_file():
        raise SensitivityError(f"{args.gains}: no such gains file; give a gains JSON (e.g. a cfc-tune gains.json)")
    file = load_gains_file(args.gains, scenario.n)
    gains = file.gains
    scenario = with_file_structure(file, scenario)
    settings = SensitivitySettings(paths=args.paths, groups=args.groups, t_final=scenario.t_final, dt=scenario.dt,
                                   fd_step=args.fd_step, risk_tau=args.risk_tau,
                                   seed=0 if args.seed is None else args.seed,
                                   compile=True if args.compile is None else args.compile)
    seed_for(settings.seed, "verify", settings.n_groups - 1)
    check_inputs(scenario, gains)
    scenario, reasons = _feasibility(scenario, gains, args.allow_infeasible)
    return scenario, gains, settings, reasons


def _write(report: SensitivityReport, json_path: Path | None, plot_path: Path | None) -> None:
    from ..io import write_json

    if json_path is not None:
        write_json(json_path, report.to_dict())
        print(f"wrote {json_path}")
    if plot_path is not None:
        from ..plots import plot_sensitivity

        plot_path.parent.mkdir(parents=True, exist_ok=True)
        plot_sensitivity(report, plot_path)
        print(f"wrote {plot_path}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
