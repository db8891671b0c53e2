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
    ("[scenario]\npreset = 'paper-example-1'\n[scenario.options]\ncompensation = 'off'\n",
     r"\[scenario.options\].compensation = 'off'"),
    ("[scenario]\npreset = 'paper-example-1'\nfilter_tau = 0.05\n", r"filter_tau = 0.05.*first-order"),
    ("[scenario]\npreset = 'paper-example-1'\nfilter = 'second-order'\n", r"filter = 'second-order'.*choose one of"),
    ("[scenario]\npreset = 'paper-example-1'\n[scenario.options]\nm_hat = -1.0\n", r"m_hat = -1.0"),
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


_PLANT_TOML = """
[scenario]
name = "bad-plant"
[scenario.plant]
drift = "p.py:drift"
diffusion = "p.py:diffusion"
n = 2
[scenario.reference]
offset = 0.0
amplitude = [0.5]
omega = [1.0]
[scenario.kc]
offset = [2.0, 3.0]
[scenario.kb]
offset = [1.5, 2.5]
[scenario.dead_zone]
c_r = 0.2
c_l = -0.3
m_r = 1.0
m_l = 1.0
[scenario.initial]
x = [0.0, 0.0]
theta = [0.1, 0.1]
r = [0.0, 0.0]
"""

_GOOD_DRIFT = "def drift(t, x):\n    return -x\n"
_GOOD_DIFFUSION = "def diffusion(t, x):\n    return 0.1 * torch.ones_like(x)[..., None]\n"


@pytest.mark.parametrize("module,match", [
    ("raise RuntimeError('no licence server')\n", r"importing 'p.py' failed \(RuntimeError: no licence server\)"),
    ("import sys\nsys.exit(3)\n", r"importing 'p.py' failed \(SystemExit: 3\)"),
    ("import no_such_package_here\n", r"importing 'p.py' failed \(ModuleNotFoundError"),
    (_GOOD_DIFFUSION + "def drift(t, x):\n    return x[:, :1]\n", r"Plant.drift returned shape \(2, 1\) .* expected \(2, 2\)"),
    (_GOOD_DRIFT + "def diffusion(t, x):\n    return x[..., None] * float('nan')\n", "Plant.diffusion returned non-finite"),
    (_GOOD_DIFFUSION + "def drift(t, x):\n    return torch.zeros(2, 2, dtype=x.dtype)\n",
     r"Plant.drift returned shape \(2, 2\) for x of shape \(3, 2\)"),  # written for 2 paths only
    (_GOOD_DIFFUSION + "def drift(t, x):\n    return x.numpy()\n", "Plant.drift returned ndarray"),
    (_GOOD_DIFFUSION + "def drift(t, x):\n    return x.float()\n", "Plant.drift returned dtype torch.float32"),
    (_GOOD_DIFFUSION + "def drift(x):\n    return x\n", r"Plant.drift\(t, x\) raised TypeError"),
    (_GOOD_DRIFT + "diffusion = 3\n", "no callable 'diffusion'"),
])
def test_a_bad_plant_is_a_config_error(tmp_path, module, match):
    (tmp_path / "p.py").write_text("import torch\n" + module)
    with pytest.raises(ConfigError, match=match):
        load_config(_write(tmp_path, _PLANT_TOML))


