"""tuning.fingerprint and the resume check: what a run depends on, and a refusal that names it."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import cfc_torch as C
from tuning.cost import CostWeights
from tuning.fingerprint import content, describe_differences, differences
from tuning.io import save_checkpoint
from tuning.optimise import TunerSettings
from tuning.params import GainSpace
from tuning.run import RunError, TuneJob, run_job
from tuning.verify import VerificationSettings

ROOT = Path(__file__).resolve().parents[1]


def _drift_scaled(k: float):
    def drift(t, x):
        return k * C.presets.example_1_drift(t, x)

    return drift


@pytest.mark.parametrize("change,path", [
    (lambda sc: {"kc": C.sines([4.0, 4.0, 7.0], [0.3, 1.0, 2.0], [0.22, 1.0, 2.0])}, "kc.offset"),
    (lambda sc: {"kb": C.sines([3.4, 3.9, 6.5], [0.2, 0.9, 1.0], [1.0, 1.0, 2.5])}, "kb.omega"),
    (lambda sc: {"reference": C.sines([0.0], [0.5], [1.0])}, "reference.amplitude"),
    (lambda sc: {"dead_zone": C.DeadZone(c_r=0.5, c_l=-1.9, m_r=1.0, m_l=1.2)}, "dead_zone.c_r"),
    (lambda sc: {"initial": C.InitialState(x=[0.02, 0.01, 0.01], theta=[0.25, 1.1, 0.5], r=[0.1] * 3)}, "initial.x"),
    (lambda sc: {"options": C.ControllerOptions(m_hat=2.0)}, "options.m_hat"),
    (lambda sc: {"command_filter": C.FirstOrderFilter(tau=0.05)}, "command_filter.type"),
    (lambda sc: {"t_final": 20.0}, "t_final"),
    (lambda sc: {"dt": 5e-4}, "dt"),
    (lambda sc: {"plant": dataclasses.replace(sc.plant, drift=C.presets.example_2_drift)}, "plant.drift.name"),
])
def test_every_part_of_the_scenario_is_in_its_content(ex1, change, path):
    edited = dataclasses.replace(ex1, **change(ex1))
    assert content(C.presets.paper_example_1()) == content(ex1)  # a fresh build of the same scenario
    assert path in differences(content(ex1), content(edited))


def test_plant_source_and_closed_over_values_count():
    a, b = _drift_scaled(1.0), _drift_scaled(1.5)
    ca, cb = content(a), content(b)
    assert ca["source_sha256"] == cb["source_sha256"] and ca["closure"] != cb["closure"]
    assert differences(ca, cb) == ["closure.k"]
    assert content(_drift_scaled(1.0)) == ca


def test_a_function_without_source_falls_back_to_its_code():
    ns: dict = {}
    exec("def f(t, x):\n    return 2.0 * x\ndef g(t, x):\n    return 3.0 * x\n", ns)  # noqa: S102 - no file: no source
    cf, cg = content(ns["f"]), content(ns["g"])
    assert "source_sha256" not in cf and cf["code_sha256"] != cg["code_sha256"]


def test_describe_differences_names_the_field_and_both_values():
    a = {"settings": {"paths": 4, "lr": 0.1}, "scenario": {"kc": {"offset": {"tensor": [4.0], "shape": [1]}}}}
    b = {"settings": {"paths": 5, "lr": 0.1}, "scenario": {"kc": {"offset": {"tensor": [4.5], "shape": [1]}}}}
    assert describe_differences(a, b) == "settings.paths (4 -> 5); scenario.kc.offset ([4.0] -> [4.5])"


def _job(sc: C.Scenario, out: Path) -> TuneJob:
    return TuneJob(scenario=sc, space=GainSpace(start=sc.paper_gains, n=sc.n),
                   settings=TunerSettings(iterations=1, paths=4), weights=CostWeights(),
                   verification=VerificationSettings(paths=8), out=out)


def test_resume_refuses_a_checkpoint_of_an_edited_plant(ex1, tmp_path, monkeypatch):
    monkeypatch.setattr(C, "simulate", lambda *a, **k: pytest.fail("the check must come before any simulation"))
    out = tmp_path / "run"
    out.mkdir()
    job = _job(ex1, out)
    save_checkpoint(out / "checkpoint.pt", {"job": job.fingerprint(), "phase": "tuning", "tuner": None,
                                            "random_search": None, "final": None})
    edited = dataclasses.replace(ex1, plant=dataclasses.replace(ex1.plant, drift=_drift_scaled(1.0)))
    expected = (r"belongs to another job; it differs in scenario\.plant\.drift\.name "
                r"\('cfc_torch\.presets\.example_1_drift' -> .*_drift_scaled\.<locals>\.drift'\)")
    with pytest.raises(RunError, match=expected):
        run_job(_job(edited, out), resume=True)


def test_a_config_plant_has_the_same_content_in_every_process(tmp_path):
    # A plant from "file.py:function" is imported under a module name fixed by its path, so a run
    # resumed in another process (another str-hash seed) still matches its checkpoint.
    code = textwrap.dedent(f"""
        import json
        from tuning.config import load_config
        from tuning.fingerprint import content
        print(json.dumps(content(load_config({str(ROOT / "examples" / "custom_plant.toml")!r}).scenario)))
    """)
    runs = []
    for hash_seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed, PYTHONPATH=str(ROOT))
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                             timeout=300)
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    assert runs[0] == runs[1]
    assert runs[0]["plant"]["drift"]["name"].endswith(".drift") and "source_sha256" in runs[0]["plant"]["drift"]


def test_tensors_beyond_a_few_entries_are_kept_as_a_digest():
    small, big = content(torch.arange(3.0)), content(torch.arange(100.0))
    assert small == {"tensor": [0.0, 1.0, 2.0], "shape": [3]}
    assert set(big) == {"tensor_sha256", "shape"} and big != content(torch.arange(100.0) + 1e-12)
