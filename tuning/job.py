"""Job assembly: what a command line asks for, resolved into a `TuneJob` or a verification's inputs.

A request (`TuneRequest`, `VerifyRequest`) holds the values of a command's options, None where an
option is not given. `tune_job` and `verify_inputs` resolve it against the `--config` file and
the built-in defaults (defaults < the config file < the options) and check every value before
anything runs: errors are `ConfigError` (a ValueError) naming the option as the command line
spells it (`--tune`, `--kb-edge`) or the config key, the value and a fix.

    request = TuneRequest(preset="paper-example-1", out=Path("runs/ex1"), iterations=3)
    job = tune_job(request, command=["cfc-tune", "--preset", "paper-example-1", ...])
    result = tuning.run.run_job(job)

Gains files (a cfc-tune gains.json, or a JSON object {c, a, gamma, sigma, zeta, ...}) are read
by `load_gains_file` into a `GainsFile`; `with_file_structure` gives the scenario in the
controller structure the file records, and `check_gains_bounds` refuses a file whose own barrier
bounds reach <= 0.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

import cfc_torch
from cfc_torch import ControllerVariant, Gains, Scenario

from .config import Config, ConfigError, load_config, preset_scenario, read_text
from .cost import CostWeights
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
from .run import ScenarioInfo, TuneJob
from .seeds import SeedError, role_range
from .settings import RiskConstraint, TunerSettings, minibatch_horizon
from .verify import VerificationSettings, check_feasible

__all__ = [
    "START_MODES",
    "GainsFile",
    "ScenarioInfo",
    "ScenarioRequest",
    "TuneRequest",
    "VerifyInputs",
    "VerifyRequest",
    "check_gains_bounds",
    "check_int",
    "feasible_scenario",
    "gains_bound_reasons",
    "load_gains_file",
    "reference_designs",
    "resolve_scenario",
    "tune_job",
    "verify_inputs",
    "with_file_structure",
]

#: --start modes; any other value is a gains file.
START_MODES = ("auto", "paper", "gentle")


# ---------------------------------------------------------------------------- requests
@dataclass(frozen=True, kw_only=True)
class ScenarioRequest:
    """The scenario and run options every command shares (None: not given).

    Attributes:
        preset: a preset's name (cfc_torch.presets.PRESETS); exclusive with a config's [scenario].
        config: a TOML file (tuning.config): a scenario and/or settings.
        horizon, dt: overrides of the scenario's t_final and dt, in seconds.
        seed: the run seed.
        allow_infeasible: run on a scenario whose bounds reach <= 0 (never verified there).
        threads: torch intra-op threads (VerificationSettings.threads).
        compile: simulate's fused path (None: on).
    """

    preset: str | None = None
    config: Path | None = None
    horizon: float | None = None
    dt: float | None = None
    seed: int | None = None
    allow_infeasible: bool = False
    threads: int | None = None
    compile: bool | None = None


@dataclass(frozen=True, kw_only=True)
class TuneRequest(ScenarioRequest):
    """The options of `cfc-tune` that make the job (docs/cli.md lists each with its default).

    `out` is the output folder; `start` is "auto", "paper", "gentle" or a gains file; `tune`,
    `zeroth_order` are comma-separated names; `box` and `reference` are lists of "NAME=LO,HI"
    and "NAME=FILE"; `risk` True/False turns the risk constraint on/off over the config's.
    The other fields are TunerSettings' and VerificationSettings' values under their option names.
    """

    out: Path
    tune: str | None = None
    start: str = "auto"
    variant: str | None = None
    reference: list[str] | None = None
    c_min: float | None = None
    box: list[str] | None = None
    kb_edge: float | None = None
    iterations: int | None = None
    paths: int | None = None
    tune_horizon: float | None = None
    lr: float | None = None
    optimizer: str | None = None
    adam_eps: float | None = None
    lr_schedule: str | None = None
    noise: str | None = None
    dtype: str | None = None
    grad_clip: float | None = None
    grad_checkpoint: int | None = None
    check_every: int | None = None
    check_paths: int | None = None
    check_tail_level: float | None = None
    claim_power: float | None = None
    frontier_checks: int | None = None
    patience: int | None = None
    zeroth_order: str | None = None
    fd_step: float | None = None
    random_search: int | None = None
    risk: bool | None = None
    verify_paths: int | None = None
    verify_batch: int | None = None
    verify_batches_per_call: int | None = None
    level: float | None = None
    confidence: float | None = None
    bridge: bool = False


@dataclass(frozen=True, kw_only=True)
class VerifyRequest(ScenarioRequest):
    """The options of `cfc-verify` that make its inputs: the gains file and VerificationSettings'
    values under their option names; `compare_paper` adds the scenario's paper gains."""

    gains: Path
    paths: int | None = None
    batch: int | None = None
    batches_per_call: int | None = None
    level: float | None = None
    confidence: float | None = None
    dtype: str | None = None
    precision: str | None = None
    bridge: bool = False
    early_stop: bool = False
    compare_paper: bool = False


