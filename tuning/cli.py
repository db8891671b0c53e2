"""Command line: `cfc-tune` and `cfc-verify` (console scripts in pyproject.toml).

    cfc-tune --preset paper-example-1 --out runs/ex1                 # tune, verify, print the table
    cfc-tune --preset paper-example-1 --out runs/ex1 --resume        # continue after Ctrl-C or a kill
    cfc-tune --preset paper-example-1 --out runs/ex1 --resume auto   # continue if there is a run, else start
    cfc-tune --preset paper-example-1 --out runs/tiny --iterations 3 --paths 16 --horizon 2
    cfc-tune --config tuning/configs/paper_example_2_amended.toml --out runs/ex2
    cfc-verify runs/ex1/gains.json --preset paper-example-1 --paths 3000 --seed 1

--horizon/--dt set the scenario's horizon and step (checks, verification, and the minibatches
unless --tune-horizon is shorter). Exit codes: 0 verified, 3 finished but not verified, 2 bad
input (`error: ...` on stderr, before any simulation starts), 130 Ctrl-C (cfc-tune: checkpoint
saved; the same command with --resume continues it and gives the result an uninterrupted run
would have given; so does a run killed outright, e.g. by SIGKILL, from its last checkpoint).
Under torchrun both commands share their batches over the ranks and give the same result
(docs/scaling.md); there 1 means that a rank failed, and "not verified" exits 0 (torchrun
takes every nonzero code for a failure, and would restart a finished job on it).

--resume continues the run in --out and refuses when there is none; --resume auto continues it
when there is one and starts afresh when there is none. Both refuse a checkpoint of another
job (another scenario content, plant source or setting), naming what differs.

Precedence of settings: built-in defaults < the --config file < command-line flags.

Process-wide state: the commands (not the library) set torch's intra-op threads
(`--threads`, torch.set_num_threads) and raise dynamo's recompile limit (`_allow_recompiles`)
for the rest of the process; nothing else global is changed.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, TextIO

import torch

import cfc_torch
from cfc_torch import Gains

from . import distributed
from .config import Config, ConfigError, load_config, preset_scenario
from .cost import CostWeights
from .io import CheckpointError, remove_stale_temps, write_json
from .optimise import TunerSettings, TuningInterrupted, minibatch_horizon
from .params import (
    KB_EDGE_FRACTION,
    GainSpace,
    ParamError,
    barrier_base,
    barrier_limits,
    gentle_start,
    parse_box,
    parse_tune,
)
from .settings import RiskConstraint
from .report import comparison_table
from .run import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_NOT_VERIFIED, EXIT_VERIFIED, RunError, TuneJob, run_job
from .seeds import SeedError, role_range
from .verify import VerificationSettings, check_feasible, verify_population

__all__ = ["Progress", "load_gains_file", "tune_main", "verify_main"]


# ---------------------------------------------------------------------------- progress
class Progress:
    """A one-line progress bar with ETA on a stream (stderr); plain lines when not a terminal."""

    def __init__(self, total: int, *, label: str, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.total, self.label, self.enabled = max(total, 1), label, enabled
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.perf_counter()
        self.start_done: int | None = None  # set by the first update (a resumed run starts part-way)
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, done: int, info: str = "") -> None:
        if not self.enabled:
            return
        if self.start_done is None:
            self.start_done = max(0, done - 1)
        frac = min(1.0, done / self.total)
        elapsed = time.perf_counter() - self.t0
        rate_n = done - self.start_done
        eta = elapsed / rate_n * (self.total - done) if rate_n > 0 else math.nan
        width = 24
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        line = f"{self.label} [{bar}] {done}/{self.total} {100 * frac:3.0f}% ETA {_hms(eta)}" + (
            f" | {info}" if info else "")
        if self.tty:
            self.stream.write("\r\x1b[2K" + line)
            if done >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = round(s)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# ---------------------------------------------------------------------------- shared parsing
class _Parser(argparse.ArgumentParser):
    """argparse exits 2 on bad flags already; keep its message format."""


def _scenario_args(p: argparse.ArgumentParser, seed_help: str = "run seed; the noise seeds of every role (tuning, "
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
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: fastest here; "
                   "process-wide, torch.set_num_threads)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="use simulate's fused torch.compile path (default; it falls back to eager where it cannot "
                   "compile; --no-compile for tiny runs, where compiling costs more than it saves)")


def _resolve_scenario(args: argparse.Namespace, cfg: Config | None) -> tuple[cfc_torch.Scenario, dict[str, Any]]:
    if args.preset and cfg is not None and cfg.scenario is not None:
        raise ConfigError(f"--preset {args.preset} and the [scenario] of {args.config} both give a scenario; "
                          "give one of them")
    if args.preset:
        sc, info = preset_scenario(args.preset), {"preset": args.preset}
    elif cfg is not None and cfg.scenario is not None:
        sc, info = cfg.scenario, {"config": str(args.config)}
    else:
        raise ConfigError("no scenario: give --preset NAME (e.g. paper-example-1) or a --config with [scenario]")
    for flag, key, value in (("--horizon", "t_final", args.horizon), ("--dt", "dt", args.dt)):
        if value is not None:
            try:
                sc = dataclasses.replace(sc, **{key: value})
            except cfc_torch.CFCError as exc:
                raise ConfigError(f"{flag} {value:g}: {exc}") from exc
    steps = sc.t_final / sc.dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ConfigError(f"--horizon {sc.t_final:g} is not a whole number of steps --dt {sc.dt:g}")
    return sc, info


def _settings(cls: type, base: dict[str, Any], flags: dict[str, Any], where: str,
              names: dict[str, str] | None = None) -> Any:
    """cls from the config's values overridden by the given flags; a bad flag is named as typed."""
    given = {k: v for k, v in flags.items() if v is not None}
    for key, value in given.items():
        if names and key in names:
            try:
                cls(**{key: value})  # each flag alone against the defaults: the error names the flag
            except (ValueError, TypeError) as exc:
                shown = ",".join(value) if isinstance(value, tuple) else value
                raise ConfigError(f"{names[key]} {shown}: {exc}") from exc
    try:
        return cls(**{**base, **given})
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _check_positive_int(flag: str, value: int | None, minimum: int = 1, meaning: str = "") -> None:
    if value is not None and value < minimum:
        raise ConfigError(f"{flag} {value}: give an integer >= {minimum}{meaning}")


