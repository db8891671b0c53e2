"""tuning.config: presets, custom plants from dotted paths, and errors that name key, value and fix."""

import sys
import textwrap
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, as the tomli package (a dependency there)
    import tomli as tomllib

import torch

import cfc_torch
from tuning.config import ConfigError, import_callable, load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_shipped_amended_example_2():
    cfg = load_config(ROOT / "tuning" / "configs" / "paper_example_2_amended.toml")
    sc = cfg.scenario
    assert sc.feasibility() == []  # kc_3 = 4.5 + 2 sin 2t stays >= 2.5
    assert not sc.allow_infeasible
    mins, _ = sc.kc.minimum(30.0)
    assert mins[2] == pytest.approx(2.5)
    assert cfc_torch.presets.paper_example_2().feasibility()  # the printed one is infeasible


def test_custom_plant_config_matches_the_library_scenario():
    cfg = load_config(ROOT / "examples" / "custom_plant.toml")
    sc = cfg.scenario
    assert sc.n == 2 and sc.name == "custom-pendulum" and sc.t_final == 10.0
    assert cfg.tune == ["c", "a", "zeta"] and cfg.tuner["horizon"] == 5.0 and cfg.verify["paths"] == 3000
    t = torch.linspace(0, 5, 11, dtype=torch.float64)
    assert torch.allclose(sc.kc.value(t)[:, 0], 1.5 + 0.2 * torch.sin(0.5 * t))
    assert torch.allclose(sc.reference.value(t)[:, 0], 0.5 * torch.sin(0.5 * t))
    res = cfc_torch.simulate(sc, cfg.start, t_final=0.05, n_paths=2, seed=0, record_every=None)
    assert torch.isfinite(res.int_e2).all()


def test_dotted_module_path_and_several_sines(tmp_path):
    p = _write(tmp_path, """
        [scenario]
        name = "ex1-copy"
        t_final = 5.0
        [scenario.plant]
        drift = "cfc_torch.presets:example_1_drift"
        diffusion = "cfc_torch.presets.example_1_diffusion"
        n = 3
        [scenario.reference]
        offset = 0.0
        amplitude = [1.0, 0.2]
        omega = [0.2, 1.0]
        [scenario.kc]
        offset = [4.0, 4.0, 6.5]
        amplitude = [0.3, 1.0, 2.0]
        omega = [0.22, 1.0, 2.0]
        [scenario.kb]
        offset = [3.4, 3.9, 6.5]
        amplitude = [[0.2], [0.9], [1.0]]
        omega = [[1.0], [1.0], [2.0]]
        [scenario.dead_zone]
        c_r = 0.4
        c_l = -1.9
        m_r = 1.0
        m_l = 1.2
        [scenario.initial]
        x = [0.01, 0.01, 0.01]
        theta = [0.25, 1.1, 0.5]
        r = 0.1
        [start]
        c = 5.7
        a = 2.0
        gamma = 1.0
        sigma = 0.1
        zeta = 20.0
        [box]
        gamma = [1e-3, 1e7]
    """)
    cfg = load_config(p)
    t = torch.linspace(0, 3, 7, dtype=torch.float64)
    assert torch.allclose(cfg.scenario.reference.value(t)[:, 0], torch.sin(0.2 * t) + 0.2 * torch.sin(t))
    assert cfg.box == {"gamma": [1e-3, 1e7]}
    ref = cfc_torch.presets.paper_example_1()
    a = cfc_torch.simulate(cfg.scenario, cfg.start, t_final=0.05, n_paths=2, seed=0, record_every=None)
    b = cfc_torch.simulate(ref, ref.paper_gains, t_final=0.05, n_paths=2, seed=0, record_every=None)
    assert torch.allclose(a.int_e2, b.int_e2, rtol=1e-12)


@pytest.mark.parametrize("body,match", [
    ("[scenario]\npreset = 'paper-example-9'\n", "preset = 'paper-example-9'.*choose one of"),
    ("[scenario]\npreset = 'paper-example-2'\npreset_options = { kc3 = 4.5 }\n", "kc3_offset"),
    ("[tune]\niteratoins = 5\n", r"unknown key\(s\) \['iteratoins'\]"),
    ("[scenarios]\n", "unknown key"),
    ("[box]\ngamma = 3\n", r"\[box\].gamma = 3.*\[lo, hi\]"),
    ("[box]\nkappa = [1, 2]\n", "unknown gain"),
    ("[baseline]\nrandom_search = -1\n", "random_search = -1"),
    ("[start]\nc = 5.7\n", "lacks"),
])
def test_errors_name_the_key(tmp_path, body, match):
    with pytest.raises(ConfigError, match=match):
        load_config(_write(tmp_path, body))


def test_custom_scenario_errors(tmp_path):
    base = (ROOT / "examples" / "custom_plant.toml").read_text()
    bad_n = base.replace("offset = [1.5, 3.0]", "offset = [1.5, 3.0, 4.0]")
    with pytest.raises(ConfigError, match=r"\[scenario.kc\].offset.*give 2 values"):
        parse_config(tomllib.loads(bad_n), where="x.toml", base=ROOT / "examples")
    bad_fn = base.replace('"custom_plant.py:drift"', '"custom_plant.py:no_such"')
    with pytest.raises(ConfigError, match="no callable 'no_such'"):
        parse_config(tomllib.loads(bad_fn), where="x.toml", base=ROOT / "examples")
    with pytest.raises(ConfigError, match=r"\[scenario.plant\].drift = 'no_pkg_here.mod:f': importing"):
        import_callable("no_pkg_here.mod:f", where="x.toml", key="[scenario.plant].drift")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "[scenario\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
