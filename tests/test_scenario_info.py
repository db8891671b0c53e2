"""How a job was given its scenario (tuning.job.resolve_scenario), as gains.json's "scenario" entry records it."""

from __future__ import annotations

from pathlib import Path

import pytest

from tuning.config import ConfigError, load_config
from tuning.job import ScenarioInfo, ScenarioRequest, resolve_scenario


def test_a_preset_is_recorded_by_name():
    sc, info = resolve_scenario(ScenarioRequest(preset="paper-example-1", horizon=0.2), None)
    assert info == ScenarioInfo(preset="paper-example-1") and info.to_dict() == {"preset": "paper-example-1"}
    assert sc.t_final == 0.2


def test_a_config_is_recorded_as_given(tmp_path):
    path = tmp_path / "smooth.toml"
    path.write_text('[scenario]\npreset = "paper-example-1"\nfilter = "first-order"\nfilter_tau = 0.05\n')
    _, info = resolve_scenario(ScenarioRequest(config=path), load_config(path))
    assert info == ScenarioInfo(config=str(path)) and info.to_dict() == {"config": str(path)}


def test_to_dict_keeps_the_order_preset_config_variant_and_drops_what_is_unset():
    assert ScenarioInfo().to_dict() == {}
    assert list(ScenarioInfo(config="a.toml", variant="integral-action").to_dict().items()) == [
        ("config", "a.toml"), ("variant", "integral-action")]
    assert list(ScenarioInfo(preset="p", variant="v").to_dict()) == ["preset", "variant"]


def test_no_scenario_is_refused():
    with pytest.raises(ConfigError, match="no scenario"):
        resolve_scenario(ScenarioRequest(config=Path("x.toml")), None)
