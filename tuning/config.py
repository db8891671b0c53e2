"""TOML configuration: a scenario (a preset or your own plant) and the tuner's settings.

Read with `load_config(path)`. Every section is optional; unknown keys are errors (typos
would otherwise be silently ignored), and so are values of the wrong type (a string where a
number belongs, a number where true/false belongs). Every value is checked when the file is
read, before anything runs; errors name the file, the key, the value and a fix.

    [scenario]                     # either a preset ...
    preset = "paper-example-2"
    preset_options = { kc3_offset = 4.5 }   # keyword arguments of the preset function
    t_final = 30.0                 # optional overrides: t_final, dt, name, allow_infeasible,
    filter = "first-order"         # the command filter (as below) and [scenario.options]: a design
    filter_tau = 0.02              # variant of the preset (compensation = false also sets r(0) = 0)
    [scenario.options]
    compensation = false

    [scenario]                     # ... or a custom scenario
    name = "my-plant"
    t_final = 20.0
    dt = 1e-3
    filter = "levant"              # "levant" (eq. 13, default), "implicit" or "first-order"
    filter_tau = 0.02              # first-order filter only
    allow_infeasible = false
    [scenario.plant]
    drift = "my_package.plants:drift"        # "module:function", or "file.py:function"
    diffusion = "my_package.plants:diffusion"  # (a .py path is relative to this file)
    n = 2
    r = 1
    [scenario.reference]           # x_d(t) = offset + Σ_k amplitude_k sin(omega_k t + phase_k)
    offset = 0.0
    amplitude = [0.5]
    omega = [1.0]
    [scenario.kc]                  # per channel i: kc_i(t) = offset_i + Σ_k amplitude_ik sin(omega_ik t + phase_ik)
    offset = [2.0, 3.0]            # n values
    amplitude = [0.2, 0.5]         # n values (one sine each) or n lists (several sines each)
    omega = [1.0, 1.0]
    [scenario.kb]                  # the same form; the barrier bounds on ξ_i
    [scenario.dead_zone]           # eq. (2)
    c_r = 0.4
    c_l = -0.5
    m_r = 1.0
    m_l = 1.0
    [scenario.initial]             # x, theta, r (n values); w, zeta2 (n-1 values, default 0)
    x = [0.0, 0.0]
    theta = [0.1, 0.1]
    r = [0.0, 0.0]
    [scenario.options]             # kb_rate_sign (+1 derived, -1 printed), m_hat, compensation (true:
                                   # the r_i of (26), (40), (54); false: r ≡ 0, initial r must be 0)
    m_hat = 1.0
    variant = "integral-action"    # a controller variant (cfc_torch.variants): "paper" (default),
                                   # "integral-action", "weight-vector", "disturbance-observer", or
                                   # a table { name = "integral-action", limit = 5.0 } with its settings

    [start]                        # start gains (default: the scenario's paper gains)
    c = [3.0, 3.0]
    a = 2.0                        # a scalar is used for every channel
    gamma = 1.0
    sigma = 0.1
    zeta = 20.0
    k_I = 2.0                      # a variant's parameters (k_I, Gamma, ell); default: its start values

    [tune]                         # tuner settings (TunerSettings names) and:
    gains = ["c", "zeta", "kb"]    # which gains are tuned (default: c, a, gamma, sigma, zeta);
                                   # "kb": one scale per channel on the barrier bounds kb_i(t)
    c_min = 1.5
    kb_edge = 0.75                 # tuned kb_i keep dt·kb_i⁴/4 <= kb_edge · 2 (channels 2..n, SPEC §9)
    iterations = 40
    paths = 128
    horizon = 5.0
    patience = 0                   # 0: never stop early (as --patience 0); check_tail_level = 0: no tail rule

    [box]                          # search box of gain - floor, per gain: [lo, hi]
    gamma = [1e-2, 1e6]

    [risk]                         # safety as a constraint (RiskConstraint names); absent: margin penalty
    beta = 0.9
    target = 0.85

    [cost]                         # CostWeights names
    [verify]                       # VerificationSettings names (paths, batch, level, confidence, ...);
                                   # the horizon and step are the scenario's (t_final, dt not allowed here)
    [baseline]
    random_search = 100            # candidates of the random-search baseline (0: none)
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import inspect
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, as the tomli package (a dependency there)
    import tomli as tomllib

import cfc_torch
from cfc_torch import (
    ControllerOptions,
    DeadZone,
    FirstOrderFilter,
    Gains,
    ImplicitLevantFilter,
    InitialState,
    LevantFilter,
    Plant,
    Scenario,
    SumOfSines,
)
from cfc_torch.filters import CommandFilter

from .cost import CostWeights
from .params import GAIN_NAMES, ParamError, parse_tune
from .seeds import SeedError, role_range
from .settings import RiskConstraint, TunerSettings
from .verify import VerificationSettings

__all__ = ["Config", "ConfigError", "import_callable", "load_config", "parse_config", "preset_scenario", "read_text"]


class ConfigError(ValueError):
    """A bad configuration value; the message names the file, the key, the value and the fix."""


@dataclass
class Config:
    """A parsed configuration file.

    Attributes:
        scenario: the scenario, or None if the file has no [scenario] (the CLI's --preset gives it).
        start: start gains, or None (the scenario's paper gains).
        tune: names of the tuned gains, or None (the default).
        c_min: floor of c, or None (1.5).
        kb_edge: fraction of the sampled-loop edge that tuned kb may reach, or None (0.75).
        tuner, cost, verify: keyword overrides for TunerSettings, CostWeights, VerificationSettings.
        box: search-box overrides.
        random_search: candidates of the baseline, or None.
        path: the file.
    """

    scenario: Scenario | None = None
    start: Gains | None = None
    tune: list[str] | None = None
    c_min: float | None = None
    kb_edge: float | None = None
    tuner: dict[str, Any] = field(default_factory=dict)
    cost: dict[str, Any] = field(default_factory=dict)
    verify: dict[str, Any] = field(default_factory=dict)
    box: dict[str, Any] = field(default_factory=dict)
    random_search: int | None = None
    path: str | None = None


def _err(where: str, key: str, value: Any, fix: str) -> ConfigError:
    return ConfigError(f"{where}: {key} = {value!r}: {fix}")


def _table(where: str, value: Any, section: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _err(where, f"[{section}]", value, f"give a table ([{section}] with keys, or {{ key = value }})")
    return value


def _check_keys(where: str, table: Any, section: str, allowed: set[str]) -> dict[str, Any]:
    table = _table(where, table, section)
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: [{section}] has unknown key(s) {unknown}; allowed: {', '.join(sorted(allowed))}")
    return table


def _number(where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _err(where, key, value, "give a finite number")
    return float(value)


def _int(where: str, key: str, value: Any, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or (minimum is not None and value < minimum):
        raise _err(where, key, value, "give an integer" + (f" >= {minimum}" if minimum is not None else ""))
    return value


def _bool(where: str, key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise _err(where, key, value, "give true or false")
    return value


def _str(where: str, key: str, value: Any) -> str:
    if not isinstance(value, str):
        raise _err(where, key, value, "give a string (in quotes)")
    return value


def _typed(where: str, key: str, value: Any, annotation: str) -> Any:
    """A settings value against its dataclass field's annotation (int, float, bool, str, tuple[str, ...])."""
    kind = annotation.split("|")[0].strip()
    if kind == "int":
        return _int(where, key, value)
    if kind == "float":
        return _number(where, key, value)
    if kind == "bool":
        return _bool(where, key, value)
    if kind == "str":
        return _str(where, key, value)
    if kind.startswith("tuple[str"):
        items = [value] if isinstance(value, str) else value
        if not (isinstance(items, list) and all(isinstance(v, str) for v in items)):
            raise _err(where, key, value, 'give a list of strings, e.g. ["zeta", "zeta_m"] (or [] for none)')
        return tuple(items)
    return value


def import_callable(spec: str, *, base: Path | None = None, where: str = "config", key: str = "callable"):
    """'package.module:function', 'package.module.function' or 'file.py:function' -> the callable.

    A .py path is taken relative to `base` (the config file's folder) unless absolute.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise _err(where, key, spec, "give a dotted path 'package.module:function' or 'file.py:function'")
    if ":" in spec:
        mod_name, attr = spec.rsplit(":", 1)
    elif "." in spec:
        mod_name, attr = spec.rsplit(".", 1)
    else:
        raise _err(where, key, spec, "give 'package.module:function' (a module and a function name)")
    try:
        if mod_name.endswith(".py"):
            file = Path(mod_name)
            if not file.is_absolute() and base is not None:
                file = base / file
            if not file.is_file():
                raise _err(where, key, spec, f"the file {file} does not exist; give a path relative to the config file")
            # a name fixed by the file's path (str hash() differs between processes): the same in a resumed run
            digest = hashlib.sha256(str(file.resolve()).encode("utf-8")).hexdigest()[:16]
            name = f"_cfc_config_{file.stem}_{digest}"
            module = sys.modules.get(name)
            if module is None:
                loader_spec = importlib.util.spec_from_file_location(name, file)
                module = importlib.util.module_from_spec(loader_spec)
                sys.modules[name] = module
                loader_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except ConfigError:
        raise
    except (Exception, SystemExit) as exc:  # a user module: report what failed (sys.exit at import included)
        raise _err(where, key, spec, f"importing {mod_name!r} failed ({type(exc).__name__}: {exc}); check the module "
                   "path (is the package installed or on PYTHONPATH?)") from exc
    fn = getattr(module, attr, None)
    if fn is None or not callable(fn):
        raise _err(where, key, spec, f"module {mod_name!r} has no callable {attr!r}")
    return fn


def _floats(where: str, key: str, value: Any, *, n: int | None = None, allow_nested: bool = False) -> Any:
    """A number, a list of numbers, or (allow_nested) a list of lists -> floats, checked."""
    def num(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _err(where, key, value, "give finite numbers")
        return float(v)

    if isinstance(value, (int, float)) and not isinstance(value, bool):
        out: Any = [num(value)] * (n or 1)
    elif isinstance(value, list):
        if allow_nested and value and all(isinstance(v, list) for v in value):
            out = [[num(x) for x in v] for v in value]
            if len({len(v) for v in out}) != 1:
                raise _err(where, key, value, "give lists of equal length (K sine terms per channel)")
        else:
            out = [num(v) for v in value]
    else:
        raise _err(where, key, value, "give a number or a list of numbers")
    if n is not None and len(out) != n:
        raise _err(where, key, value, f"give {n} values (one per channel), or one number for all")
    return out


def _sines(where: str, section: str, table: Any, n: int) -> SumOfSines:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{section}] must be a table with offset, amplitude, omega (and phase)")
    _check_keys(where, table, section, {"offset", "amplitude", "omega", "phase"})
    if "offset" not in table:
        raise ConfigError(f"{where}: [{section}] needs offset (and amplitude, omega for time-varying signals)")
    off = _floats(where, f"[{section}].offset", table["offset"], n=n)
    terms = {}
    for key in ("amplitude", "omega", "phase"):
        raw = table.get(key, 0.0)
        vals = _floats(where, f"[{section}].{key}", raw, n=n if not isinstance(raw, list) else None, allow_nested=True)
        if vals and isinstance(vals[0], list):
            if len(vals) != n:
                raise _err(where, f"[{section}].{key}", raw, f"give {n} lists (one per channel)")
        else:
            if n == 1 and len(vals) != 1:
                vals = [vals]  # the reference: one channel, several sine terms
            elif len(vals) != n:
                raise _err(where, f"[{section}].{key}", raw, f"give {n} values (one per channel)")
            else:
                vals = [[v] for v in vals]
        terms[key] = vals
    ks = {len(v[0]) for v in terms.values()}
    if len(ks) != 1:
        # broadcast a single-term phase (default 0) to K terms
        k = max(ks)
        for key, vals in terms.items():
            if len(vals[0]) == 1 and k > 1:
                terms[key] = [v * k for v in vals]
        if len({len(v[0]) for v in terms.values()}) != 1:
            raise ConfigError(f"{where}: [{section}] amplitude, omega and phase disagree on the number of sine terms")
    try:
        return SumOfSines(offset=off, amplitude=terms["amplitude"], omega=terms["omega"], phase=terms["phase"])
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{where}: [{section}]: {exc}") from exc


def preset_scenario(name: str, options: dict[str, Any] | None = None, *, where: str = "--preset",
                    key: str = "preset") -> Scenario:
    """A preset by CLI name (cfc_torch.presets.PRESETS), with keyword options."""
    presets = cfc_torch.presets.PRESETS
    if not isinstance(name, str) or name not in presets:
        raise _err(where, key, name, f"choose one of {', '.join(sorted(presets))}")
    fn = presets[name]
    options = dict(options or {})
    params = inspect.signature(fn).parameters
    bad = sorted(set(options) - set(params))
    if bad:
        raise _err(where, "preset_options", options,
                   f"{name} takes {', '.join(params) or 'no options'}; unknown {bad}")
    for opt, value in options.items():
        _number(where, f"preset_options.{opt}", value)  # the presets' options are numbers
    try:
        return fn(**options)
    except (TypeError, ValueError) as exc:
        raise _err(where, "preset_options", options, str(exc)) from exc


_OVERRIDES = {"t_final": _number, "dt": _number, "name": _str, "allow_infeasible": _bool}


def _overrides(where: str, table: dict[str, Any]) -> dict[str, Any]:
    """[scenario] t_final, dt, name, allow_infeasible, type-checked (Scenario checks the values)."""
    return {k: check(where, f"[scenario].{k}", table[k]) for k, check in _OVERRIDES.items() if k in table}


def _plant(where: str, table: Any, base: Path, scenario_name: str) -> Plant:
    pl = _check_keys(where, table, "scenario.plant", {"drift", "diffusion", "n", "r", "name"})
    for key in ("drift", "diffusion", "n"):
        if key not in pl:
            raise ConfigError(f"{where}: [scenario.plant] needs {key}")
    n = pl["n"]
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 2):
        raise _err(where, "[scenario.plant].n", n, "give the number of states, an int >= 2")
    r = _int(where, "[scenario.plant].r", pl.get("r", 1), minimum=1)
    name = _str(where, "[scenario.plant].name", pl.get("name", scenario_name))
    drift = import_callable(pl["drift"], base=base, where=where, key="[scenario.plant].drift")
    diffusion = import_callable(pl["diffusion"], base=base, where=where, key="[scenario.plant].diffusion")
    try:
        return Plant(drift=drift, diffusion=diffusion, n=n, r=r, name=name)
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{where}: [scenario.plant]: {exc}") from exc


def _dead_zone(where: str, table: Any) -> DeadZone:
    dz = _check_keys(where, table, "scenario.dead_zone", {"c_r", "c_l", "m_r", "m_l"})
    missing = [k for k in ("c_r", "c_l", "m_r", "m_l") if k not in dz]
    if missing:
        raise ConfigError(f"{where}: [scenario.dead_zone] lacks {missing}; eq. (2) needs c_r, c_l, m_r and m_l")
    return DeadZone(**{k: _number(where, f"[scenario.dead_zone].{k}", v) for k, v in dz.items()})


def _filter(where: str, table: dict[str, Any]) -> CommandFilter:
    filt = table.get("filter", "levant")
    filters = {"levant": LevantFilter, "implicit": ImplicitLevantFilter, "first-order": FirstOrderFilter}
    if not isinstance(filt, str) or filt not in filters:
        raise _err(where, "[scenario].filter", filt, f"choose one of {', '.join(filters)}")
    if "filter_tau" in table and filt != "first-order":
        raise _err(where, "[scenario].filter_tau", table["filter_tau"], 'it applies to filter = "first-order" only; '
                   "drop it or set that filter")
    if filt == "first-order":
        return FirstOrderFilter(tau=_number(where, "[scenario].filter_tau", table.get("filter_tau", 0.02)))
    return filters[filt]()


def _variant(where: str, value: Any) -> cfc_torch.ControllerVariant | None:
    """[scenario.options].variant: a name, or an inline table { name = "...", settings... }."""
    key = "[scenario.options].variant"
    names = ", ".join(["paper", *cfc_torch.variants.VARIANTS])
    if isinstance(value, str):
        data: dict[str, Any] = {"variant": value}
    elif isinstance(value, dict) and isinstance(value.get("name"), str):
        data = {"variant": value["name"], **{k: v for k, v in value.items() if k != "name"}}
    else:
        raise _err(where, key, value, f'give a name ({names}) or a table {{ name = "integral-action", limit = 5.0 }}')
    try:
        return cfc_torch.variant_from_dict(data)
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{where}: {key}: {exc}") from exc


def _options(where: str, table: Any, base: ControllerOptions | None = None) -> ControllerOptions:
    """[scenario.options] over ``base`` (default: ControllerOptions()): kb_rate_sign, m_hat, compensation,
    variant (the controller variant, cfc_torch.variants)."""
    opts = _check_keys(where, table, "scenario.options", {"kb_rate_sign", "m_hat", "compensation", "variant"})
    kw: dict[str, Any] = {k: (_bool if k == "compensation" else _number)(where, f"[scenario.options].{k}", v)
                          for k, v in opts.items() if k != "variant"}
    if "variant" in opts:
        kw["variant"] = _variant(where, opts["variant"])
    try:
        return dataclasses.replace(base or ControllerOptions(), **kw)
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{where}: [scenario.options]: {exc}") from exc


def _custom_scenario(where: str, table: dict[str, Any], base: Path) -> Scenario:
    allowed = {"plant", "reference", "kc", "kb", "dead_zone", "initial", "options", "filter", "filter_tau",
               *_OVERRIDES}
    _check_keys(where, table, "scenario", allowed)
    for key in ("plant", "reference", "kc", "kb", "dead_zone", "initial"):
        if key not in table:
            raise ConfigError(f"{where}: [scenario] needs [scenario.{key}] (or preset = \"paper-example-1\")")
    kw = _overrides(where, table)
    plant = _plant(where, table["plant"], base, kw.get("name", "plant"))
    n = plant.n
    ini = _check_keys(where, table["initial"], "scenario.initial", {"x", "theta", "r", "w", "zeta2"})
    for key in ("x", "theta", "r"):
        if key not in ini:
            raise ConfigError(f"{where}: [scenario.initial] needs {key} ({n} values)")
    initial = InitialState(**{k: _floats(where, f"[scenario.initial].{k}", v, n=n - 1 if k in ("w", "zeta2") else n)
                              for k, v in ini.items()})
    try:
        return Scenario(
            plant=plant,
            reference=_sines(where, "scenario.reference", table["reference"], 1),
            kc=_sines(where, "scenario.kc", table["kc"], n),
            kb=_sines(where, "scenario.kb", table["kb"], n),
            dead_zone=_dead_zone(where, table["dead_zone"]),
            initial=initial,
            command_filter=_filter(where, table),
            options=_options(where, table.get("options", {})),
            **{"name": "custom", **kw},
        )
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{where}: [scenario]: {exc}") from exc


def _scenario(where: str, table: Any, base: Path) -> Scenario:
    table = _table(where, table, "scenario")
    if "preset" not in table:
        return _custom_scenario(where, table, base)
    _check_keys(where, table, "scenario", {"preset", "preset_options", "filter", "filter_tau", "options"} | set(_OVERRIDES))
    opts = table.get("preset_options", {})
    if not isinstance(opts, dict):
        raise _err(where, "[scenario].preset_options", opts, "give a table, e.g. { kc3_offset = 4.5 }")
    sc = preset_scenario(table["preset"], opts, where=where, key="[scenario].preset")
    kw = _overrides(where, table)
    try:
        if {"filter", "filter_tau", "options"} & set(table):  # a design variant of the preset
            sc = sc.with_controller(command_filter=_filter(where, table) if "filter" in table or "filter_tau" in table
                                    else None, options=_options(where, table.get("options", {}), sc.options))
        return dataclasses.replace(sc, **kw) if kw else sc
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{where}: [scenario]: {exc}") from exc


def _gains(where: str, table: Any) -> Gains:
    table = _check_keys(where, table, "start", {"c", "a", "gamma", "sigma", "zeta", "zeta_m", "k_I", "Gamma", "ell"})
    missing = [k for k in ("c", "a", "gamma", "sigma", "zeta") if k not in table]
    if missing:
        raise ConfigError(f"{where}: [start] lacks {missing}; give c, a, gamma, sigma, zeta (zeta_m optional)")
    try:
        gains = Gains.from_dict(table)
        population = gains.population
    except cfc_torch.CFCError as exc:
        raise ConfigError(f"{where}: [start]: {exc}") from exc
    if population is not None:
        raise ConfigError(f"{where}: [start] gives {population} candidates (lists of lists, or a list for zeta); "
                          "give one set of gains: a number or one list of n numbers per gain")
    return gains


# Settings that a TOML file cannot set to None (TOML has no null): 0 means None, as on the command line.
_ZERO_IS_NONE = {"patience", "check_tail_level"}
# [verify] keys the commands set from elsewhere: the horizon and step are the scenario's.
_NOT_IN_VERIFY = {"t_final": "[scenario].t_final (or --horizon)", "dt": "[scenario].dt (or --dt)"}


def _settings_table(where: str, table: Any, section: str, cls: type, extra: frozenset[str] = frozenset()
                    ) -> dict[str, Any]:
    """A settings section, type-checked key by key and validated by constructing `cls` from it."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    table = dict(_check_keys(where, table, section, set(fields) | set(extra)))
    out = {}
    for key, value in table.items():
        if key in extra:
            out[key] = value
            continue
        value = _typed(where, f"[{section}].{key}", value, str(fields[key].type))
        out[key] = None if key in _ZERO_IS_NONE and value == 0 else value
    try:
        cls(**{k: v for k, v in out.items() if k not in extra})
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: [{section}]: {exc}") from exc
    return out


def _tune_table(where: str, data: dict[str, Any], cfg: Config) -> None:
    if isinstance(data.get("tune"), dict) and "risk" in data["tune"]:
        raise ConfigError(f"{where}: [tune].risk: give the risk constraint as its own table [risk] "
                          "(RiskConstraint names: beta, target, ...)")
    tune = _settings_table(where, data.get("tune", {}), "tune", TunerSettings, frozenset({"gains", "c_min", "kb_edge"}))
    if "seed" in tune:
        try:
            role_range(tune["seed"], "tune")
        except SeedError as exc:
            raise ConfigError(f"{where}: [tune].seed: {exc}") from exc
    if "gains" in tune:
        g = tune.pop("gains")
        names = [g] if isinstance(g, str) else g
        if not (isinstance(names, list) and all(isinstance(v, str) for v in names)):
            raise _err(where, "[tune].gains", g,
                       f'give a list of gain names, e.g. ["c", "zeta"] (from {", ".join(GAIN_NAMES)})')
        try:
            parse_tune(names)
        except ParamError as exc:
            raise ConfigError(f"{where}: [tune].gains: {exc}") from exc
        cfg.tune = list(names)
    if "c_min" in tune:
        c_min = _number(where, "[tune].c_min", tune.pop("c_min"))
        if c_min < 0:
            raise _err(where, "[tune].c_min", c_min, "give a floor >= 0 (the theory asks c_i > 3/2)")
        cfg.c_min = c_min
    if "kb_edge" in tune:
        kb_edge = _number(where, "[tune].kb_edge", tune.pop("kb_edge"))
        if not 0 < kb_edge <= 1:
            raise _err(where, "[tune].kb_edge", kb_edge, "give the fraction of the sampled loop's edge dt·kb⁴/4 = 2 "
                       "that tuned bounds may reach, in (0, 1] (default 0.75)")
        cfg.kb_edge = kb_edge
    if "risk" in data:
        tune["risk"] = RiskConstraint(**_settings_table(where, data["risk"], "risk", RiskConstraint))
    cfg.tuner = tune


def _box(where: str, box: Any) -> dict[str, Any]:
    box = _table(where, box, "box")
    for name, lohi in box.items():
        if name not in GAIN_NAMES:
            raise _err(where, f"[box].{name}", lohi, f"unknown gain; choose from {', '.join(GAIN_NAMES)}")
        ok = (isinstance(lohi, list) and len(lohi) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in lohi)
              and 0 < lohi[0] < lohi[1] < math.inf)
        if not ok:
            raise _err(where, f"[box].{name}", lohi, "give [lo, hi] with 0 < lo < hi (bounds on gain - floor)")
    return dict(box)


def parse_config(data: dict[str, Any], *, where: str = "config", base: Path | None = None) -> Config:
    """A parsed TOML document -> Config (see the module docstring for the keys).

    Every value is checked here, before anything runs: a bad one raises ConfigError naming
    the file, the key, the value and the fix.
    """
    base = Path(".") if base is None else base
    data = _check_keys(where, data, "top level", {"scenario", "start", "tune", "risk", "box", "cost", "verify",
                                                  "baseline"})
    cfg = Config(path=where)
    if "scenario" in data:
        cfg.scenario = _scenario(where, data["scenario"], base)
    if "start" in data:
        cfg.start = _gains(where, data["start"])
    _tune_table(where, data, cfg)
    cfg.cost = _settings_table(where, data.get("cost", {}), "cost", CostWeights)
    cfg.verify = _settings_table(where, data.get("verify", {}), "verify", VerificationSettings)
    for key, instead in _NOT_IN_VERIFY.items():
        if key in cfg.verify:
            raise _err(where, f"[verify].{key}", cfg.verify[key], f"verification runs on the scenario's horizon and "
                       f"step; set {instead}")
    cfg.box = _box(where, data.get("box", {}))
    baseline = _check_keys(where, data.get("baseline", {}), "baseline", {"random_search"})
    if "random_search" in baseline:
        rs = baseline["random_search"]
        if not (isinstance(rs, int) and not isinstance(rs, bool) and rs >= 0):
            raise _err(where, "[baseline].random_search", rs, "give the number of candidates, an int >= 0")
        cfg.random_search = rs
    return cfg


def read_text(path: Path, what: str, kind: str, *, unreadable_fix: str = "") -> str:
    """The UTF-8 text of `path`, or a ConfigError naming the file, `what` it is and the `kind` of
    file to give (e.g. "the config file", "a TOML file")."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read {what} ({exc.strerror}){unreadable_fix}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file in UTF-8 ({exc.reason} at byte {exc.start}); give {kind}") from exc


def load_config(path: str | Path) -> Config:
    """Read and parse a TOML configuration file."""
    path = Path(path)
    where = str(path)
    text = read_text(path, "the config file", "a TOML file", unreadable_fix="; check the path")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from exc
    return parse_config(data, where=where, base=path.parent)