# ---------------------------------------------------------------------------- shared checks
def check_int(flag: str, value: int | None, minimum: int = 1, meaning: str = "") -> None:
    """Refuse an integer option below its minimum (None: not given, accepted)."""
    if value is not None and value < minimum:
        raise ConfigError(f"{flag} {value}: give an integer >= {minimum}{meaning}")


def _check_seed(seed: Any, where: str) -> None:
    try:
        role_range(seed, "tune")
    except SeedError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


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


def resolve_scenario(request: ScenarioRequest, cfg: Config | None) -> tuple[Scenario, ScenarioInfo]:
    """(the scenario, how it was given: its preset or config) from --preset or the config's
    [scenario], with --horizon/--dt."""
    if request.preset and cfg is not None and cfg.scenario is not None:
        raise ConfigError(f"--preset {request.preset} and the [scenario] of {request.config} both give a scenario; "
                          "give one of them")
    if request.preset:
        sc, info = preset_scenario(request.preset), ScenarioInfo(preset=request.preset)
    elif cfg is not None and cfg.scenario is not None:
        sc, info = cfg.scenario, ScenarioInfo(config=str(request.config))
    else:
        raise ConfigError("no scenario: give --preset NAME (e.g. paper-example-1) or a --config with [scenario]")
    for flag, key, value in (("--horizon", "t_final", request.horizon), ("--dt", "dt", request.dt)):
        if value is not None:
            try:
                sc = dataclasses.replace(sc, **{key: value})
            except cfc_torch.CFCError as exc:
                raise ConfigError(f"{flag} {value:g}: {exc}") from exc
    steps = sc.t_final / sc.dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ConfigError(f"--horizon {sc.t_final:g} is not a whole number of steps --dt {sc.dt:g}")
    return sc, info


def feasible_scenario(scenario: Scenario, allowed: bool) -> tuple[Scenario, list[str]]:
    """(the scenario to run, why its bounds are infeasible) on its horizon.

    A bound kc_i(t) or kb_i(t) that reaches <= 0 is refused (InfeasibleScenarioError, naming
    --allow-infeasible) unless allowed. Allowed, the scenario comes back set to simulate there
    (Scenario.allow_infeasible), and the reasons keep every verification on it from passing.
    """
    reasons = check_feasible(scenario, scenario.t_final, allowed)
    if reasons and not scenario.allow_infeasible:
        scenario = dataclasses.replace(scenario, allow_infeasible=True)
    return scenario, reasons


