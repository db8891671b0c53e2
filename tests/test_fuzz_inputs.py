"""Property-based fuzzing of the two user inputs read from files: gains JSON and TOML configs.

Every generated case is either accepted or answered by the project's own error (GainsError for
gains JSON in the library, ConfigError for configs and for gains files read by the CLI), with
a message; never by another exception type. No simulation runs: a config's plant is only
called on its initial state, as Scenario does.
"""

from __future__ import annotations

import copy
import datetime
import json
import math
import sys
import tempfile
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, as the tomli package (a dependency there)
    import tomli as tomllib

from cfc_torch import Gains, GainsError
from tuning.job import load_gains_file
from tuning.config import ConfigError, load_config, parse_config

with warnings.catch_warnings():
    # hypothesis's pytest plugin imports this on a failure to suggest a patch; where libcst is installed
    # it pulls mypy_extensions, whose DeprecationWarning (an error under -W error) would then replace
    # the failure's report with an INTERNALERROR. Imported here, once, it is already loaded then.
    warnings.simplefilter("ignore", DeprecationWarning)
    try:
        import hypothesis.extra._patching  # noqa: F401
    except ImportError:  # no libcst: the plugin skips the patch
        pass

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
# No example database: nothing is written to the working tree.
FUZZ = settings(max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
GAIN_KEYS = ["c", "a", "gamma", "sigma", "zeta", "zeta_m"]

# JSON values: every type JSON has, NaN and infinities (Python's json reads them), deep nesting.
json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(10**30), 10**30),
                      st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4))
json_junk = st.recursive(json_leaf, lambda inner: st.lists(inner, max_size=4)
                         | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=10)
plausible = st.one_of(st.floats(0.01, 50.0), st.lists(st.floats(-1.0, 50.0), max_size=4),
                      st.lists(st.lists(st.floats(0.01, 50.0), min_size=1, max_size=4), max_size=3))
gain_value = st.one_of(plausible, json_junk)
gains_doc = st.one_of(
    st.dictionaries(st.sampled_from([*GAIN_KEYS, "kappa"]), gain_value, max_size=7),
    st.fixed_dictionaries({k: gain_value for k in GAIN_KEYS[:5]}),
    json_junk,
)


def _message(exc: BaseException) -> str:
    text = str(exc)
    assert text.strip(), f"{type(exc).__name__} without a message"
    return text


@FUZZ
@given(doc=gains_doc, wrapped=st.booleans())
def test_gains_json_is_accepted_or_a_gains_error(doc, wrapped):
    text = json.dumps({"gains": doc} if wrapped else doc)
    try:
        gains = Gains.from_json(text)
        _ = gains.population  # fields of different population sizes: a GainsError here, before any simulation
    except GainsError as exc:
        _message(exc)
        return
    for name in GAIN_KEYS:
        value = getattr(gains, name)
        assert value is None or bool(value.isfinite().all() & (value > 0).all())


@FUZZ
@given(text=st.one_of(st.text(max_size=40), gains_doc.map(json.dumps)))
def test_gains_text_is_accepted_or_a_gains_error(text):
    try:
        Gains.from_json(text)
    except GainsError as exc:
        _message(exc)


_GAINS_FILE = Path(tempfile.mkdtemp(prefix="cfc-fuzz-")) / "gains.json"


@FUZZ
@given(doc=gains_doc, n=st.integers(2, 4))
def test_the_cli_gains_loader_accepts_or_names_the_file(doc, n):
    _GAINS_FILE.write_text(json.dumps(doc))
    try:
        gains = load_gains_file(_GAINS_FILE, n).gains
    except ConfigError as exc:
        assert _message(exc).startswith(str(_GAINS_FILE))
        return
    assert gains.population is None  # one candidate for n channels
    gains.broadcast(n, dtype=gains.c.dtype, device="cpu")


# TOML values: every type TOML has (dates and times included), NaN and infinities.
toml_leaf = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True),
                      st.text(max_size=6), st.dates(), st.times(),
                      st.datetimes(min_value=datetime.datetime(1, 1, 2), max_value=datetime.datetime(9999, 12, 30)))
toml_value = st.recursive(toml_leaf, lambda inner: st.lists(inner, max_size=4)
                          | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=8)
_BASES = [tomllib.loads((EXAMPLES / "custom_plant.toml").read_text()),
          {"scenario": {"preset": "paper-example-2", "preset_options": {"kc3_offset": 4.5}},
           "tune": {"iterations": 3, "gains": ["c", "zeta"]}, "box": {"gamma": [1e-3, 1e7]},
           "verify": {"paths": 100}, "baseline": {"random_search": 4}, "cost": {"effort": 1e-6}}]


def _paths(doc, at=()):
    """Every (table path, key) of a parsed document."""
    for key, value in doc.items():
        yield (*at, key)
        if isinstance(value, dict):
            yield from _paths(value, (*at, key))


def _mutate(base, edits):
    doc = copy.deepcopy(base)
    paths = list(_paths(doc))
    for kind, index, value in edits:
        path = paths[index % len(paths)]
        table = doc
        for key in path[:-1]:
            table = table.get(key) if isinstance(table, dict) else None
        if not isinstance(table, dict):
            continue
        if kind == "replace":
            table[path[-1]] = value
        elif kind == "delete":
            table.pop(path[-1], None)
        else:  # add a key next to it (typos, unknown sections)
            table[str(value)[:8] or "x"] = value
    return doc


edits = st.lists(st.tuples(st.sampled_from(["replace", "replace", "delete", "add"]), st.integers(0, 10**6), toml_value),
                 min_size=1, max_size=3)


@FUZZ
@given(base=st.sampled_from(_BASES), edit=edits)
def test_toml_configs_are_accepted_or_a_config_error(base, edit):
    doc = _mutate(base, edit)
    try:
        cfg = parse_config(doc, where="fuzz.toml", base=EXAMPLES)
    except ConfigError as exc:
        assert _message(exc).startswith("fuzz.toml")
        return
    for name in ("tuner", "cost", "verify"):
        for value in getattr(cfg, name).values():
            assert not (isinstance(value, float) and not math.isfinite(value)), (name, value)


@FUZZ
@given(text=st.one_of(st.text(max_size=80), st.binary(max_size=40).map(lambda b: b.decode("latin-1"))))
def test_toml_text_is_accepted_or_a_config_error(text):
    path = _GAINS_FILE.with_name("fuzz.toml")
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    try:
        load_config(path)
    except ConfigError as exc:
        assert _message(exc).startswith(str(path))


def test_an_accepted_fuzzed_config_is_a_usable_one():
    """The property above is not vacuous: the unedited bases are accepted and give scenarios."""
    for base in _BASES:
        cfg = parse_config(copy.deepcopy(base), where="base.toml", base=EXAMPLES)
        assert cfg.scenario is not None and cfg.scenario.n >= 2


@pytest.mark.parametrize("value", [float("nan"), float("inf"), datetime.date(2025, 1, 1), [1, [2]], {"x": 1}, True])
def test_settings_values_of_any_wrong_kind_are_refused(value):
    with pytest.raises(ConfigError, match=r"fuzz.toml: \[tune\].lr = "):
        parse_config({"tune": {"lr": value}}, where="fuzz.toml")
