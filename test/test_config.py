"""The one parameter schema: validation, YAML in ROS 2 params format, flat names."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from falm_monitor.config import (
    ConfigError,
    EstimatorConfig,
    MonitorConfig,
    config_to_yaml,
    load_config,
    parameter_specs,
    params_from_yaml,
)

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_and_overrides():
    assert EstimatorConfig().window_s == 2.0
    c = EstimatorConfig(window_s=1.0, p=2)
    assert c.window_s == 1.0 and c.p == 2.0 and isinstance(c.p, float)
    assert EstimatorConfig(p="inf").p == math.inf


@pytest.mark.parametrize("kwargs, name", [
    ({"window_s": 0.0}, "window_s"),
    ({"window_s": -1.0}, "window_s"),
    ({"p": 0.5}, "p"),
    ({"min_samples": 2}, "min_samples"),
    ({"min_samples": 3.5}, "min_samples"),
    ({"growth_condition": "maybe"}, "growth_condition"),
    ({"p_max": 1.5}, "p_max"),
    ({"window_s": "abc"}, "window_s"),
    ({"window_s": float("nan")}, "window_s"),
    ({"amplitude_floor": 2.0, "amplitude_limit": 1.0}, "amplitude_limit"),
])
def test_bad_values_name_the_parameter(kwargs, name):
    with pytest.raises(ConfigError) as err:
        EstimatorConfig(**kwargs)
    assert f"'{name}'" in str(err.value)
    assert "\n" not in str(err.value)


def test_every_parameter_has_description_and_unit_field():
    specs = parameter_specs()
    names = [s.name for s in specs]
    assert len(names) == len(set(names))
    for s in specs:
        assert s.description and s.describe()
    assert {"window_s", "p", "state_topic", "weights", "components"} <= set(names)


@pytest.mark.parametrize("key", ["falm_monitor", "/falm_monitor", "/robot/falm_monitor", "/**"])
def test_yaml_node_keys(key):
    text = f"{key}:\n  ros__parameters:\n    window_s: 3.5\n    p: .inf\n"
    assert params_from_yaml(text) == {"window_s": 3.5, "p": math.inf}


def test_node_section_overrides_wildcard_and_unknown_is_named(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("/**:\n  ros__parameters:\n    window_s: 1.0\n    hold_s: 0.5\n"
                 "falm_monitor:\n  ros__parameters:\n    window_s: 4.0\n")
    cfg = load_config(f)
    assert cfg.estimator.window_s == 4.0 and cfg.estimator.hold_s == 0.5
    f.write_text("falm_monitor:\n  ros__parameters:\n    windw_s: 1.0\n")
    with pytest.raises(ConfigError, match="unknown parameter 'windw_s'.*window_s"):
        load_config(f)
    f.write_text("falm_monitor: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(f)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_shipped_yaml_loads_and_round_trips(tmp_path):
    cfg = load_config(ROOT / "config" / "monitor.yaml")
    assert isinstance(cfg, MonitorConfig)
    f = tmp_path / "round.yaml"
    f.write_text(config_to_yaml(cfg))
    assert load_config(f) == cfg
    # every schema parameter is in the shipped file, so users see all of them
    assert set(params_from_yaml((ROOT / "config" / "monitor.yaml").read_text())) == {
        s.name for s in parameter_specs()}


def test_overrides_win_over_file(tmp_path):
    cfg = load_config(ROOT / "config" / "monitor.yaml", {"window_s": 0.25, "state_topic": None})
    assert cfg.estimator.window_s == 0.25
    assert cfg.state_topic == load_config(ROOT / "config" / "monitor.yaml").state_topic
