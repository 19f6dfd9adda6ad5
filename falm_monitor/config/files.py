"""ROS 2 parameter files: reading them (strictly) and writing documented ones.

``python -m falm_monitor.config config/monitor.yaml`` regenerates the shipped file
from the schema (every parameter, its unit, range and help).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..errors import short
from .params import NODE_NAME, ConfigError, shown
from .schema import RETIRED, MonitorConfig, parameter_specs

#: the node key every file we write uses: ROS 2's wildcard, so the file applies to the
#: node whatever its name or namespace (``-r __node:=falm_b``, ``namespace:=veh1``)
WILDCARD = "/**"

#: largest YAML text read (a parameter file, a bag's metadata): far above any real one
MAX_YAML_BYTES = 4 << 20


def _yaml_loader():
    """Return a SafeLoader that refuses duplicate keys (PyYAML keeps the last) and aliases.

    An alias (``*name``) is refused where it is used: a few hundred bytes of
    nested aliases expand to gigabytes (a "billion laughs"), and neither ROS 2
    parameter files nor rosbag2 metadata use them.
    """
    import yaml  # PyYAML: the format ROS 2 parameter files use; a dependency

    class _Loader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.events.AliasEvent):
                event = self.peek_event()
                raise ConfigError(f"line {event.start_mark.line + 1}: YAML aliases "
                                  f"(*{event.anchor}) are not supported; write the value out")
            return super().compose_node(parent, index)

    def mapping(loader, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            try:
                dup = key in seen
            except TypeError:  # an unhashable key: the constructor below says so
                break
            if dup:
                raise ConfigError(f"line {key_node.start_mark.line + 1}: key {shown(key)} "
                                  "appears twice in one mapping")
            seen.add(key)
        return loader.construct_mapping(node, deep=deep)

    _Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    # YAML 1.2 floats, as rcl reads a parameter file: PyYAML (YAML 1.1) takes `1e-12`
    # and `1E9` (no dot) for strings, so the node and the replay would read one file
    # two ways; after the int and 1.1 float forms, which keep their meaning
    _Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)[eE][-+]?[0-9]+$"),
        list("-+0123456789."))
    return _Loader


def _yaml_safe_load(text: str, source: str) -> Any:
    import yaml

    if len(text) > MAX_YAML_BYTES:
        raise ConfigError(f"{source}: {len(text)} bytes of YAML, more than any parameter "
                          f"file ({MAX_YAML_BYTES} at most)")
    try:
        return yaml.load(text, Loader=_yaml_loader())  # a SafeLoader
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{source}:{where} is not valid YAML") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply to be a parameter file") from None


def params_from_yaml(text: str, source: str = "<yaml>", node_name: str = NODE_NAME,
                     notes: list[str] | None = None) -> dict[str, Any]:
    """Return the flat parameter mapping in a ROS 2 parameter file's text.

    Accepts ``falm_monitor:``, ``/falm_monitor:``, ``/<ns>/falm_monitor:`` and the
    wildcard ``/**:`` as node keys (wildcard values first, the node's own override),
    each with ``ros__parameters``; a plain mapping of parameters is accepted too.
    Nested mappings under ``ros__parameters`` are flattened with dots, as ROS does.
    A key twice in one mapping is an error; an empty file gives no parameters and
    a line in ``notes``.
    """
    data = _yaml_safe_load(text, source)
    if data is None:
        if notes is not None:
            notes.append(f"{source} is empty: every parameter keeps its default")
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    sections = []
    named = []
    for key, value in data.items():
        key_s = str(key)
        if isinstance(value, Mapping) and "ros__parameters" in value:
            if key_s in ("/**", "**"):
                sections.insert(0, value["ros__parameters"])
            elif key_s.rstrip("/").split("/")[-1] == node_name:
                sections.append(value["ros__parameters"])
                named.append(key_s)
    if len({"/" + k.strip("/") for k in named}) > 1:  # two vehicles' settings, merged?
        raise ConfigError(f"{source}: sections {shown(named[0])} and {shown(named[1])} both "
                          "name the node: keep the one to use (shared values under '/**')")
    if not sections:
        if any(isinstance(v, Mapping) and "ros__parameters" in v for v in data.values()):
            raise ConfigError(f"{source}: no section for node '{node_name}' or '/**'")
        sections = [data]
    flat: dict[str, Any] = {}
    for section in sections:
        if section is None:
            continue
        if not isinstance(section, Mapping):
            raise ConfigError(f"{source}: ros__parameters must be a mapping")
        try:
            flat.update(flatten(section))
        except RecursionError:
            raise ConfigError(f"{source}: nested too deeply to be a parameter file") from None
    for name in [k for k in flat if k in RETIRED]:
        del flat[name]
        if notes is not None:
            notes.append(f"{source}: '{name}' is retired and ignored ({RETIRED[name]})")
    return flat


#: parameters rclpy itself declares or reads, never the monitor's: a params file may set them
ROS_OWN = ("use_sim_time", "start_type_description_service", "qos_overrides.")


def params_file_arguments(argv: list[str]) -> list[str]:
    """Return the ``--params-file`` paths in a process's ROS arguments (``--ros-args ... --``)."""
    out, ros, it = [], False, iter(argv)
    for a in it:
        if a == "--ros-args":
            ros = True
        elif a == "--":
            ros = False
        elif ros and a == "--params-file":
            nxt = next(it, None)
            if nxt is not None:
                out.append(nxt)
    return out


def _names_node(key: str, fqn: str) -> bool:
    """Whether a params-file node key applies to the node ``fqn`` (rcl's rule).

    A key is a fully qualified name (a leading ``/`` implied), in which ``*`` stands
    for one name and ``**`` for any number of them.
    """
    key = key if key.startswith("/") else "/" + key
    pattern = "".join("(?:/[^/]+)*" if part == "**" else "/[^/]+" if part == "*"
                      else "/" + re.escape(part) for part in key.strip("/").split("/"))
    return re.fullmatch(pattern or "/", fqn) is not None


def check_params_file(path: str | Path) -> None:
    """Refuse, in one line, a params file rcl cannot parse.

    rcl itself says it in a traceback at start. Refused: missing, not a file, over
    :data:`MAX_YAML_BYTES`, not UTF-8, bad YAML, or not node keys over mappings that
    reach ``ros__parameters`` (a top-level list, ``ros__parameters: null``, a value
    before ``ros__parameters``). An empty file is rcl's no parameters.
    """
    p = Path(path)
    data = _yaml_safe_load(read_parameter_text(p, "params file"), short(str(p), 80))
    if data is None:
        return

    def reach(node: Any, keys: tuple[str, ...]) -> None:
        where = f"under {shown(': '.join(keys), 50)}" if keys else "at the top level"
        if not isinstance(node, Mapping):
            raise ConfigError(f"params file {short(str(p), 60)}: a {type(node).__name__} "
                              f"{where}, not node keys over ros__parameters (e.g. "
                              "'/**: {ros__parameters: {window_s: 5}}')")
        for key, value in node.items():
            if key != "ros__parameters":
                reach(value, (*keys, str(key)))
            elif not isinstance(value, Mapping):
                raise ConfigError(f"params file {short(str(p), 60)}: ros__parameters {where} "
                                  f"is {shown(value, 20)}, not a mapping of parameters")

    reach(data, ())


#: what ROS 2 lets a qos_overrides parameter name (rclpy.qos_overriding_options)
QOS_VALUES = {"reliability": ("reliable", "best_effort", "system_default"),
              "durability": ("volatile", "transient_local", "system_default"),
              "history": ("keep_last", "keep_all", "system_default")}
QOS_POLICIES = ("reliability", "durability", "history", "depth", "deadline", "lifespan",
                "liveliness", "liveliness_lease_duration", "avoid_ros_namespace_conventions")
#: the policies the node lets qos_overrides set on its inputs (ros.node INPUT_OVERRIDES)
INPUT_POLICIES = ("reliability", "durability", "history", "depth")
MAX_QOS_DEPTH = 1_000_000


def check_qos_overrides(overrides: Mapping[str, Any], inputs: set[str]) -> None:
    """Refuse, in one line, a qos_overrides parameter the node cannot start with, or ignores.

    rclpy raises on a bad value at start, rcl on a bad depth; others are ignored without a
    word: a relative topic name, an entity other than publisher or subscription, a
    policy ROS 2 does not have (the nearest named), one the node does not let its inputs
    override (``inputs``: their fully qualified topics), a value outside its kind.
    """
    import difflib

    for key, value in overrides.items():
        if not key.startswith("qos_overrides."):
            continue
        rest = key[len("qos_overrides."):]
        topic, _, tail = rest.rpartition(".")
        topic, _, entity = topic.rpartition(".")
        policy = tail
        k = short(key, 90)
        if not topic.startswith("/"):
            raise ConfigError(f"parameter '{k}': give the topic fully qualified "
                              "('qos_overrides./ns/state.subscription.depth'), as ROS reads it")
        if entity not in ("subscription", "publisher"):
            raise ConfigError(f"parameter '{k}': '{short(entity, 30)}' is neither "
                              "'subscription' nor 'publisher'")
        if policy not in QOS_POLICIES:
            near = difflib.get_close_matches(policy, QOS_POLICIES, n=1, cutoff=0.6)
            raise ConfigError(f"parameter '{k}': no QoS policy '{short(policy, 30)}'"
                              + (f"; did you mean '{near[0]}'?" if near else ""))
        if entity == "subscription" and topic in inputs and policy not in INPUT_POLICIES:
            raise ConfigError(f"parameter '{k}': the monitor's inputs take "
                              f"{', '.join(INPUT_POLICIES)} from qos_overrides, not {policy}")
        if policy in QOS_VALUES and value not in QOS_VALUES[policy]:
            raise ConfigError(f"parameter '{k}' = {shown(value, 30)}: give one of "
                              f"{', '.join(QOS_VALUES[policy])}")
        if policy == "depth" and not (isinstance(value, int) and not isinstance(value, bool)
                                      and 1 <= value <= MAX_QOS_DEPTH):
            raise ConfigError(f"parameter '{k}' = {shown(value, 30)}: give a whole number "
                              f"from 1 to {MAX_QOS_DEPTH}")


def node_file_keys(path: str | Path, fqn: str) -> set[str]:
    """Read a ROS 2 parameter file strictly for the node ``fqn``; return its wildcard keys.

    The node's half of the file rule: a duplicate key, an alias or bad YAML
    anywhere in the file is a :class:`ConfigError` (rcl would take the last of two
    keys without a word), and so is a file whose only section with the node's name
    is for another namespace (rcl would ignore it without a word). The keys set
    only under wildcard sections, which a launch file shares between nodes, are
    returned so that they can be told apart from those addressed to this node.
    """
    text = read_text_bounded(Path(path))
    data = _yaml_safe_load(text, str(path))
    if not isinstance(data, Mapping):
        return set()
    wild: set[str] = set()
    named: set[str] = set()
    elsewhere = []
    for key, value in data.items():
        if not (isinstance(value, Mapping) and isinstance(value.get("ros__parameters"),
                                                           Mapping)):
            continue
        key_s = str(key)
        keys = set(flatten(value["ros__parameters"]))
        if not _names_node(key_s, fqn):
            if key_s.rstrip("/").split("/")[-1] == fqn.rsplit("/", 1)[-1]:
                elsewhere.append(key_s)
        elif "*" in key_s:
            wild |= keys
        else:
            named |= keys
    if elsewhere and not (wild or named):
        raise ConfigError(f"{shown(str(path))}: section '{shown(elsewhere[0])}' is not for "
                          f"this node, {fqn} (another namespace); key it '/**:' or '{fqn}:'")
    return wild - named


def check_node_overrides(overrides: Mapping[str, Any], wildcard: set[str]) -> dict[str, Any]:
    """Check the parameters rcl gave this node (files, ``-p``) by the replay's rule.

    Returns the monitor's own, validated by :meth:`MonitorConfig.from_flat` (a bad
    type or range is one line naming the parameter). An unknown name is refused,
    with the nearest known one, unless it came only from a ``/**`` section and is
    no near miss of a monitor parameter (a launch file's shared section holds
    other nodes' parameters), or is one of rclpy's own (:data:`ROS_OWN`).

    Raises:
        ConfigError: an unknown parameter, or a value the schema refuses.
    """
    import difflib

    names = [s.name for s in parameter_specs()]
    mine = {k: v for k, v in overrides.items() if k in names}
    for k in overrides:
        if k in mine or k.startswith(ROS_OWN) or k in ROS_OWN or k in RETIRED:
            continue
        near = difflib.get_close_matches(k, names, n=1, cutoff=0.8)
        if k in wildcard and not near:
            continue
        MonitorConfig.from_flat({k: overrides[k]})  # raises: the one unknown-name line
    MonitorConfig.from_flat(mine)
    return mine


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Return nested mappings as one level with dotted keys (``a.b.c``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def load_values(path: str | Path | None, notes: list[str] | None = None) -> dict[str, Any]:
    """Return the flat parameters a ROS 2 parameter file sets ({} without a file).

    Raises:
        ConfigError: file missing or unreadable, bad YAML, a duplicate key.
    """
    if path is None:
        return {}
    p = Path(path)
    flat = params_from_yaml(read_parameter_text(p, "config file"), str(p), notes=notes)
    # a `ros2 param dump` of the node holds rclpy's own parameters too: the node's file,
    # read here as it is there, with those left to ROS (nothing to do without a node)
    ros = sorted(k for k in flat if k in ROS_OWN or k.startswith(ROS_OWN))
    for k in ros:
        del flat[k]
    if ros and notes is not None:
        kinds = sorted({k.split(".")[0] for k in ros})
        notes.append(f"{short(str(p))}: {', '.join(kinds)}: rclpy's own parameters, not the "
                     "monitor's: ignored without a node")
    return flat


def read_parameter_text(p: Path, what: str) -> str:
    """Read a parameter file's text; each way it cannot be one is a line naming ``what``.

    Missing, a folder, not a regular file (a FIFO would block the read), over
    :data:`MAX_YAML_BYTES`, not UTF-8, unreadable. The node's params files and the
    replay's ``--config`` alike.
    """
    name = short(str(p), 80)
    if not p.exists():
        raise ConfigError(f"{what} not found: {name}")
    if p.is_dir():
        raise ConfigError(f"{what} {name} is a folder; give a YAML file")
    if not p.is_file():
        raise ConfigError(f"{what} {name} is not a regular file (a pipe or a device?); give "
                          "a YAML file")
    try:
        return read_text_bounded(p)
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {name} is not UTF-8 text") from None
    except OSError as err:
        raise ConfigError(f"cannot read {what} {name}: {err.strerror}") from None


def read_text_bounded(p: Path, limit: int = MAX_YAML_BYTES) -> str:
    """Read a text file of at most ``limit`` bytes (a bigger one is no parameter file)."""
    with open(p, "rb") as fh:
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise ConfigError(f"{p}: more than {limit} bytes, not a parameter file")
    return data.decode("utf-8")


def load_yaml(path: Path, source: str | None = None) -> Any:
    """Read a YAML file (a bag's metadata) with the parameter files' safe loader.

    ``source`` names it in errors (default: the path).
    """
    return _yaml_safe_load(read_text_bounded(Path(path)), source or str(path))


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
                notes: list[str] | None = None) -> MonitorConfig:
    """Read a ROS 2 parameter file into a :class:`MonitorConfig` (no ROS needed).

    Args:
        path: the YAML file; ``None`` gives the defaults.
        overrides: flat parameters applied after the file (command-line options;
            None values are ignored).
        notes: a list that receives remarks worth a line (an empty file).

    Raises:
        ConfigError: file missing or unreadable, bad YAML, a duplicate key, an
            unknown parameter, a bad value.
    """
    values = load_values(path, notes)
    if overrides:
        values.update({k: v for k, v in overrides.items() if v is not None})
    return MonitorConfig.from_flat(values)


def config_to_yaml(config: MonitorConfig, node_name: str = WILDCARD) -> str:
    """Return the ROS 2 parameter file for ``config`` (inf written as YAML's .inf).

    Keyed ``/**`` by default: any node name and namespace reads it, and so does
    ``falm replay --config``.
    """
    import yaml

    flat = config.to_flat()
    return yaml.safe_dump({node_name: {"ros__parameters": flat}}, sort_keys=False)


def documented_yaml(config: MonitorConfig | None = None, node_name: str = WILDCARD,
                    header: str = "") -> str:
    """Return a parameter file with every parameter, each under its one-line description.

    ``config/monitor.yaml`` is this with the defaults (``python -m falm_monitor.config``
    writes it), so a user sees every parameter, its unit and range.
    """
    import yaml

    config = config or MonitorConfig()
    flat = config.to_flat()
    lines = [header.rstrip("\n")] if header else []
    lines += [f"{node_name}:", "  ros__parameters:"]
    for spec in parameter_specs():
        lines.append(f"    # {spec.describe()}")
        value = yaml.safe_dump({spec.name: flat[spec.name]}, default_flow_style=True,
                               width=1000).strip()
        lines.append(f"    {value[1:-1]}")
    return "\n".join(lines) + "\n"


HEADER = """# falm_monitor parameters (ROS 2 parameter file; also read by `falm replay`).
# Every parameter of the schema (falm_monitor/config/schema.py) with its default; this
# file is written by `python -m falm_monitor.config config/monitor.yaml`.
# Weights: divide each component by its tracking tolerance, so that ||dX|| = 1
# means 'at tolerance'; amplitude_floor and amplitude_limit are in those units."""