# ---------------------------------------------------------------------------- gains files
@dataclass(frozen=True, kw_only=True)
class GainsFile:
    """A gains file as read (`load_gains_file`): its gains, and what its JSON object records of them.

    The recorded entries are kept as the file writes them and checked where a command uses them
    (`variant`, `run_seed`, `tune_seeds`), so that a command that does not use an entry does not
    refuse the file for it.

    Attributes:
        path: the file (the errors name it).
        gains: one set of gains for n channels (or scalars); a written-out default ζ_m (cfc-tune
            files) reads as tied to ζ.
        records_controller: whether its gains record a controller structure: a "controller" entry in
            its "gains" object, or in the file's object itself for a bare gains object.
        controller: that entry as written ({"variant": NAME, ...settings}, a name, or None for the
            paper's structure); None where none is recorded.
        seed: "seeds"."seed" as written (cfc-tune: the run seed, an int >= 0); None: not recorded.
        tune: "seeds"."tune" as written (cfc-tune: [lo, hi], the tuning noise seeds lo <= s < hi);
            None: not recorded.
        scenario_name: "scenario"."name" as written (cfc-tune: the name of the scenario it was made
            for); None: not recorded.
    """

    path: Path
    gains: Gains
    records_controller: bool = False
    controller: object = None
    seed: object = None
    tune: object = None
    scenario_name: object = None

    @classmethod
    def of(cls, path: Path, gains: Gains, data: object) -> GainsFile:
        """The file at `path` with these gains, its entries taken from `data`, the file's parsed
        JSON (entries of the wrong JSON type count as not recorded)."""
        meta = data if isinstance(data, dict) else {}
        entry = meta.get("gains") if isinstance(meta.get("gains"), dict) else meta
        seeds = meta.get("seeds") if isinstance(meta.get("seeds"), dict) else {}
        scenario = meta.get("scenario") if isinstance(meta.get("scenario"), dict) else {}
        return cls(path=path, gains=gains, records_controller="controller" in entry,
                   controller=entry.get("controller"), seed=seeds.get("seed"), tune=seeds.get("tune"),
                   scenario_name=scenario.get("name"))

    def variant(self) -> ControllerVariant | None:
        """The recorded controller structure (None: the paper's); ConfigError naming the file if
        the entry names none. Only for a file that `records_controller`."""
        try:
            return cfc_torch.variant_from_dict(self.controller)
        except cfc_torch.CFCError as exc:
            raise ConfigError(f"{self.path}: gains.controller: {exc}") from exc

    def run_seed(self) -> int | None:
        """The run seed of a cfc-tune gains file (its seeds.seed), None for other files;
        ConfigError naming the file if it is no int >= 0."""
        seed = self.seed
        if seed is None:
            return None
        if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
            raise ConfigError(f"{self.path}: seeds.seed = {seed!r}; expected the run seed cfc-tune writes (an int >= 0)")
        return seed

    def tune_seeds(self) -> tuple[int, int] | None:
        """(lo, hi): the noise seeds lo <= s < hi the gains were tuned on (seeds.tune), None where
        the file records none; ConfigError naming the file if it is no [lo, hi] of ints."""
        tuned = self.tune
        if tuned is None:
            return None
        if not (isinstance(tuned, list) and len(tuned) == 2 and all(isinstance(v, int) for v in tuned)):
            raise ConfigError(f"{self.path}: seeds.tune = {tuned!r}; expected [lo, hi] as cfc-tune writes it (or no "
                              "seeds)")
        return tuned[0], tuned[1]


def load_gains_file(path: Path, n: int) -> GainsFile:
    """One set of gains for n channels from a JSON file (a cfc-tune gains.json or {c, a, ...}),
    with what the file records of them (GainsFile: controller structure, seeds, scenario)."""
    text = read_text(path, "the gains file", "a gains JSON file")
    try:
        gains = Gains.from_json(text)
        population = gains.population
        gains.broadcast(n, dtype=torch.float64, device="cpu")  # n channels (or scalars)
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    if population is not None:
        raise ConfigError(f"{path} holds {population} candidates (lists of lists); give one set of gains")
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    # A written-out default ζ_m (cfc-tune files) goes back to "tied to ζ".
    if gains.zeta_m is not None:
        dflt = cfc_torch.gains.default_zeta_m(gains.zeta)
        if bool(torch.allclose(gains.zeta_m.to(torch.float64), dflt.to(torch.float64), rtol=1e-12, atol=0)):
            gains = dataclasses.replace(gains, zeta_m=None)
    return GainsFile.of(path, gains, data)


def with_file_structure(file: GainsFile, scenario: Scenario) -> Scenario:
    """The scenario with the controller structure a gains file records ("controller" in its gains).

    A file that records none keeps the scenario's structure, so that files of the paper's
    structure read as they always have.
    """
    if not file.records_controller:
        return scenario
    variant = file.variant()
    return scenario if variant == scenario.options.variant else scenario.with_controller(variant=variant)


def gains_bound_reasons(gains: Gains, t_final: float) -> list[str]:
    """Where the gains' own barrier bounds (Gains.kb) reach <= 0 on [0, t_final] (empty: nowhere, or no kb)."""
    if gains.kb is None:
        return []
    mins = gains.kb.minimum(t_final).reshape(-1).tolist()
    return [f"the gains' kb_{i + 1}(t) reaches {v:.3g} <= 0 on [0, {t_final:g}] s" for i, v in enumerate(mins)
            if v <= 0]


