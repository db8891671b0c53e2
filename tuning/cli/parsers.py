"""The argparse parsers of cfc-tune, cfc-verify and cfc-sensitivity, and their options as requests.

docs/cli.md and docs/sensitivity.md list every option with its help text, as written here
(tests/test_readme.py checks that they agree).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import TypeVar

import cfc_torch

__all__ = ["RESUME_MODES", "Parser", "as_request", "scenario_args", "sensitivity_parser", "tune_parser",
           "verify_parser"]

#: --resume modes: "on" (the bare flag) continues the run in --out, "auto" continues it or starts afresh.
RESUME_MODES = ("on", "auto")

R = TypeVar("R")


class Parser(argparse.ArgumentParser):
    """argparse exits 2 on bad flags already; keep its message format."""


def as_request(cls: type[R], args: argparse.Namespace) -> R:
    """The request dataclass (tuning.job.TuneRequest, VerifyRequest, ...) of the parsed options: its fields by name."""
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})


def scenario_args(p: argparse.ArgumentParser, seed_help: str = "run seed; the noise seeds of every role (tuning, "
                   "checks, held-out verification) derive from it, disjoint by construction (default 0)") -> None:
    p.add_argument("--preset", choices=sorted(cfc_torch.presets.PRESETS),
                   help="one of the paper's examples (docs/reproducing.md)")
    p.add_argument("--config", type=Path, help="TOML file: a custom scenario and/or settings (docs/cli.md, "
                   "\"TOML reference\")")
    p.add_argument("--horizon", type=float, help="horizon T in seconds of the scenario, checks and verification "
                   "(default: the scenario's, 30 s for the presets)")
    p.add_argument("--dt", type=float, help="step in seconds (default: the scenario's, 1e-3)")
    p.add_argument("--seed", type=int, default=None, help=seed_help)
    p.add_argument("--allow-infeasible", action="store_true",
                   help="run on a scenario whose bounds reach <= 0 (results are never verified there)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads for the whole run (default: "
                   "1 for tuning, where small batches run fastest on one thread; for held-out verification, one "
                   "core is left to the noise draw: 1 thread on two cores, on more the faster of 1 and all cores "
                   "but one on a short probe, said in the report)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="use simulate's fused torch.compile path (default; it falls back to eager where it cannot "
                   "compile; --no-compile for tiny runs, where compiling costs more than it saves)")


def tune_parser() -> argparse.ArgumentParser:
    p = Parser(prog="cfc-tune", description="Autotune the controller gains on a scenario, verify them on held-out "
               "noise and print a table of tuned against paper gains.",
               epilog="exit codes: 0 verified, 3 not verified, 2 bad input (error: ... on stderr, before any long "
               "work), 130 interrupted (Ctrl-C; --resume continues), 1 a rank failed under torchrun. See docs/cli.md.")
    scenario_args(p)
    p.add_argument("--out", type=Path, required=True,
                   help="output folder (gains.json, history.csv, report.txt, checkpoint.pt)")
    p.add_argument("--resume", nargs="?", const="on", choices=RESUME_MODES, default=None,
                   help="continue the run in --out from its checkpoint (refused if there is none, or if it is "
                   "another job's); '--resume auto': continue it if there is one, else start afresh")
    p.add_argument("--tune", help="gains to tune, comma-separated, of c,a,gamma,sigma,zeta,zeta_m,kb and a "
                   "variant's k_I, Gamma, ell (default: c,a,gamma,sigma,zeta; kb: one scale per channel on the "
                   "barrier bounds kb_i(t))")
    p.add_argument("--start", default="auto",
                   help="start gains: 'auto' (default: check the paper gains and their gentle variant, start from "
                        "the better), 'paper', 'gentle' (every c_i = c_min + 0.1) or a gains JSON file")
    p.add_argument("--variant", choices=("paper", *cfc_torch.variants.VARIANTS),
                   help="controller structure: 'paper' (the paper's, default) or a variant of the same family that "
                   "cancels a drift the paper's laws leave as a bias (docs/model.md#controller-variants); its "
                   "parameters (k_I, Gamma, ell) start at their documented values and join --tune by name")
    p.add_argument("--reference", action="append", metavar="NAME=FILE",
                   help="a gains file to run beside the tuned and paper gains in the final table, on the same "
                   "held-out noise and in its own controller structure (e.g. a variant's shipped design); repeatable")
    p.add_argument("--c-min", type=float, help="floor of c (default 1.5: the stability argument asks c_i > 3/2, docs/model.md)")
    p.add_argument("--box", action="append", metavar="NAME=LO,HI", help="search box of a gain minus its floor, "
                   "e.g. --box kb=0.1,4 (the kb scale); repeatable; over the config's [box]")
    p.add_argument("--kb-edge", type=float, help="with --tune ...,kb: the fraction of the sampled loop's stability "
                   "edge dt·kb_i⁴/4 = 2 that tuned bounds may reach on channels 2..n (default 0.75)")
    g = p.add_argument_group("tuner")
    g.add_argument("--iterations", type=int, help="optimiser iterations (default 40)")
    g.add_argument("--paths", type=int, help="paths per minibatch (default 256)")
    g.add_argument("--tune-horizon", type=float, help="horizon of the minibatches (default 10 s, at most --horizon)")
    g.add_argument("--lr", type=float, help="learning rate in log-gain units (default 0.1)")
    g.add_argument("--optimizer", choices=("adam", "sgd"), help="the gradient step: Adam (default) or SGD "
                   "with momentum 0.9")
    g.add_argument("--adam-eps", type=float, help="Adam's epsilon: about the size of the gradient entries that "
                   "matter keeps the others near the start (default 1e-8; docs/guide.md)")
    g.add_argument("--lr-schedule", choices=("cosine", "constant"), help="learning rate over the iterations: "
                   "cosine decay from --lr to 0.3 x --lr (default) or constant")
    g.add_argument("--noise", choices=("fresh", "fixed"), help="fresh minibatch noise every iteration, or fixed")
    g.add_argument("--dtype", choices=("float32", "float64"), help="minibatch precision (default float32)")
    g.add_argument("--grad-clip", type=float, help="clip each gradient entry to +-this (default 1)")
    g.add_argument("--grad-checkpoint", type=int, help="steps per activation-checkpoint segment (default: auto)")
    g.add_argument("--check-every", type=int,
                   help="check the iterate on the check batch every N iterations (default 5)")
    g.add_argument("--check-paths", type=int, help="paths of the check batch (default 3000)")
    g.add_argument("--check-tail-level", type=float,
                   help="a check passes when the estimated violation probability is <= this (default 1e-4; 0: off, "
                   "then no check path may violate)")
    g.add_argument("--claim-power", type=float,
                   help="a check passes when the predicted probability that the held-out verification (--verify-paths "
                        "at --level) passes is at least this, from the check's estimated violation rate and the "
                        "estimator's measured scatter (default 0.95; 0: off, then --check-tail-level decides)")
    g.add_argument("--frontier-checks", type=int,
                   help="after the loop, bisect from the best passing iterate towards the best-tracking failed one "
                        "with N checks (default 0: off; TunerSettings.frontier_checks)")
    g.add_argument("--patience", type=int, help="early stop after N iterations without improvement (0: never)")
    g.add_argument("--zeroth-order", help="gains whose gradient comes from CRN central differences instead of "
                   "autodiff, comma-separated, or 'none' (default: zeta,zeta_m)")
    g.add_argument("--fd-step", type=float, help="central-difference step in log-gain units (default 0.05)")
    g.add_argument("--random-search", type=int, help="also run the random-search baseline with N candidates")
    g.add_argument("--risk", action=argparse.BooleanOptionalAction, default=None,
                   help="safety as a constraint: minimise tracking subject to CVaR of the worst constraint ratio, "
                        "an augmented Lagrangian driven by the checks (settings: [risk] in --config); --no-risk: "
                        "the margin-penalty cost")
    v = p.add_argument_group("verification")
    v.add_argument("--verify-paths", type=int, help="held-out paths (default 3000)")
    v.add_argument("--verify-batch", type=int, help="paths per noise seed of the checks and the held-out "
                   "verification (default 1000)")
    v.add_argument("--verify-batches-per-call", type=int, help="batches run side by side in one simulate call "
                   "(default 4; execution only: the results are those of one call per batch)")
    v.add_argument("--level", type=float, help="required bound on the violation probability (default 1e-3)")
    v.add_argument("--confidence", type=float, help="of the Clopper-Pearson bound (default 0.95)")
    v.add_argument("--bridge", action="store_true", help="also estimate between-step crossings (Brownian bridge)")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=None,
                   help="write trajectories.png and history.png to --out (default, where matplotlib is importable; "
                   "--no-plots: skip them)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


def verify_parser() -> argparse.ArgumentParser:
    p = Parser(prog="cfc-verify", description="Verify gains on held-out noise: count violating paths and give the "
               "one-sided Clopper-Pearson upper bound on the violation probability, and the estimated probability "
               "that a verification on as many fresh paths passes.",
               epilog="exit codes: 0 verified, 3 not verified, 2 bad input, 130 interrupted (Ctrl-C). "
               "See docs/cli.md.")
    p.add_argument("gains", type=Path, help="a gains JSON file (a cfc-tune gains.json, or {c, a, gamma, sigma, zeta}); "
                   "its recorded controller structure is used, and without --preset/--config its recorded scenario")
    scenario_args(p, seed_help="run seed of the held-out noise (default: for a cfc-tune file, the file's run seed "
                   "+ 1, noise the tuner never used; for other files 0). The tuner's own held-out noise is its run "
                   "seed: give it to repeat the tuner's verification")
    p.add_argument("--paths", type=int, help="paths (default 3000)")
    p.add_argument("--batch", type=int, help="paths per noise seed: batch j runs on its own seed (default 1000)")
    p.add_argument("--batches-per-call", type=int, help="batches run side by side in one simulate call (default 4; "
                   "execution only: the results are those of one call per batch)")
    p.add_argument("--level", type=float, help="required bound (default 1e-3)")
    p.add_argument("--confidence", type=float, help="confidence of the bound (default 0.95)")
    p.add_argument("--dtype", choices=("float64", "float32"), help="precision of the counted paths (default "
                   "float64, in which claims are made)")
    p.add_argument("--precision", choices=("screened", "exact"), help="with float64: 'screened' (default) runs "
                   "every path in float32 and re-runs in float64 the paths near a bound, so counts are float64's; "
                   "'exact' runs every path in float64")
    p.add_argument("--bridge", action="store_true", help="also estimate between-step crossings (Brownian bridge)")
    p.add_argument("--early-stop", action="store_true", help="stop once the bound can no longer reach the level")
    p.add_argument("--compare-paper", action="store_true", help="run the paper gains on the same noise, print a table")
    p.add_argument("--json", type=Path, help="write the report(s) to this JSON file")
    p.add_argument("--ledger", type=Path, help="keep each finished batch in this file; rerun with it to continue "
                   "an interrupted verification (same result as an uninterrupted one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


# ---------------------------------------------------------------------------- cfc-sensitivity
_SENSITIVITY_EPILOG = ("exit codes: 0 done, 2 bad input (error: ... on stderr, before any simulation), 130 "
                       "interrupted (Ctrl-C). The table gives each estimate with the half-width of its 95 % interval; "
                       "--json writes both estimates, their intervals and the settings. See docs/sensitivity.md.")
#: Help of the shared scenario flags, in the words of this command.
_SENSITIVITY_HELP = {
    "horizon": "horizon T in seconds of every run (default: the scenario's, 30 s for the presets)",
    "allow_infeasible": "run on a scenario or gains whose bounds reach <= 0 (the report lists where; the risk "
                        "and the barrier are not meaningful there)",
}


def sensitivity_parser() -> argparse.ArgumentParser:
    p = Parser(prog="cfc-sensitivity", description="d metric / d log(gain) for every design parameter, by pathwise "
               "gradients and central differences on common random numbers, with 95 % intervals.",
               epilog=_SENSITIVITY_EPILOG)
    p.add_argument("gains", type=Path, help="a gains JSON file (a cfc-tune gains.json, or {c, a, gamma, sigma, zeta}); "
                   "its recorded controller structure is used")
    scenario_args(p, seed_help="run seed: group g of paths runs on the held-out noise seed_for(seed, 'verify', g) "
                   "(default 0)")
    for action in p._actions:
        action.help = _SENSITIVITY_HELP.get(action.dest, action.help)
    p.add_argument("--paths", type=int, default=256, help="paths in all (default 256)")
    p.add_argument("--groups", type=int, help="groups of paths, one noise seed each, for the intervals "
                   "(default min(8, paths))")
    p.add_argument("--fd-step", type=float, default=0.05, help="central-difference step in log p (default 0.05)")
    p.add_argument("--risk-tau", type=float, default=0.1, help="width tau of the risk measure's soft hinge "
                   "(default 0.1)")
    p.add_argument("--json", type=Path, help="also write the full report (both estimates, their intervals, the "
                   "settings) to this JSON file")
    p.add_argument("--plot", type=Path, help="also write a bar chart of the estimates (PNG)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p