def test_a_bad_plant_through_the_cli_exits_2_before_simulating(tmp_path, monkeypatch, capsys):
    from tuning import cli

    (tmp_path / "p.py").write_text("import torch\n" + _GOOD_DIFFUSION + "def drift(t, x):\n    return x * float('inf')\n")
    cfg = _write(tmp_path, _PLANT_TOML)
    monkeypatch.setattr(cfc_torch, "simulate", lambda *a, **k: pytest.fail("simulated"))
    assert cli.tune_main(["--config", str(cfg), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {cfg}: [scenario") and "Plant.drift returned non-finite" in err


@pytest.mark.parametrize("body,match", [
    ("[scenario]\npreset = 'paper-example-1'\nt_final = '30'\n", r"\[scenario\].t_final = '30': give a finite number"),
    ("[scenario]\npreset = 'paper-example-1'\nallow_infeasible = 'yes'\n", "allow_infeasible = 'yes': give true or false"),
    ("[scenario]\npreset = ['paper-example-1']\n", r"\[scenario\].preset = \['paper-example-1'\]: choose one of"),
    ("scenario = 5\n", r"\[scenario\] = 5: give a table"),
    ("[tune]\niterations = 1.5\n", r"\[tune\].iterations = 1.5: give an integer"),
    ("[tune]\nlr = 'fast'\n", r"\[tune\].lr = 'fast': give a finite number"),
    ("[tune]\nlr = -0.1\n", r"\[tune\]: TunerSettings.lr = -0.1"),
    ("[tune]\ncompile = 1\n", r"\[tune\].compile = 1: give true or false"),
    ("[tune]\ngains = 5\n", r"\[tune\].gains = 5: give a list of gain names"),
    ("[tune]\ngains = ['c', 'kappa']\n", r"\[tune\].gains: .*unknown gain"),
    ("[tune]\nseed = 1099511627776\n", r"\[tune\].seed: seed = 1099511627776"),
    ("[tune]\nzeroth_order = [1]\n", r"\[tune\].zeroth_order = \[1\]: give a list of strings"),
    ("[tune]\nc_min = nan\n", r"\[tune\].c_min = nan: give a finite number"),
    ("[verify]\nlevel = inf\n", r"\[verify\].level = inf: give a finite number"),
    ("[verify]\nt_final = 10.0\n", r"\[verify\].t_final = 10.0: .*set \[scenario\].t_final"),
    ("[cost]\neffort = -1.0\n", r"\[cost\]: CostWeights.effort = -1.0"),
    ("[start]\nc = [2.0, true]\na = 2.0\ngamma = 1.0\nsigma = 0.1\nzeta = 20.0\n", r"\[start\]: gains c = \[2.0, True\]"),
    ("[start]\nc = [[2.0], [3.0]]\na = 2.0\ngamma = 1.0\nsigma = 0.1\nzeta = 20.0\n", r"\[start\] gives 2 candidates"),
    ("[baseline]\nrandom_search = '10'\n", r"\[baseline\].random_search = '10'"),
    ("[tune]\nc_min = -1.0\n", r"\[tune\].c_min = -1.0: give a floor >= 0"),
    ("[tune]\nkb_edge = 1.5\n", r"\[tune\].kb_edge = 1.5: give the fraction of the sampled loop's edge"),
    ("[tune]\nkb_edge = 0\n", r"\[tune\].kb_edge = 0.0: give the fraction"),
    ("[scenario]\npreset = 'paper-example-1'\n[scenario.options]\nvariant = 5\n",
     r"\[scenario.options\].variant = 5: give a name \(paper, .*integral-action"),
    ("[scenario]\npreset = 'paper-example-1'\n[scenario.options]\nvariant = { limit = 5.0 }\n",
     r"\[scenario.options\].variant = \{'limit': 5.0\}: give a name"),
    ("[scenario]\npreset = 'paper-example-1'\n[scenario.options]\nvariant = 'integral'\n",
     r"\[scenario.options\].variant: .*integral"),
    ("[scenario]\npreset = 'paper-example-1'\n[scenario.options]\nvariant = { name = 'integral-action', limit = -1.0 }\n",
     r"\[scenario.options\].variant: .*limit"),
])
def test_values_of_the_wrong_type_are_named(tmp_path, body, match):
    with pytest.raises(ConfigError, match=match):
        load_config(_write(tmp_path, body))


def test_a_variant_table_and_the_tuner_floors_are_read(tmp_path):
    cfg = load_config(_write(tmp_path, "[scenario]\npreset = 'paper-example-1'\n[scenario.options]\n"
                                       "variant = { name = 'integral-action', limit = 5.0 }\n"
                                       "[tune]\nc_min = 1.6\nkb_edge = 0.5\n"))
    variant = cfg.scenario.options.variant
    assert isinstance(variant, cfc_torch.IntegralAction) and variant.limit == 5.0
    assert (cfg.c_min, cfg.kb_edge) == (1.6, 0.5)


def test_zero_turns_patience_and_the_tail_rule_off(tmp_path):
    cfg = load_config(_write(tmp_path, "[tune]\npatience = 0\ncheck_tail_level = 0\n"))
    assert cfg.tuner == {"patience": None, "check_tail_level": None}


def test_shipped_variant_configs_are_the_comparison_variants():
    """The per-variant tuning configs build exactly the scenarios the filter comparison runs."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fc", ROOT / "examples" / "filter_comparison.py")
    fc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fc)
    base = cfc_torch.presets.paper_example_1()
    for variant, file in (("first-order", "paper_example_1_first_order.toml"),
                          ("implicit", "paper_example_1_implicit.toml")):
        sc = load_config(ROOT / "tuning" / "configs" / file).scenario
        ref = fc.variant_scenario(base, variant, 0.02)
        assert sc.command_filter == ref.command_filter and sc.options == ref.options
        assert torch.equal(sc.initial.r, ref.initial.r)
        a = cfc_torch.simulate(sc, base.paper_gains, t_final=0.05, n_paths=2, seed=3, record_every=None)
        b = cfc_torch.simulate(ref, base.paper_gains, t_final=0.05, n_paths=2, seed=3, record_every=None)
        assert torch.equal(a.int_e2, b.int_e2)
    fo = load_config(ROOT / "tuning" / "configs" / "paper_example_1_first_order.toml").scenario
    assert fo.options.compensation is False and fo.initial.r.tolist() == [0.0] * 3  # r ≡ 0 needs r(0) = 0
    assert fo.name == "paper-example-1-first-order"


def test_preset_variant_keeps_the_other_options(tmp_path):
    cfg = load_config(_write(tmp_path, """
        [scenario]
        preset = "paper-example-1"
        [scenario.options]
        m_hat = 2.0
        """))
    sc = cfg.scenario
    assert sc.options.m_hat == 2.0 and sc.options.compensation is True
    assert sc.initial.r.tolist() == [0.1] * 3 and isinstance(sc.command_filter, cfc_torch.LevantFilter)
