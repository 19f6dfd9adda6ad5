"""One parameter schema for the estimator, the node, the replay and the YAML file.

Every tunable of the project is a field of :class:`EstimatorConfig` (the
streaming estimator of theory.md section 4) or :class:`MonitorConfig` (topics,
message types, perturbation components: what the node and the replay need on top
of the estimator). Each field carries its unit, range and a one-line description
in ``dataclasses.field(metadata=...)``; :func:`parameter_specs` turns that into
the list the node declares as ROS parameters, the replay turns into options, and
:func:`load_config` reads from a ROS 2 parameter file::

    /**:                     # or falm_monitor, or /<namespace>/falm_monitor
      ros__parameters:
        window_s: 2.0
        components: [position, velocity]

Parameter names are flat (``window_s``, not ``estimator.window_s``) so that
``ros2 param set /falm_monitor window_s 1.0`` works as a user expects.

Layout: :mod:`.params` (the machinery: :func:`param`, :class:`ParamSpec`,
:func:`check_value`), :mod:`.schema` (:class:`EstimatorConfig`,
:class:`MonitorConfig`, :func:`parameter_specs`) and :mod:`.files` (parameter
files in and out).
"""

from .files import (
    config_to_yaml,
    documented_yaml,
    load_config,
    load_values,
    params_from_yaml,
)
from .params import NODE_NAME, ConfigError, ParamSpec, check_value, param, shown
from .schema import (
    ALIGNMENTS,
    FRAME_POLICIES,
    GROWTH_CONDITIONS,
    EstimatorConfig,
    MonitorConfig,
    parameter_specs,
)
from .weights import MAX_CONDITION, element_weights, reach_of, weight_matrix

__all__ = ["ALIGNMENTS", "FRAME_POLICIES", "GROWTH_CONDITIONS", "MAX_CONDITION", "NODE_NAME",
           "ConfigError",
           "EstimatorConfig", "MonitorConfig", "ParamSpec", "check_value", "config_to_yaml",
           "documented_yaml", "element_weights", "load_config", "load_values", "param",
           "parameter_specs", "params_from_yaml", "reach_of", "shown", "weight_matrix"]
