"""cfc-verify: verify a gains file on held-out noise and print the claim."""

from __future__ import annotations

import shlex
import sys

import torch

import cfc_torch
from cfc_torch import Gains

from .. import distributed
from ..io import write_json
from ..job import VerifyInputs, VerifyRequest, verify_inputs
from ..process import allow_recompiles
from ..report import comparison_table
from ..seeds import SeedError
from ..verify import VerificationReport, verify_population
from .exits import EXIT_NOT_VERIFIED, EXIT_VERIFIED, fail, interrupted
from .parsers import as_request, verify_parser
from .preflight import check_output_file, check_threads
from .progress import Progress

__all__ = ["verify_main"]


def verify_main(argv: list[str] | None = None) -> int:
    """Entry point of `cfc-verify`. Returns 0 verified, 3 not verified, 2 bad input, 130 Ctrl-C."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = verify_parser().parse_args(argv)
    try:
        distributed.setup()  # under torchrun: join the group; rank 0 alone prints and writes
        distributed.mute_other_ranks()
        check_threads(args.threads)
        check_output_file("--json", args.json, "verify.json")
        inputs = verify_inputs(as_request(VerifyRequest, args), note=lambda line: print(line, file=sys.stderr))
    except (ValueError, SeedError) as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        print("\ninterrupted before verification started", file=sys.stderr)
        return interrupted()
    scenario, vs = inputs.scenario, inputs.settings
    torch.set_num_threads(args.threads or 1)
    allow_recompiles(vs.compile)
    cands: dict[str, Gains | cfc_torch.Design] = {"gains": inputs.gains}
    if args.compare_paper:  # the paper's gains in the paper's structure, on the same noise
        cands["paper"] = cfc_torch.Design(gains=scenario.paper_gains, variant=None)
    bar = Progress(vs.paths, label="verify", enabled=not args.no_progress)
    print(_banner(args.gains, inputs), file=sys.stderr)
    try:
        reports = verify_population(scenario, list(cands.values()), vs, progress=lambda d, t: bar.update(d),
                                    ledger=args.ledger)
    except KeyboardInterrupt:
        bar.close()
        print("\ninterrupted", file=sys.stderr)
        return interrupted()
    except distributed.RankFailure as exc:
        return distributed.report_failure(exc)
    except ValueError as exc:
        return fail(str(exc))
    by_name = dict(zip(cands, reports, strict=True))
    rep = by_name["gains"]
    _print_result(by_name)
    if args.json and distributed.is_main():
        write_json(args.json, {"scenario": scenario.name, "gains_file": str(args.gains), "noise": inputs.whose,
                               "command": shlex.join(["cfc-verify", *argv]),
                               "reports": {k: r.to_dict() for k, r in by_name.items()}})
    return distributed.exit_code(EXIT_VERIFIED if rep.verified else EXIT_NOT_VERIFIED)


def _banner(path: object, inputs: VerifyInputs) -> str:
    """The line that says what is verified: the file, its structure, the scenario, the paths, whose noise."""
    scenario, vs = inputs.scenario, inputs.settings
    structure = scenario.options.variant.name if scenario.options.variant is not None else "the paper's structure"
    return (f"cfc-verify: {path} ({structure}) on {scenario.name}, {vs.paths} paths of {scenario.t_final:g} s "
            f"(dt {scenario.dt:g}, {vs.dtype}{', screened' if vs.screened else ''}), run seed {vs.seed}: "
            f"{inputs.whose}")


def _print_result(by_name: dict[str, VerificationReport]) -> None:
    """The comparison table, the claim of the gains, how the machine was used, the bridge's estimate."""
    rep = by_name["gains"]
    print(comparison_table(by_name))
    print()
    print(rep.line())
    print(_threads_line(rep), file=sys.stderr)
    if rep.bridge_expected_extra is not None:
        print(f"Brownian bridge: about {rep.bridge_expected_extra:.3g} more paths may cross between steps "
              "(violations are counted at the steps)")


def _threads_line(rep: VerificationReport) -> str:
    """How the verification used the machine, e.g. 'verification ran on 2 intra-op threads (probe: ...)'."""
    line = f"verification ran on {rep.threads} intra-op thread{'s' if rep.threads != 1 else ''}"
    if rep.thread_probe:
        line += " (probe of 300 steps: " + ", ".join(f"{k} thread{'s' if k != '1' else ''} {v:.2f} s"
                                                     for k, v in rep.thread_probe.items()) + ")"
    if rep.precision == "screened":
        line += f"; float32 screen, {rep.float64_reruns} paths re-run in float64"
    return line
