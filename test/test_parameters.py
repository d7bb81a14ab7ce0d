"""The parameter table, the settings snapshot and config/hsm.yaml agree."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from hsm_ros.serving.settings import (
    NETWORK_PARAMETERS,
    PARAMETERS,
    SEARCH_PARAMETERS,
    SPECS,
    NodeSettings,
    parameters_yaml,
    unknown_parameter,
)

CONFIG = Path(__file__).resolve().parents[1] / "config" / "hsm.yaml"


def test_settings_fields_are_the_parameters():
    assert [f.name for f in dataclasses.fields(NodeSettings)] == [spec.name for spec in PARAMETERS]
    assert NodeSettings.from_values({}) == NodeSettings(**{spec.name: spec.default for spec in PARAMETERS})


def test_config_file_lists_every_parameter_with_its_default_for_any_node_name():
    text = CONFIG.read_text()
    assert text == parameters_yaml(), "config/hsm.yaml is stale: python -m hsm_ros.serving.settings > config/hsm.yaml"
    # '/**' and not 'hsm_node': a node under a namespace (or renamed) ignores a file keyed by its name.
    values = yaml.safe_load(text)["/**"]["ros__parameters"]
    assert values == {spec.name: spec.default for spec in PARAMETERS}
    for spec in PARAMETERS:
        assert f"# {spec.name}:" in text, f"{spec.name} is not documented in {CONFIG.name}"


@pytest.mark.parametrize(("changes", "message"), [
    ({"deadline_reference": "soon"}, "deadline_reference must be one of arrival, stamp"),
    ({"max_stage": 0}, r"max_stage must be in \[1, 3\]"),
    ({"deadline_ms": float("nan")}, "finite"),
    ({"input_scale": "1"}, "must be a float"),
    ({"max_stage": 2.0}, "must be a int"),
    ({"warmup_size": "640"}, "warmup_size must look like 640x480"),
    ({"sideways": 1}, "unknown parameters"),
])
def test_invalid_values_say_why(changes, message):
    with pytest.raises(ValueError, match=message):
        NodeSettings.from_values({}).with_changes(changes)


def test_an_integer_for_a_double_is_taken_as_the_double():
    # YAML and `-p deadline_ms:=150` give an integer; refusing it is a trap for every user.
    settings = NodeSettings.from_values({"deadline_ms": 150, "input_scale": 1})
    assert (settings.deadline_ms, settings.input_scale) == (150.0, 1.0)
    assert type(settings.deadline_ms) is float


def test_matcher_relevant_changes():
    settings = NodeSettings.from_values({})
    assert settings.with_changes({"max_disparity": 128}).differs(settings, SEARCH_PARAMETERS)
    assert not settings.with_changes({"max_disparity": 128}).differs(settings, NETWORK_PARAMETERS)
    assert settings.with_changes({"backend": "eager"}).differs(settings, NETWORK_PARAMETERS)
    assert not settings.with_changes({"deadline_ms": 50.0}).differs(settings, NETWORK_PARAMETERS + SEARCH_PARAMETERS)


@pytest.mark.parametrize(("name", "text"), [
    ("deadline", "'deadline' (did you mean 'deadline_ms'?)"),
    ("publish_point", "'publish_point' (did you mean 'publish_points'?)"),
    ("sideways", "'sideways' (hsm_node --help lists every parameter)"),
])
def test_an_unknown_parameter_is_named_with_the_closest_known_one(name, text):
    assert unknown_parameter(name, SPECS) == text
