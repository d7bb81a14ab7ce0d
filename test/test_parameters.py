"""The parameter table, the settings snapshot and config/hsm.yaml agree."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from hsm_ros.ros.parameters import NETWORK_PARAMETERS, PARAMETERS, SEARCH_PARAMETERS, NodeSettings

CONFIG = Path(__file__).resolve().parents[1] / "config" / "hsm.yaml"


def test_settings_fields_are_the_parameters():
    assert [f.name for f in dataclasses.fields(NodeSettings)] == [spec.name for spec in PARAMETERS]
    assert NodeSettings.from_values({}) == NodeSettings(**{spec.name: spec.default for spec in PARAMETERS})


def test_config_file_lists_every_parameter_with_its_default():
    values = yaml.safe_load(CONFIG.read_text())["hsm_node"]["ros__parameters"]
    assert values == {spec.name: spec.default for spec in PARAMETERS}
    text = CONFIG.read_text()
    for spec in PARAMETERS:
        assert f"# {spec.name}:" in text, f"{spec.name} is not documented in {CONFIG.name}"


@pytest.mark.parametrize(("changes", "message"), [
    ({"deadline_reference": "soon"}, "deadline_reference must be one of arrival, stamp"),
    ({"max_stage": 0}, r"max_stage must be in \[1, 3\]"),
    ({"deadline_ms": float("nan")}, "finite"),
    ({"input_scale": 1}, "must be a float"),
    ({"sideways": 1}, "unknown parameters"),
])
def test_invalid_values_say_why(changes, message):
    with pytest.raises(ValueError, match=message):
        NodeSettings.from_values({}).with_changes(changes)


def test_matcher_relevant_changes():
    settings = NodeSettings.from_values({})
    assert settings.with_changes({"max_disparity": 128}).differs(settings, SEARCH_PARAMETERS)
    assert not settings.with_changes({"max_disparity": 128}).differs(settings, NETWORK_PARAMETERS)
    assert settings.with_changes({"backend": "eager"}).differs(settings, NETWORK_PARAMETERS)
    assert not settings.with_changes({"deadline_ms": 50.0}).differs(settings, NETWORK_PARAMETERS + SEARCH_PARAMETERS)