def check_gains_bounds(source: str | Path, gains: Gains, t_final: float) -> None:
    """Refuse gains whose own barrier bounds reach <= 0 on [0, t_final] (ConfigError naming the source).

    Verification counts a path's violations against these bounds, so --allow-infeasible (which
    runs a scenario whose bounds reach <= 0, never verified there) does not cover them.
    """
    reasons = gains_bound_reasons(gains, t_final)
    if reasons:
        raise ConfigError(f"{source}: " + "; ".join(reasons) + ": the barrier is undefined there; give the file's "
                          "kb bounds > 0 over the horizon (its offset above the sum of its |amplitude|), or drop kb "
                          "to use the scenario's bounds")


def reference_designs(specs: list[str], scenario: Scenario) -> dict[str, cfc_torch.Design]:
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
        file = load_gains_file(path, scenario.n)
        check_gains_bounds(path, file.gains, scenario.t_final)
        variant = with_file_structure(file, scenario.with_controller(variant=None)).options.variant
        out[name.strip()] = cfc_torch.Design(gains=file.gains, variant=variant)
    return out


# ---------------------------------------------------------------------------- cfc-tune
#: TunerSettings' fields set by an option, and the option's name (an error names it as typed).
_TUNER_FLAGS = {"iterations": "--iterations", "paths": "--paths", "horizon": "--tune-horizon", "dt": "--dt",
                "lr": "--lr", "adam_eps": "--adam-eps", "grad_clip": "--grad-clip",
                "grad_checkpoint": "--grad-checkpoint", "check_every": "--check-every", "check_paths": "--check-paths",
                "check_tail_level": "--check-tail-level", "seed": "--seed", "fd_step": "--fd-step",
                "zeroth_order": "--zeroth-order", "frontier_checks": "--frontier-checks",
                "claim_power": "--claim-power"}
_VERIFY_FLAGS = {"paths": "--verify-paths", "batch": "--verify-batch",
                 "batches_per_call": "--verify-batches-per-call", "level": "--level",
                 "confidence": "--confidence", "seed": "--seed"}

#: Batches per simulate call where a command verifies (VerificationSettings.batches_per_call;
#: execution only): measured on 12,000 held-out paths of example 1, screened, one thread,
#: 62.5 s against 73.8 s with one call per batch (the step's fixed cost per step is shared over
#: more paths; docs/performance.md).
COMMAND_BATCHES_PER_CALL = 4


def _batches_per_call(flag: int | None, cfgv: dict[str, Any]) -> int | None:
    """The option's value, else the config's (None here: _settings reads it), else the commands' default."""
    if flag is not None or "batches_per_call" in cfgv:
        return flag
    return COMMAND_BATCHES_PER_CALL


def _tuner_settings(r: TuneRequest, cfgt: dict[str, Any], seed: int, compile_: bool,
                    tune_horizon: float | None) -> TunerSettings:
    check_int("--patience", r.patience, 0, " (0: never stop early)")
    flags = {
        "iterations": r.iterations, "paths": r.paths, "horizon": tune_horizon, "dt": r.dt, "lr": r.lr,
        "optimizer": r.optimizer, "adam_eps": r.adam_eps, "lr_schedule": r.lr_schedule, "noise": r.noise,
        "dtype": r.dtype, "grad_clip": r.grad_clip, "grad_checkpoint": r.grad_checkpoint,
        "check_every": r.check_every, "check_paths": r.check_paths, "seed": seed,
        "check_tail_level": r.check_tail_level or None, "allow_infeasible": True if r.allow_infeasible else None,
        "compile": compile_, "fd_step": r.fd_step, "frontier_checks": r.frontier_checks,
        "claim_power": r.claim_power or None,
        "zeroth_order": None if r.zeroth_order is None else tuple(
            n.strip() for n in r.zeroth_order.split(",") if n.strip() and n.strip() != "none"),
    }
    settings = _settings(TunerSettings, cfgt, flags, "tuner settings", _TUNER_FLAGS)
    if r.patience is not None:
        settings = dataclasses.replace(settings, patience=None if r.patience == 0 else r.patience)
    if r.check_tail_level == 0:
        settings = dataclasses.replace(settings, check_tail_level=None)
    if r.claim_power == 0:
        settings = dataclasses.replace(settings, claim_power=None)
    return settings


def _check_minibatch_steps(scenario: Scenario, settings: TunerSettings) -> None:
    horizon, dt = minibatch_horizon(scenario, settings)
    steps = horizon / dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ConfigError(f"the minibatch horizon {horizon:g} s (--tune-horizon or [tune] horizon, at most the "
                          f"scenario's) is not a whole number of steps dt = {dt:g}; pick a horizon that is")


