"""tuning.job.GainsFile: what a gains file records of its gains, read from the shipped results and checked where used."""

import json
from pathlib import Path

import pytest

import cfc_torch
from tuning.config import ConfigError
from tuning.job import GainsFile, load_gains_file, with_file_structure

RESULTS = Path(__file__).resolve().parents[1] / "examples" / "results"


def test_a_shipped_cfc_tune_file_reads_its_structure_seeds_and_scenario():
    path = RESULTS / "paper_example_1_integral_tuned.json"
    data = json.loads(path.read_text())
    file = load_gains_file(path, 3)
    assert isinstance(file, GainsFile) and file.path == path
    assert file.records_controller and file.controller == data["gains"]["controller"]
    assert file.variant() == cfc_torch.variant_from_dict(data["gains"]["controller"])
    assert file.run_seed() == data["seeds"]["seed"] and file.tune_seeds() == tuple(data["seeds"]["tune"])
    assert file.scenario_name == data["scenario"]["name"]
    ex1 = cfc_torch.presets.PRESETS["paper-example-1"]()
    assert with_file_structure(file, ex1).options.variant == file.variant()


def test_a_bare_gains_file_records_nothing_and_keeps_the_scenario():
    file = load_gains_file(RESULTS / "paper_example_1_refined.json", 3)
    assert not file.records_controller and file.run_seed() is None and file.tune_seeds() is None
    assert file.scenario_name is None
    ex1 = cfc_torch.presets.PRESETS["paper-example-1"]()
    assert with_file_structure(file, ex1) is ex1


def test_bad_entries_are_refused_only_where_used(tmp_path):
    data = json.loads((RESULTS / "paper_example_1_tuned.json").read_text())
    data["seeds"] = {"seed": -1, "tune": "0..100"}
    data["gains"]["controller"] = {"variant": "no-such"}
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(data))
    file = load_gains_file(path, 3)  # reading refuses none of them
    with pytest.raises(ConfigError, match=r"seeds\.seed = -1; expected the run seed cfc-tune writes \(an int >= 0\)"):
        file.run_seed()
    with pytest.raises(ConfigError, match=r"seeds\.tune = '0\.\.100'; expected \[lo, hi\] as cfc-tune writes it \(or "
                                          r"no seeds\)"):
        file.tune_seeds()
    with pytest.raises(ConfigError, match=f"^{path}: gains.controller: controller variant = 'no-such'"):
        file.variant()