def _check_seed(seed: Any, where: str) -> None:
    try:
        role_range(seed, "tune")
    except SeedError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _first_existing(path: Path) -> Path:
    at = path
    while not at.exists() and at.parent != at:
        at = at.parent
    return at


def _check_writable(flag: str, path: Path, folder: Path) -> None:
    """Refuse an output path whose folder cannot be made or written (checked before any work)."""
    at = _first_existing(folder)
    if not at.is_dir():
        raise ConfigError(f"{flag} {path}: {at} is a file, so no folder can be made there; give another path")
    try:
        tempfile.TemporaryFile(dir=at).close()
    except OSError as exc:
        raise ConfigError(f"{flag} {path}: cannot write in {at} ({exc.strerror}); give a writable folder") from exc


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: an existing file, not a folder; give a folder (a new one, or the folder "
                          "of the run to continue with --resume)")
    _check_writable("--out", out, out)


def _check_json_target(path: Path) -> None:
    if path.is_dir():
        raise ConfigError(f"--json {path}: an existing folder; give a file name, e.g. {path / 'verify.json'}")
    _check_writable("--json", path, path.parent)


def load_gains_file(path: Path, n: int) -> tuple[Gains, dict[str, Any]]:
    """One set of gains for n channels from a JSON file (a cfc-tune gains.json or {c, a, ...})."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the gains file ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file in UTF-8 ({exc.reason} at byte {exc.start}); give a gains "
                          "JSON file") from exc
    try:
        gains = Gains.from_json(text)
        population = gains.population
        gains.broadcast(n, dtype=torch.float64, device="cpu")  # n channels (or scalars)
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    if population is not None:
        raise ConfigError(f"{path} holds {population} candidates (lists of lists); give one set of gains")
    meta: dict[str, Any] = {}
    try:
        import json

        data = json.loads(text)
        meta = data if isinstance(data, dict) else {}
    except ValueError:
        pass
    # A written-out default ζ_m (cfc-tune files) goes back to "tied to ζ".
    if gains.zeta_m is not None:
        dflt = cfc_torch.gains.default_zeta_m(gains.zeta)
        if bool(torch.allclose(gains.zeta_m.to(torch.float64), dflt.to(torch.float64), rtol=1e-12, atol=0)):
            gains = dataclasses.replace(gains, zeta_m=None)
    return gains, meta


def with_file_structure(path: Path, meta: dict[str, Any], scenario: cfc_torch.Scenario) -> cfc_torch.Scenario:
    """The scenario with the controller structure a gains file records ("controller" in its gains).

    A file that records none keeps the scenario's structure, so that files of the paper's
    structure read as they always have.
    """
    gains = meta.get("gains") if isinstance(meta.get("gains"), dict) else meta
    if not isinstance(gains, dict) or "controller" not in gains:
        return scenario
    try:
        variant = cfc_torch.variant_from_dict(gains["controller"])
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{path}: gains.controller: {exc}") from exc
    return scenario if variant == scenario.options.variant else scenario.with_controller(variant=variant)


def _allow_recompiles(enabled: bool) -> None:
    """Workaround: let torch.compile keep more specialisations per function.

    A run simulates several shapes (minibatch, finite-difference population, check batch,
    verification population, baseline groups); cfc_torch's compiled step is specialised per
    shape and hits dynamo's default limit of 8 recompiles, after which new shapes run without
    the fused kernels (measured: a minibatch iteration then takes ~35 s instead of ~15 s). Raising the
    limit is process-global, so only the command line does it, not the library.
    """
    if not enabled:
        return
    try:
        import torch._dynamo
    except ImportError:  # no dynamo: nothing compiles, nothing to raise
        return
    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(cfg, name):
            setattr(cfg, name, max(64, getattr(cfg, name)))


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _without_resume(argv: list[str]) -> list[str]:
    """argv without its --resume / --resume MODE / --resume=MODE."""
    out, skip = [], False
    for a in argv:
        if skip and a in RESUME_MODES:
            skip = False
            continue
        skip = a == "--resume"
        if not skip and not a.startswith("--resume="):
            out.append(a)
    return out


def _continue_with(argv: list[str], resume: bool = True) -> str:
    """The cfc-tune command line that continues an interrupted run (with --resume if it saved one)."""
    return shlex.join(["cfc-tune", *_without_resume(argv), *(["--resume"] if resume else [])])


def _interrupted() -> int:
    """EXIT_INTERRUPTED, after making sure CPython exits with it rather than dying of SIGINT.

    A Ctrl-C that lands inside an `exec` of a string (dataclasses and namedtuples build their
    methods that way, e.g. during a lazy import of torch._dynamo) sets CPython's "unhandled
    KeyboardInterrupt" flag even when the exception is caught further up, and `python -m
    tuning.cli` then ends killed by SIGINT (returncode -2) instead of exiting with 130; caught
    here in 2 of 20 interrupted runs under load. Every `exec` of a string resets that flag on
    entry, so a trivial one after the interrupt was handled restores the exit code. (The
    installed `cfc-tune`/`cfc-verify` scripts run as files, where the flag is not consulted;
    there this is a no-op.)
    """
    exec("pass")  # noqa: S102 - clears the flag, see above
    return EXIT_INTERRUPTED


# ---------------------------------------------------------------------------- cfc-tune
RESUME_MODES = ("on", "auto")


def _tune_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cfc-tune", description="Autotune the controller gains on a scenario, verify them on held-out "
                "noise and print a table of tuned against paper gains.")
    _scenario_args(p)
    p.add_argument("--out", type=Path, required=True, help="output folder (gains.json, history.csv, report.txt, checkpoint.pt)")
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
    p.add_argument("--c-min", type=float, help="floor of c (default 1.5, SPEC §3.3)")
    p.add_argument("--box", action="append", metavar="NAME=LO,HI", help="search box of a gain minus its floor, "
                   "e.g. --box kb=0.1,4 (the kb scale); repeatable; over the config's [box]")
    p.add_argument("--kb-edge", type=float, help="with --tune ...,kb: the fraction of the sampled loop's stability "
                   "edge dt·kb_i⁴/4 = 2 that tuned bounds may reach on channels 2..n (default 0.75)")
    g = p.add_argument_group("tuner")
    g.add_argument("--iterations", type=int, help="optimiser iterations (default 40)")
    g.add_argument("--paths", type=int, help="paths per minibatch (default 256)")
    g.add_argument("--tune-horizon", type=float, help="horizon of the minibatches (default 10 s, at most --horizon)")
    g.add_argument("--lr", type=float, help="learning rate in log-gain units (default 0.1)")
    g.add_argument("--optimizer", choices=("adam", "sgd"))
    g.add_argument("--adam-eps", type=float, help="Adam's epsilon: about the size of the gradient entries that "
                   "matter keeps the others near the start (default 1e-8; docs/guide.md)")
    g.add_argument("--lr-schedule", choices=("cosine", "constant"))
    g.add_argument("--noise", choices=("fresh", "fixed"), help="fresh minibatch noise every iteration, or fixed")
    g.add_argument("--dtype", choices=("float32", "float64"), help="minibatch precision (default float32)")
    g.add_argument("--grad-clip", type=float, help="clip each gradient entry to +-this (default 1)")
    g.add_argument("--grad-checkpoint", type=int, help="steps per activation-checkpoint segment (default: auto)")
    g.add_argument("--check-every", type=int, help="check the iterate on the check batch every N iterations (default 5)")
    g.add_argument("--check-paths", type=int, help="paths of the check batch (default 3000)")
    g.add_argument("--check-tail-level", type=float,
                   help="a check passes when the estimated violation probability is <= this (default 1e-4; 0: off, then no check path may violate)")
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
    v.add_argument("--verify-batch", type=int, help="paths per simulate call (default 1000)")
    v.add_argument("--level", type=float, help="required bound on the violation probability (default 1e-3)")
    v.add_argument("--confidence", type=float, help="of the Clopper-Pearson bound (default 0.95)")
    v.add_argument("--bridge", action="store_true", help="also estimate between-step crossings (Brownian bridge)")
    p.add_argument("--plots", action="store_true", help="write trajectories.png and history.png to --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


START_MODES = ("auto", "paper", "gentle")


_TUNER_FLAGS = {"iterations": "--iterations", "paths": "--paths", "horizon": "--tune-horizon", "dt": "--dt",
                "lr": "--lr", "adam_eps": "--adam-eps", "grad_clip": "--grad-clip", "grad_checkpoint": "--grad-checkpoint",
                "check_every": "--check-every", "check_paths": "--check-paths",
                "check_tail_level": "--check-tail-level", "seed": "--seed", "fd_step": "--fd-step",
                "zeroth_order": "--zeroth-order", "frontier_checks": "--frontier-checks", "claim_power": "--claim-power"}
_VERIFY_FLAGS = {"paths": "--verify-paths", "batch": "--verify-batch", "level": "--level",
                 "confidence": "--confidence", "seed": "--seed"}


def _tuner_settings(args: argparse.Namespace, cfgt: dict[str, Any], seed: int, compile_: bool) -> TunerSettings:
    _check_positive_int("--patience", args.patience, 0, " (0: never stop early)")
    flags = {
        "iterations": args.iterations, "paths": args.paths, "horizon": args.tune_horizon, "dt": args.dt, "lr": args.lr,
        "optimizer": args.optimizer, "adam_eps": args.adam_eps, "lr_schedule": args.lr_schedule, "noise": args.noise, "dtype": args.dtype,
        "grad_clip": args.grad_clip, "grad_checkpoint": args.grad_checkpoint, "check_every": args.check_every,
        "check_paths": args.check_paths, "seed": seed, "check_tail_level": args.check_tail_level or None,
        "allow_infeasible": True if args.allow_infeasible else None, "compile": compile_, "fd_step": args.fd_step,
        "frontier_checks": args.frontier_checks, "claim_power": args.claim_power or None,
        "zeroth_order": None if args.zeroth_order is None else tuple(
            n.strip() for n in args.zeroth_order.split(",") if n.strip() and n.strip() != "none"),
    }
    settings = _settings(TunerSettings, cfgt, flags, "tuner settings", _TUNER_FLAGS)
    if args.patience is not None:
        settings = dataclasses.replace(settings, patience=None if args.patience == 0 else args.patience)
    if args.check_tail_level == 0:
        settings = dataclasses.replace(settings, check_tail_level=None)
    if args.claim_power == 0:
        settings = dataclasses.replace(settings, claim_power=None)
    return settings


def _check_minibatch_steps(scenario: cfc_torch.Scenario, settings: TunerSettings) -> None:
    horizon, dt = minibatch_horizon(scenario, settings)
    steps = horizon / dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ConfigError(f"the minibatch horizon {horizon:g} s (--tune-horizon or [tune] horizon, at most the "
                          f"scenario's) is not a whole number of steps dt = {dt:g}; pick a horizon that is")


def _start_gains(args: argparse.Namespace, cfg: Config | None,
                 scenario: cfc_torch.Scenario) -> tuple[Gains, cfc_torch.Scenario]:
    """(start gains, the scenario in their controller structure: a --start file's own, if it records one)."""
    if args.start not in START_MODES:
        gains, meta = load_gains_file(Path(args.start), scenario.n)
        file_sc = with_file_structure(Path(args.start), meta, scenario)
        if file_sc.options.variant != scenario.options.variant and scenario.options.variant is not None:
            raise ConfigError(f"--start {args.start}: the file's gains are for the controller "
                              f"{_structure_name(file_sc)}, the config selects {_structure_name(scenario)}; start "
                              "from gains of the selected structure, or drop [scenario.options] variant")
        return gains, file_sc
    if cfg is not None and cfg.start is not None:
        try:
            cfg.start.broadcast(scenario.n, dtype=torch.float64, device="cpu")
        except cfc_torch.CFCError as exc:
            raise ConfigError(f"{args.config}: [start]: {exc}") from exc
        return cfg.start, scenario
    if scenario.paper_gains is not None:
        return scenario.paper_gains, scenario
    raise ConfigError("no start gains: the scenario has no paper gains; give [start] in the config or --start FILE")


def _structure_name(scenario: cfc_torch.Scenario) -> str:
    variant = scenario.options.variant
    return "of the paper's structure" if variant is None else f"variant {variant.name!r}"


def _build_job(args: argparse.Namespace, argv: list[str]) -> TuneJob:
    _check_positive_int("--threads", args.threads)
    _check_positive_int("--random-search", args.random_search, 0, " (0: no random search)")
    _check_out(args.out)
    cfg = load_config(args.config) if args.config else None
    scenario, info = _resolve_scenario(args, cfg)
    if args.variant is not None:
        scenario = scenario.with_controller(variant=cfc_torch.variant_from_dict(args.variant))
        info = {**info, "variant": args.variant}
    cfgt = dict(cfg.tuner) if cfg else {}
    seed = args.seed if args.seed is not None else cfgt.pop("seed", 0)
    cfgt.pop("seed", None)
    _check_seed(seed, "--seed" if args.seed is not None else "[tune].seed")
    if "horizon" in cfgt and args.tune_horizon is None:
        args.tune_horizon = cfgt.pop("horizon")
    # The CLI compiles by default (the library's settings do not); a config's [tune] compile counts too.
    compile_ = args.compile if args.compile is not None else bool(cfgt.pop("compile", True))
    cfgv = dict(cfg.verify) if cfg else {}
    cfgv.pop("compile", None)
    if cfgv.get("seed", seed) != seed:
        raise ConfigError(f"{args.config}: [verify].seed = {cfgv['seed']} differs from the run seed {seed}; cfc-tune "
                          "derives the noise of every role from one seed ([tune].seed or --seed): drop [verify].seed")
    if args.risk is not None:
        cfgt["risk"] = (cfgt.get("risk") or RiskConstraint()) if args.risk else None
    settings = _tuner_settings(args, cfgt, seed, compile_)
    _check_minibatch_steps(scenario, settings)
    weights = _settings(CostWeights, cfg.cost if cfg else {}, {}, "[cost]")
    vflags = {"paths": args.verify_paths, "batch": args.verify_batch, "level": args.level,
              "confidence": args.confidence, "seed": seed, "brownian_bridge": True if args.bridge else None,
              "allow_infeasible": True if args.allow_infeasible else None, "compile": compile_}
    verification = _settings(VerificationSettings, cfgv, vflags, "verification settings", _VERIFY_FLAGS)
    verification = dataclasses.replace(verification, t_final=scenario.t_final, dt=scenario.dt)
    if settings.allow_infeasible != verification.allow_infeasible:
        raise ConfigError("allow_infeasible differs between [tune] and [verify]; use --allow-infeasible")
    mode = args.start if args.start in START_MODES else "file"
    start, scenario = _start_gains(args, cfg, scenario)
    try:
        tune_names = parse_tune(args.tune if args.tune is not None else (cfg.tune if cfg and cfg.tune else None))
    except ParamError as exc:
        raise ConfigError(f"--tune {args.tune}: {exc}" if args.tune is not None else str(exc)) from exc
    c_min = args.c_min if args.c_min is not None else (cfg.c_min if cfg and cfg.c_min is not None else 1.5)
    if not (math.isfinite(c_min) and c_min >= 0):
        raise ConfigError(f"--c-min {c_min:g}: give a finite floor >= 0 for c (the theory asks c_i > 3/2)")
    nominal = "paper" if start is scenario.paper_gains else "given"
    variant = scenario.options.variant
    if variant is not None:  # the variant's parameters the start lacks: their documented start values
        start = _checked_start(variant.with_defaults(start, scenario.n), scenario)
    candidates: dict[str, Gains] = {}
    if mode == "gentle":
        start = gentle_start(start, scenario.n, c_min)
    elif mode == "auto" and "c" in tune_names:  # with c fixed the gentle variant is no point of the search
        candidates = {nominal: start, "gentle": gentle_start(start, scenario.n, c_min)}
    kb_edge = args.kb_edge if args.kb_edge is not None else (cfg.kb_edge if cfg and cfg.kb_edge is not None
                                                             else KB_EDGE_FRACTION)
    box = {**(cfg.box if cfg else {}), **parse_box(args.box or [])}
    space = GainSpace(start=start, n=scenario.n, tune=tune_names, c_min=c_min, box=box,
                      kb_base=barrier_base(scenario, start), kb_limit=barrier_limits(scenario.n, scenario.dt, kb_edge),
                      kb_horizon=scenario.t_final)
    refs: dict[str, Gains | cfc_torch.Design] = {}
    if scenario.paper_gains is not None and variant is not None:  # the paper's gains in the paper's structure
        refs["paper"] = cfc_torch.Design(gains=scenario.paper_gains, variant=None)
    elif scenario.paper_gains is not None:
        refs["paper"] = scenario.paper_gains if start is not scenario.paper_gains else start
    refs.update(_reference_designs(args.reference or [], scenario))
    rs = args.random_search if args.random_search is not None else (cfg.random_search if cfg and cfg.random_search
                                                                    else 0)
    return TuneJob(scenario=scenario, space=space, settings=settings, weights=weights, verification=verification,
                   out=args.out, references=refs, random_search=rs, start_candidates=candidates,
                   command=["cfc-tune", *argv],
                   scenario_info=info)


def _reference_designs(specs: list[str], scenario: cfc_torch.Scenario) -> dict[str, cfc_torch.Design]:
    """--reference NAME=FILE: each file's design (its gains in its recorded controller structure)."""
    out: dict[str, cfc_torch.Design] = {}
    for spec in specs:
        name, sep, file = spec.partition("=")
        if not sep or not name.strip() or not file.strip():
            raise ConfigError(f"--reference {spec}: give NAME=FILE, e.g. --reference "
                              "integral=examples/results/paper_example_1_integral_tuned.json")
        if name.strip() in ("tuned", "paper", "start") or name.strip() in out:
            raise ConfigError(f"--reference {spec}: the name {name.strip()!r} is taken; pick another")
        path = Path(file.strip())
        gains, meta = load_gains_file(path, scenario.n)
        variant = with_file_structure(path, meta, scenario.with_controller(variant=None)).options.variant
        out[name.strip()] = cfc_torch.Design(gains=gains, variant=variant)
    return out


def _checked_start(start: Gains, scenario: cfc_torch.Scenario) -> Gains:
    """The start gains, with the variant's parameters checked against the scenario's n channels."""
    try:
        start.broadcast_variant(scenario.options.variant.param_rows(scenario.n), scenario.n, dtype=torch.float64,
                                device="cpu")
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"start gains: {exc}") from exc
    return start


def _resume_flag(job: TuneJob, mode: str | None) -> bool:
    """run_job's resume for --resume MODE: 'on' always, 'auto' where a checkpoint exists, else never."""
    ckpt = Path(job.out) / "checkpoint.pt"
    if mode == "on" and not ckpt.is_file():
        raise RunError(f"--resume: {ckpt} does not exist; run without --resume (or with --resume auto) to start "
                       "this job")
    return mode == "on" or (mode == "auto" and ckpt.exists())


def tune_main(argv: list[str] | None = None) -> int:
    """Entry point of `cfc-tune`. Returns the exit code (0 verified, 3 not verified, 2 bad input, 130 Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _tune_parser().parse_args(argv)
    try:
        distributed.setup()  # under torchrun: join the group; rank 0 alone prints and writes
        distributed.mute_other_ranks()
        job = _build_job(args, argv)
        check_feasible(job.scenario, job.scenario.t_final, job.settings.allow_infeasible)
        resume = _resume_flag(job, args.resume)
    except (ValueError, SeedError) as exc:  # ConfigError, ParamError, CFCError, InfeasibleScenarioError ...
        return _fail(str(exc))
    except KeyboardInterrupt:  # while reading the config or importing a plant: nothing started
        print("\ninterrupted before the run started; nothing saved", file=sys.stderr)
        return _interrupted()
    torch.set_num_threads(args.threads)
    remove_stale_temps(job.out)  # temp files of writes that a kill cut short
    s = job.settings
    _allow_recompiles(s.compile)
    bar = Progress(s.iterations, label="tune", enabled=not args.no_progress)
    if job.start_candidates:
        origin = "the better of " + " / ".join(job.start_candidates) + " on the check batch"
    elif args.start not in START_MODES:
        origin = f"--start {args.start}"
    elif args.start == "gentle":
        origin = f"the gentle start (c_i = {job.space.c_min + 0.1:g})"
    else:
        origin = "the [start] of --config" if job.space.start is not job.scenario.paper_gains else "the paper gains"
    print(f"cfc-tune: {job.scenario.name}, tuning {','.join(job.space.tune)} "
          f"({job.space.dim} parameters) from {origin}; "
          f"{s.iterations} iterations x {s.paths} paths of {minibatch_horizon(job.scenario, s)[0]:g} s; "
          f"checks {s.check_paths} paths, verification {job.verification.paths} paths of "
          f"{job.scenario.t_final:g} s (dt {job.scenario.dt:g}); output {job.out}", file=sys.stderr)

    def progress(record: dict[str, Any], state: dict[str, Any]) -> None:
        best = record.get("best_verified_score")
        info = (f"cost {record['cost']:.4g} viol {record['violation_fraction']:.3f} "
                f"best verified {'-' if best is None else f'{best:.4g}'}")
        bar.update(record["iteration"], info)

    phase_bars: dict[str, Progress] = {}

    def phase(name: str, done: int, total: int) -> None:
        if name not in phase_bars:
            phase_bars[name] = Progress(total, label=name, enabled=not args.no_progress)
        phase_bars[name].update(done)

    try:
        restart = distributed.restarted() and (job.out / "checkpoint.pt").exists()  # torchrun --max-restarts
        res = run_job(job, resume=resume or restart, progress=progress, phase_progress=phase)
    except TuningInterrupted as exc:
        bar.close()
        print(f"\ninterrupted after iteration {exc.iteration}; checkpoint saved to {exc.checkpoint}.\n"
              f"continue with: {_continue_with(argv)}",
              file=sys.stderr)
        return _interrupted()
    except KeyboardInterrupt:  # landed outside the tuner's own handlers (e.g. before it started)
        bar.close()
        ckpt = Path(job.out) / "checkpoint.pt"
        saved = ckpt.exists()
        print(f"\ninterrupted; {f'checkpoint at {ckpt}' if saved else 'nothing saved yet'}.\n"
              f"continue with: {_continue_with(argv, resume=saved)}", file=sys.stderr)
        return _interrupted()
    except (RunError, ParamError, ConfigError, CheckpointError) as exc:
        return _fail(str(exc))
    except distributed.RankFailure as exc:
        return distributed.report_failure(exc)
    payload = res.payload
    print(res.table)
    print()
    print(payload["gains_table"])
    print()
    print(("VERIFIED: " if payload["verified"] else "NOT VERIFIED: ") + payload["verification"]["reason"]
          + f" [returned: {payload['selected']}]")
    print(f"wrote {job.out / 'gains.json'}, {job.out / 'history.csv'}, {job.out / 'report.txt'}")
    if args.plots and distributed.is_main():
        from .plots import plot_history, plot_trajectories
        from .seeds import seed_for

        refs = {"returned": cfc_torch.Design.from_dict(payload["gains"]), **job.references}
        plot_trajectories(job.scenario, refs, job.out / "trajectories.png", paths=3,
                          seed=seed_for(job.settings.seed, "verify", 99_999))
        if payload["history"]:
            plot_history(payload["history"], job.out / "history.png")
        print(f"wrote {job.out / 'trajectories.png'}, {job.out / 'history.png'}")
    return distributed.exit_code(res.exit_code)


# ---------------------------------------------------------------------------- cfc-verify
def _verify_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cfc-verify", description="Verify gains on held-out noise: count violating paths and give the "
                "one-sided Clopper-Pearson upper bound on the violation probability, and the estimated probability "
                "that a verification on as many fresh paths passes.",
                epilog="exit codes: 0 verified, 3 not verified, 2 bad input, 130 interrupted (Ctrl-C). "
                "See docs/cli.md.")
    p.add_argument("gains", type=Path, help="a gains JSON file (a cfc-tune gains.json, or {c, a, gamma, sigma, zeta}); "
                   "its recorded controller structure is used, and without --preset/--config its recorded scenario")
    _scenario_args(p, seed_help="run seed of the held-out noise (default: for a cfc-tune file, the file's run seed "
                   "+ 1, noise the tuner never used; for other files 0). The tuner's own held-out noise is its run "
                   "seed: give it to repeat the tuner's verification")
    p.add_argument("--paths", type=int, help="paths (default 3000)")
    p.add_argument("--batch", type=int, help="paths per simulate call (default 1000)")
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


def _check_not_tuned_on(path: Path, meta: dict[str, Any], vs: VerificationSettings) -> None:
    """Honesty check: the verification seeds must not be among those the gains were tuned on."""
    seeds = meta.get("seeds")
    tuned = seeds.get("tune") if isinstance(seeds, dict) else None
    if tuned is None:
        return
    if not (isinstance(tuned, list) and len(tuned) == 2 and all(isinstance(v, int) for v in tuned)):
        raise ConfigError(f"{path}: seeds.tune = {tuned!r}; expected [lo, hi] as cfc-tune writes it (or no seeds)")
    lo, hi = tuned
    clash = [s for s in vs.seeds() if lo <= s < hi]
    if clash:
        raise ConfigError(f"verification seeds {clash[:3]} were used for tuning these gains; use another --seed")


def _file_run_seed(path: Path, meta: dict[str, Any]) -> int | None:
    """The run seed of a cfc-tune gains file (its seeds.seed), None for other files."""
    seeds = meta.get("seeds")
    seed = seeds.get("seed") if isinstance(seeds, dict) else None
    if seed is None:
        return None
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise ConfigError(f"{path}: seeds.seed = {seed!r}; expected the run seed cfc-tune writes (an int >= 0)")
    return seed


def _scenario_from_file(args: argparse.Namespace, path: Path) -> None:
    """Without --preset and --config: the preset or config a cfc-tune gains file records (and its horizon)."""
    if args.preset or args.config:
        return
    try:
        import json

        info = json.loads(path.read_text(encoding="utf-8")).get("scenario")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        info = None
    if not isinstance(info, dict) or not (info.get("preset") or info.get("config")):
        raise ConfigError(f"{path} records no scenario (it is not a cfc-tune gains.json); give --preset NAME or "
                          "--config FILE")
    if info.get("preset"):
        args.preset = info["preset"]
    else:
        args.config = Path(info["config"])
        if not args.config.is_file():
            raise ConfigError(f"{path} was made with --config {args.config}, which does not exist here; give "
                              "--config FILE (or --preset NAME)")
    for attr, key in (("horizon", "t_final"), ("dt", "dt")):
        if getattr(args, attr) is None and isinstance(info.get(key), (int, float)):
            setattr(args, attr, float(info[key]))


def _verify_seed(args: argparse.Namespace, cfgv: dict[str, Any], run_seed: int | None) -> tuple[int, str]:
    """(the run seed of the verification noise, a sentence saying whose noise it is)."""
    if args.seed is not None or "seed" in cfgv:
        seed = args.seed if args.seed is not None else cfgv["seed"]
        _check_seed(seed, "--seed" if args.seed is not None else "[verify].seed")
        whose = ("the tuner's own held-out noise (its final verification)" if seed == run_seed else
                 "held-out noise the tuner never used" if run_seed is not None else "held-out noise")
        return seed, whose
    if run_seed is None:
        return 0, "held-out noise of run seed 0"
    return run_seed + 1, (f"held-out noise the tuner never used (its run seed is {run_seed}; --seed {run_seed} "
                          "repeats its own verification)")


def _verify_inputs(args: argparse.Namespace) -> tuple[cfc_torch.Scenario, Gains, dict[str, Any],
                                                       VerificationSettings, str]:
    """(scenario in the file's structure, gains, the file's metadata, settings, whose noise) from the command line."""
    _check_positive_int("--threads", args.threads)
    if args.json is not None:
        _check_json_target(args.json)
    _scenario_from_file(args, args.gains)
    cfg = load_config(args.config) if args.config else None
    scenario, _ = _resolve_scenario(args, cfg)
    gains, meta = load_gains_file(args.gains, scenario.n)
    scenario = with_file_structure(args.gains, meta, scenario)
    cfgv = dict(cfg.verify) if cfg else {}
    seed, whose = _verify_seed(args, cfgv, _file_run_seed(args.gains, meta))
    cfgv.pop("seed", None)
    flags = {"paths": args.paths, "batch": args.batch, "level": args.level, "confidence": args.confidence,
             "dtype": args.dtype, "precision": args.precision, "seed": seed,
             "brownian_bridge": True if args.bridge else None, "early_stop": True if args.early_stop else None,
             "allow_infeasible": True if args.allow_infeasible else None,
             "compile": True if args.compile is None else args.compile}
    vs = _settings(VerificationSettings, cfgv, flags, "verification settings",
                   {"paths": "--paths", "batch": "--batch", "level": "--level", "confidence": "--confidence"})
    vs = dataclasses.replace(vs, t_final=scenario.t_final, dt=scenario.dt)
    _check_not_tuned_on(args.gains, meta, vs)
    file_scenario = meta.get("scenario", {}).get("name") if isinstance(meta.get("scenario"), dict) else None
    if file_scenario and file_scenario != scenario.name:
        print(f"note: {args.gains} was made for scenario {file_scenario!r}; verifying on {scenario.name!r}",
              file=sys.stderr)
    check_feasible(scenario, scenario.t_final, vs.allow_infeasible)
    if args.compare_paper and scenario.paper_gains is None:
        raise ConfigError(f"--compare-paper: scenario {scenario.name!r} has no paper gains")
    return scenario, gains, meta, vs, whose


def verify_main(argv: list[str] | None = None) -> int:
    """Entry point of `cfc-verify`. Returns 0 verified, 3 not verified, 2 bad input, 130 Ctrl-C."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _verify_parser().parse_args(argv)
    try:
        distributed.setup()  # under torchrun: join the group; rank 0 alone prints and writes
        distributed.mute_other_ranks()
        scenario, gains, _, vs, whose = _verify_inputs(args)
    except (ValueError, SeedError) as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        print("\ninterrupted before verification started", file=sys.stderr)
        return _interrupted()
    torch.set_num_threads(args.threads)
    _allow_recompiles(vs.compile)
    cands: dict[str, Gains | cfc_torch.Design] = {"gains": gains}
    if args.compare_paper:  # the paper's gains in the paper's structure, on the same noise
        cands["paper"] = cfc_torch.Design(gains=scenario.paper_gains, variant=None)
    bar = Progress(vs.paths, label="verify", enabled=not args.no_progress)
    structure = scenario.options.variant.name if scenario.options.variant is not None else "the paper's structure"
    print(f"cfc-verify: {args.gains} ({structure}) on {scenario.name}, {vs.paths} paths of {scenario.t_final:g} s "
          f"(dt {scenario.dt:g}, {vs.dtype}{', screened' if vs.screened else ''}), run seed {vs.seed}: {whose}",
          file=sys.stderr)
    try:
        reports = verify_population(scenario, list(cands.values()), vs, progress=lambda d, t: bar.update(d),
                                    ledger=args.ledger)
    except KeyboardInterrupt:
        bar.close()
        print("\ninterrupted", file=sys.stderr)
        return _interrupted()
    except distributed.RankFailure as exc:
        return distributed.report_failure(exc)
    except ValueError as exc:
        return _fail(str(exc))
    by_name = dict(zip(cands, reports, strict=True))
    rep = by_name["gains"]
    print(comparison_table(by_name))
    print()
    print(rep.line())
    if rep.bridge_expected_extra is not None:
        print(f"Brownian bridge: about {rep.bridge_expected_extra:.3g} more paths may cross between steps "
              "(violations are counted at the steps)")
    if args.json and distributed.is_main():
        write_json(args.json, {"scenario": scenario.name, "gains_file": str(args.gains), "noise": whose,
                               "command": shlex.join(["cfc-verify", *argv]),
                               "reports": {k: r.to_dict() for k, r in by_name.items()}})
    return distributed.exit_code(EXIT_VERIFIED if rep.verified else EXIT_NOT_VERIFIED)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(tune_main())