def _structure_name(scenario: Scenario) -> str:
    variant = scenario.options.variant
    return "of the paper's structure" if variant is None else f"variant {variant.name!r}"


def _start_gains(r: TuneRequest, cfg: Config | None, scenario: Scenario) -> tuple[Gains, Scenario]:
    """(start gains, the scenario in their controller structure: a --start file's own, if it records one)."""
    if r.start not in START_MODES:
        path = Path(r.start)
        file = load_gains_file(path, scenario.n)
        file_sc = with_file_structure(file, scenario)
        if file_sc.options.variant != scenario.options.variant and scenario.options.variant is not None:
            raise ConfigError(f"--start {r.start}: the file's gains are for the controller "
                              f"{_structure_name(file_sc)}, the config selects {_structure_name(scenario)}; start "
                              "from gains of the selected structure, or drop [scenario.options] variant")
        check_gains_bounds(path, file.gains, scenario.t_final)
        return file.gains, file_sc
    if cfg is not None and cfg.start is not None:
        try:
            cfg.start.broadcast(scenario.n, dtype=torch.float64, device="cpu")
        except cfc_torch.CFCError as exc:
            raise ConfigError(f"{r.config}: [start]: {exc}") from exc
        check_gains_bounds(f"{r.config}: [start]", cfg.start, scenario.t_final)
        return cfg.start, scenario
    if scenario.paper_gains is not None:
        return scenario.paper_gains, scenario
    raise ConfigError("no start gains: the scenario has no paper gains; give [start] in the config or --start FILE")


def _checked_start(start: Gains, scenario: Scenario) -> Gains:
    """The start gains, with the variant's parameters checked against the scenario's n channels."""
    try:
        start.broadcast_variant(scenario.options.variant.param_rows(scenario.n), scenario.n, dtype=torch.float64,
                                device="cpu")
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"start gains: {exc}") from exc
    return start


def _kb_limit(r: TuneRequest, cfg: Config | None, scenario: Scenario) -> tuple[float, ...]:
    """The largest kb_i(t) the tuner admits per channel, from --kb-edge (or the config's, or the default)."""
    if r.kb_edge is None:
        edge = cfg.kb_edge if cfg is not None and cfg.kb_edge is not None else KB_EDGE_FRACTION
        return barrier_limits(scenario.n, scenario.dt, edge)
    try:
        return barrier_limits(scenario.n, scenario.dt, r.kb_edge)
    except ParamError as exc:
        raise ConfigError(f"--kb-edge {r.kb_edge:g}: {exc}") from exc


def tune_job(r: TuneRequest, command: list[str]) -> TuneJob:
    """The job a cfc-tune request describes, every value checked (ConfigError, ParamError, CFCError ...).

    `command` is the command line recorded in gains.json. The scenario comes back feasible or,
    with allow_infeasible, set to simulate where its bounds reach <= 0 (`feasible_scenario`).
    """
    check_int("--random-search", r.random_search, 0, " (0: no random search)")
    cfg = load_config(r.config) if r.config else None
    scenario, info = resolve_scenario(r, cfg)
    if r.variant is not None:
        scenario = scenario.with_controller(variant=cfc_torch.variant_from_dict(r.variant))
        info = dataclasses.replace(info, variant=r.variant)
    settings, weights, verification = _run_settings(r, cfg, scenario)
    space, candidates, scenario = _space(r, cfg, scenario)
    refs: dict[str, Gains | cfc_torch.Design] = {}
    if scenario.paper_gains is not None and scenario.options.variant is not None:  # in the paper's structure
        refs["paper"] = cfc_torch.Design(gains=scenario.paper_gains, variant=None)
    elif scenario.paper_gains is not None:
        refs["paper"] = scenario.paper_gains if space.start is not scenario.paper_gains else space.start
    refs.update(reference_designs(r.reference or [], scenario))
    rs = r.random_search if r.random_search is not None else (cfg.random_search if cfg and cfg.random_search
                                                              else 0)
    scenario, _ = feasible_scenario(scenario, settings.allow_infeasible)
    return TuneJob(scenario=scenario, space=space, settings=settings, weights=weights, verification=verification,
                   out=r.out, references=refs, random_search=rs, start_candidates=candidates,
                   command=list(command), scenario_info=info)


