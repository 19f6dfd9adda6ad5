"""The one parameter schema: validation, YAML in ROS 2 params format, flat names."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from falm_monitor.config import (
    ConfigError,
    EstimatorConfig,
    MonitorConfig,
    config_to_yaml,
    load_config,
    parameter_specs,
    params_from_yaml,
    reach_of,
)
from falm_monitor.config.files import load_values

ROOT = Path(__file__).resolve().parents[1]
POSE = "geometry_msgs/msg/PoseStamped"


def test_defaults_and_overrides():
    assert EstimatorConfig().window_s == 10.0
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
    # a `ros2 param dump` of the node: rclpy's own parameters are the node's, left to ROS
    # with a note; the monitor's apply; a typo beside them is still refused
    dump = ("/falm_monitor:\n  ros__parameters:\n    use_sim_time: false\n"
            "    start_type_description_service: true\n    qos_overrides:\n"
            "      /parameter_events:\n        publisher:\n          depth: 1000\n"
            "    window_s: 5.0\n")
    f.write_text(dump)
    notes: list = []
    assert load_values(f, notes) == {"window_s": 5.0}
    assert len(notes) == 1 and "qos_overrides, start_type_description_service, use_sim_time" \
        in notes[0] and len(notes[0]) <= 200
    f.write_text(dump + "    windw_s: 1.0\n")
    with pytest.raises(ConfigError, match="unknown parameter 'windw_s'"):
        load_config(f)
    # two vehicles' sections are never merged (the last winning) without a word
    f.write_text("/veh1/falm_monitor:\n  ros__parameters:\n    window_s: 2.0\n"
                 "/veh2/falm_monitor:\n  ros__parameters:\n    window_s: 3.0\n")
    with pytest.raises(ConfigError, match="both name the node"):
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


# -- values that make monitoring impossible; types; hostile YAML (issue 13) ------------------
def yaml_params(tmp_path, body: str) -> Path:
    f = tmp_path / "c.yaml"
    f.write_text("falm_monitor:\n  ros__parameters:\n" + body)
    return f


@pytest.mark.parametrize("line, name", [
    ("window_s: .inf", "window_s"), ("window_s: 1e400", "window_s"),
    ("window_s: 5e-324", "window_s"), ("weights: [.inf]", "weights"),
    ("eps: 1e308", "eps"), ("min_samples: 1e23", "min_samples"),
    ("min_dt_s: 1e300", "min_dt_s"), ("hold_s: .inf", "hold_s"),
    ("alpha_threshold: -.inf", "alpha_threshold"), ("weights: [0.0, 0.0]", "weights"),
    ("window_s: true", "window_s"), ("weights: [true]", "weights"),
    ("window_s: '5'", "window_s"), ("min_dt_s: 2.0", "min_dt_s"),
])
def test_values_that_make_monitoring_impossible_are_refused(tmp_path, line, name):
    with pytest.raises(ConfigError) as err:
        load_config(yaml_params(tmp_path, f"    {line}\n"))
    msg = str(err.value)
    assert f"'{name}'" in msg and "\n" not in msg and len(msg) < 300


def test_meaningful_infinities_and_the_ros_cli_spelling_are_accepted():
    assert EstimatorConfig(clear_s=math.inf).clear_s == math.inf  # a latched alarm
    assert EstimatorConfig(max_gap_s="inf").max_gap_s == math.inf  # `ros2 param set ... inf`
    assert MonitorConfig(reference_timeout_s=math.inf).reference_timeout_s == math.inf
    with pytest.raises(ConfigError, match="'window_s'.*text"):
        EstimatorConfig(window_s="2.0")


def test_duplicate_key_and_empty_file(tmp_path):
    with pytest.raises(ConfigError, match="line 4: key 'window_s' appears twice"):
        load_config(yaml_params(tmp_path, "    window_s: 1.0\n    window_s: 3.0\n"))
    f = tmp_path / "empty.yaml"
    f.write_text("")
    notes: list[str] = []
    assert load_config(f, notes=notes) == MonitorConfig()
    assert notes and "empty" in notes[0] and "default" in notes[0]


def test_hostile_yaml_gives_one_short_line_quickly(tmp_path):
    import time

    # a 1.3 KB 'billion laughs' file: the echoed value must stay short
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    for k in range(1, 9):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 9) + "]")
    lines.append("falm_monitor:\n  ros__parameters:\n    weights: *a8")
    f = tmp_path / "bomb.yaml"
    f.write_text("\n".join(lines) + "\n")
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert time.monotonic() - t0 < 2.0
    # refused at the first alias, before anything expands
    assert len(str(err.value)) < 200 and "aliases (*a0)" in str(err.value)
    # 100 000 levels of nesting: one line, not a RecursionError
    deep = tmp_path / "deep.yaml"
    deep.write_text("falm_monitor:\n  ros__parameters:\n    x: " + "[" * 100_000 +
                    "]" * 100_000 + "\n")
    with pytest.raises(ConfigError) as err:
        load_config(deep)
    assert "\n" not in str(err.value) and len(str(err.value)) < 200


@pytest.mark.parametrize("text, value", [("1e-12", 1e-12), ("2E1", 20.0), ("-5e-2", -0.05),
                                         ("+3e0", 3.0), (".5e1", 5.0), ("1.0e-12", 1e-12)])
def test_floats_read_as_yaml_1_2_reads_them_the_node_and_the_replay_alike(text, value):
    """rcl reads `eps: 1e-12` as a double (YAML 1.2); PyYAML alone reads it as text."""
    assert params_from_yaml(f"falm_monitor:\n  ros__parameters:\n    x: {text}\n") == {
        "x": value}
    assert params_from_yaml("x: '1e-12'\nn: 12\n") == {"x": "1e-12", "n": 12}  # quoted: text
    cfg = MonitorConfig.from_flat(params_from_yaml(f"alpha_resolution: {abs(value)}"))
    assert cfg.estimator.alpha_resolution == abs(value)


# -- configurations that can never alarm -----------------------------------------------------
NEVER = [  # (flat parameters, words of the one-line refusal)
    ({"growth_condition": "p_bound", "p_max": 1.0}, "p_bound never exceeds"),
    ({"growth_condition": "alpha_and_p_bound", "p_max": 1.0}, "p_bound never exceeds"),
    ({"alpha_threshold": 1e6, "divergence_factor": 0.0}, "can never alarm"),
    ({"alpha_resolution": 1000.0, "divergence_factor": 0.0}, "can never alarm"),
    ({"hold_s": 1e6}, "hold_s"),
    ({"eps": 1000.0}, "'eps'"),
    ({"amplitude_floor": 1e9}, "can never alarm"),
    ({"weights": [1e-300]}, "can never alarm"),
    ({"min_samples": 1_000_000}, "never fills"),
]


@pytest.mark.parametrize("values, words", NEVER)
def test_a_configuration_that_can_never_alarm_is_refused_in_one_line(values, words):
    with pytest.raises(ConfigError) as e:
        MonitorConfig().with_values(**values)
    msg = str(e.value)
    assert words in msg and "\n" not in msg and len("falm: error: " + msg) <= 200, msg


def test_what_can_still_alarm_is_accepted():
    """Near the bounds, but reachable: accepted (the rule refuses only the impossible)."""
    MonitorConfig().with_values(growth_condition="alpha_or_p_bound", p_max=1.0)  # alpha can
    MonitorConfig().with_values(amplitude_floor=1e8)  # 1e8 m of error is reachable
    MonitorConfig(components=["attitude"], weights=[1.0], state_type=POSE,
                  reference_type=POSE)  # pi rad > 1
    MonitorConfig().with_values(min_samples=10_000, window_s=2.0)  # 5 kHz


def test_the_reach_rule_against_its_closed_form():
    """||W * REACH||_p: position 4e8 m, velocity 1e5 m/s per element, weights applied."""
    cfg = MonitorConfig(weights=[2.0, 0.5])
    want = math.sqrt(3 * (2.0 * 4e8) ** 2 + 3 * (0.5 * 1e5) ** 2)
    assert reach_of(cfg) == pytest.approx(want, rel=1e-12)
    inf = MonitorConfig(weights=[2.0, 0.5]).with_values(p=math.inf)
    assert reach_of(inf) == pytest.approx(8e8, rel=1e-12)


def test_duplicate_tolerance_keys_are_refused(tmp_path, capsys):
    from falm_monitor.cli import main

    rc = main(["replay", str(tmp_path), "--tolerance", "position=1,position=2"])
    err = capsys.readouterr().err
    assert rc == 2 and "given twice" in err and err.count("\n") == 1, err


def test_a_tolerance_for_a_component_left_out_is_refused(tmp_path, capsys):
    from falm_monitor.cli import main

    rc = main(["replay", str(tmp_path), "--components", "position",
               "--tolerance", "position=1,attitude=0.1"])
    err = capsys.readouterr().err
    assert rc == 2 and "attitude, which --components (position) leaves out" in err, err


def _pv(weights):
    from falm_monitor.config import MonitorConfig

    return MonitorConfig(components=["position", "velocity"]).with_values(weights=weights)


@pytest.mark.parametrize(("matrix", "words"), [
    (np.full((6, 6), np.nan), "NaN"),
    (np.where(np.eye(6) > 0, 1.0, np.inf), "inf"),
    (np.ones((6, 6)), "not positive definite"),
    (np.eye(6) + np.diag(np.ones(5), 1) - np.diag(np.ones(5), -1) * 0.5, "neither symmetric"),
    (np.triu(np.ones((6, 6))) - 2 * np.eye(6), "positive diagonal"),
    (np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1e-9]) + np.triu(np.full((6, 6), 1e-3), 1),
     "condition number"),
])
def test_a_weight_matrix_that_is_no_whitening_is_refused_in_one_line(matrix, words):
    from falm_monitor.config import ConfigError

    with pytest.raises(ConfigError) as e:
        _pv(np.asarray(matrix).ravel().tolist())
    assert words in str(e.value) and "\n" not in str(e.value) and len(str(e.value)) <= 200


def test_a_weight_matrix_of_the_wrong_size_names_the_forms_and_nan_in_any_entry_is_refused():
    from falm_monitor.config import ConfigError, weight_matrix

    with pytest.raises(ConfigError, match="nor a 6x6 matrix"):
        _pv([1.0] * 35)
    good = np.eye(6)
    good[0, 3] = good[3, 0] = 0.3
    assert weight_matrix(_pv(good.ravel().tolist())) is not None
    assert weight_matrix(_pv(np.diag(np.arange(1.0, 7.0)).ravel().tolist())) is None  # diagonal
    for k in range(36):  # NaN in every entry
        bad = good.ravel().copy()
        bad[k] = np.nan
        with pytest.raises(ConfigError, match="NaN"):
            _pv(bad.tolist())