def _run_settings(r: TuneRequest, cfg: Config | None,
                  scenario: Scenario) -> tuple[TunerSettings, CostWeights, VerificationSettings]:
    """The tuner's, the cost's and the verification's settings: defaults < the config's < the options."""
    cfgt = dict(cfg.tuner) if cfg else {}
    seed = r.seed if r.seed is not None else cfgt.pop("seed", 0)
    cfgt.pop("seed", None)
    _check_seed(seed, "--seed" if r.seed is not None else "[tune].seed")
    tune_horizon = r.tune_horizon
    if "horizon" in cfgt and tune_horizon is None:
        tune_horizon = cfgt.pop("horizon")
    # The CLI compiles by default (the library's settings do not); a config's [tune] compile counts too.
    compile_ = r.compile if r.compile is not None else bool(cfgt.pop("compile", True))
    cfgv = dict(cfg.verify) if cfg else {}
    cfgv.pop("compile", None)
    if cfgv.get("seed", seed) != seed:
        raise ConfigError(f"{r.config}: [verify].seed = {cfgv['seed']} differs from the run seed {seed}; cfc-tune "
                          "derives the noise of every role from one seed ([tune].seed or --seed): drop [verify].seed")
    if r.risk is not None:
        cfgt["risk"] = (cfgt.get("risk") or RiskConstraint()) if r.risk else None
    settings = _tuner_settings(r, cfgt, seed, compile_, tune_horizon)
    _check_minibatch_steps(scenario, settings)
    weights = _settings(CostWeights, cfg.cost if cfg else {}, {}, "[cost]")
    vflags = {"paths": r.verify_paths, "batch": r.verify_batch,
              "batches_per_call": _batches_per_call(r.verify_batches_per_call, cfgv), "level": r.level,
              "confidence": r.confidence, "seed": seed, "brownian_bridge": True if r.bridge else None,
              "allow_infeasible": True if r.allow_infeasible else None, "compile": compile_,
              "threads": r.threads}
    verification = _settings(VerificationSettings, cfgv, vflags, "verification settings", _VERIFY_FLAGS)
    verification = dataclasses.replace(verification, t_final=scenario.t_final, dt=scenario.dt)
    if settings.allow_infeasible != verification.allow_infeasible:
        raise ConfigError("allow_infeasible differs between [tune] and [verify]; use --allow-infeasible")
    return settings, weights, verification


def _space(r: TuneRequest, cfg: Config | None, scenario: Scenario) -> tuple[GainSpace, dict[str, Gains], Scenario]:
    """(the design space, the start candidates, the scenario in the start's controller structure)."""
    mode = r.start if r.start in START_MODES else "file"
    start, scenario = _start_gains(r, cfg, scenario)
    try:
        tune_names = parse_tune(r.tune if r.tune is not None else (cfg.tune if cfg and cfg.tune else None))
    except ParamError as exc:
        raise ConfigError(f"--tune {r.tune}: {exc}" if r.tune is not None else str(exc)) from exc
    c_min = r.c_min if r.c_min is not None else (cfg.c_min if cfg and cfg.c_min is not None else 1.5)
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
    box = {**(cfg.box if cfg else {}), **parse_box(r.box or [])}
    space = GainSpace(start=start, n=scenario.n, tune=tune_names, c_min=c_min, box=box,
                      kb_base=barrier_base(scenario, start), kb_limit=_kb_limit(r, cfg, scenario),
                      kb_horizon=scenario.t_final)
    return space, candidates, scenario


# ---------------------------------------------------------------------------- cfc-verify
@dataclass(frozen=True)
class VerifyInputs:
    """What a cfc-verify request resolves to.

    Attributes:
        scenario: in the gains file's controller structure, feasible or set to simulate anyway
            (`feasible_scenario`).
        gains: the file's gains.
        file: the gains file as read.
        settings: the verification's settings (its horizon and step the scenario's).
        whose: a sentence saying whose noise the verification runs on.
    """

    scenario: Scenario
    gains: Gains
    file: GainsFile
    settings: VerificationSettings
    whose: str


def _check_not_tuned_on(file: GainsFile, vs: VerificationSettings) -> None:
    """Honesty check: the verification seeds must not be among those the gains were tuned on."""
    tuned = file.tune_seeds()
    if tuned is None:
        return
    lo, hi = tuned
    clash = [s for s in vs.seeds() if lo <= s < hi]
    if clash:
        raise ConfigError(f"verification seeds {clash[:3]} were used for tuning these gains; use another --seed")


def _scenario_from_file(r: VerifyRequest) -> VerifyRequest:
    """Without --preset and --config: the preset or config a cfc-tune gains file records (and its horizon)."""
    if r.preset or r.config:
        return r
    path = r.gains
    try:
        info = json.loads(path.read_text(encoding="utf-8")).get("scenario")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        info = None
    if not isinstance(info, dict) or not (info.get("preset") or info.get("config")):
        raise ConfigError(f"{path} records no scenario (it is not a cfc-tune gains.json); give --preset NAME or "
                          "--config FILE")
    if info.get("preset"):
        r = dataclasses.replace(r, preset=info["preset"])
    else:
        r = dataclasses.replace(r, config=Path(info["config"]))
        if not r.config.is_file():
            raise ConfigError(f"{path} was made with --config {r.config}, which does not exist here; give "
                              "--config FILE (or --preset NAME)")
    for attr, key in (("horizon", "t_final"), ("dt", "dt")):
        if getattr(r, attr) is None and isinstance(info.get(key), (int, float)):
            r = dataclasses.replace(r, **{attr: float(info[key])})
    return r


def _verify_seed(r: VerifyRequest, cfgv: dict[str, Any], run_seed: int | None) -> tuple[int, str]:
    """(the run seed of the verification noise, a sentence saying whose noise it is)."""
    if r.seed is not None or "seed" in cfgv:
        seed = r.seed if r.seed is not None else cfgv["seed"]
        _check_seed(seed, "--seed" if r.seed is not None else "[verify].seed")
        whose = ("the tuner's own held-out noise (its final verification)" if seed == run_seed else
                 "held-out noise the tuner never used" if run_seed is not None else "held-out noise")
        return seed, whose
    if run_seed is None:
        return 0, "held-out noise of run seed 0"
    return run_seed + 1, (f"held-out noise the tuner never used (its run seed is {run_seed}; --seed {run_seed} "
                          "repeats its own verification)")


def verify_inputs(r: VerifyRequest, note: Callable[[str], None] | None = None) -> VerifyInputs:
    """The inputs a cfc-verify request describes, every value checked (ConfigError, CFCError ...).

    `note` receives the remarks that are no error (gains made for another scenario than the one
    verified on), as they arise.
    """
    r = _scenario_from_file(r)
    cfg = load_config(r.config) if r.config else None
    scenario, _ = resolve_scenario(r, cfg)
    file = load_gains_file(r.gains, scenario.n)
    scenario = with_file_structure(file, scenario)
    cfgv = dict(cfg.verify) if cfg else {}
    seed, whose = _verify_seed(r, cfgv, file.run_seed())
    cfgv.pop("seed", None)
    flags = {"paths": r.paths, "batch": r.batch, "batches_per_call": _batches_per_call(r.batches_per_call, cfgv),
             "level": r.level, "confidence": r.confidence, "dtype": r.dtype, "precision": r.precision, "seed": seed,
             "brownian_bridge": True if r.bridge else None, "early_stop": True if r.early_stop else None,
             "allow_infeasible": True if r.allow_infeasible else None,
             "compile": True if r.compile is None else r.compile, "threads": r.threads}
    vs = _settings(VerificationSettings, cfgv, flags, "verification settings",
                   {"paths": "--paths", "batch": "--batch", "batches_per_call": "--batches-per-call",
                    "level": "--level", "confidence": "--confidence"})
    vs = dataclasses.replace(vs, t_final=scenario.t_final, dt=scenario.dt)
    _check_not_tuned_on(file, vs)
    file_scenario = file.scenario_name
    if file_scenario and file_scenario != scenario.name and note is not None:
        note(f"note: {r.gains} was made for scenario {file_scenario!r}; verifying on {scenario.name!r}")
    scenario, _ = feasible_scenario(scenario, vs.allow_infeasible)
    check_gains_bounds(r.gains, file.gains, scenario.t_final)
    if r.compare_paper and scenario.paper_gains is None:
        raise ConfigError(f"--compare-paper: scenario {scenario.name!r} has no paper gains")
    return VerifyInputs(scenario=scenario, gains=file.gains, file=file, settings=vs, whose=whose)
