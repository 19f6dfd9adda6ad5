"""The command-line options ``falm replay`` and ``falm fleet`` share.

What is written, and the configuration (a parameter file, then overrides: topics,
types, tolerances, ``--set NAME=VALUE``), parsed apart from the commands (evo's
split of parsers and command logic).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .config import ConfigError, MonitorConfig, load_values, params_from_yaml, shown
from .config.schema import RETIRED, parameter_specs
from .interfaces import COMPONENTS, MESSAGE_TYPES, AlignMode, FramePolicy, TimeSource, values_of


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default when it has one worth showing (not None, not False)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


def add_output_arguments(p: argparse.ArgumentParser) -> None:
    """Add the options of what is written (shared with ``falm fleet``)."""
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results of an earlier run in --out")
    p.add_argument("--write-bag", action="store_true",
                   help="also write the monitor's output topics as an mcap bag")
    p.add_argument("--fail-on-alarm", action="store_true",
                   help="exit 1 when any log raised the alarm (CI gating)")
    p.add_argument("--junit", type=Path, metavar="FILE",
                   help="write JUnit XML, one test case per log")
    p.add_argument("--quiet", action="store_true", help="no tables, no progress bar")


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """Add the configuration options: a file, then overrides (shared with ``falm fleet``)."""
    p.add_argument("--config", type=Path,
                   help="ROS 2 parameter file (e.g. config/monitor.yaml); without it every "
                        "parameter has the default of config/monitor.yaml")
    p.add_argument("--state-topic", help="state topic (overrides the config)")
    p.add_argument("--reference-topic", help="reference topic (overrides the config)")
    p.add_argument("--state-type", choices=MESSAGE_TYPES, metavar="TYPE",
                   help="state message type (default: the type in the log), one of the "
                        "supported: " + ", ".join(MESSAGE_TYPES))
    p.add_argument("--reference-type", choices=MESSAGE_TYPES, metavar="TYPE",
                   help="reference message type (default: the type in the log)")
    p.add_argument("--state-tf-child", help="child frame of a tf2_msgs/TFMessage state topic")
    p.add_argument("--reference-tf-child",
                   help="child frame of a tf2_msgs/TFMessage reference topic")
    p.add_argument("--components", help=f"comma-separated, in order: {', '.join(COMPONENTS)}")
    p.add_argument("--tolerance", metavar="C=TOL,...",
                   help="tracking tolerance per component, e.g. position=0.5,velocity=0.2: "
                        "sets weights = 1/tolerance (so ||dX|| = 1 at tolerance) and, without "
                        "--components, the components")
    p.add_argument("--amplitude-floor", type=float, metavar="X",
                   help="||dX|| at or below this never alarms (dX units)")
    p.add_argument("--time-base", choices=values_of(TimeSource),
                   help="sample time: header stamps (what the node sees) or bag receive time "
                        "(default: the config's time_source, header)")
    p.add_argument("--time-offset", type=float, metavar="SECONDS",
                   help="added to every state stamp (a state stamped from 0 against a "
                        "reference in epoch time)")
    p.add_argument("--frame-policy", choices=values_of(FramePolicy),
                   help="check: refuse different frames nothing relates; ignore: compare as "
                        "they are (default: check)")
    p.add_argument("--target-frame", help="frame in which dX is formed, via the log's TF")
    p.add_argument("--align", choices=values_of(AlignMode),
                   help="fit the state onto the reference first (estimate vs ground truth)")
    p.add_argument("--align-s", type=float, metavar="SECONDS",
                   help="seconds from the start used to fit --align (default 0: the whole run)")
    p.add_argument("--planar", action="store_true", default=None,
                   help="compare x, y, heading only (wheeled robots)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set any parameter of config/monitor.yaml (e.g. reference_wait_s=3, "
                        "window_s=10, components=[position]); checked like the file; "
                        "repeatable, after --config and the options above")


def _tolerances(text: str, components: list[str] | None) -> tuple[list[str], list[float]]:
    tol: dict[str, float] = {}
    for part in text.split(","):
        name, sep, val = part.partition("=")
        name = name.strip()
        try:
            v = float(val)
        except ValueError:
            v = float("nan")
        if not sep or name not in COMPONENTS or not v > 0 or v == float("inf"):
            raise ConfigError(f"--tolerance: '{part.strip()}' is not COMPONENT=TOLERANCE with a "
                              f"component of {', '.join(COMPONENTS)} and a tolerance > 0")
        if name in tol:
            raise ConfigError(f"--tolerance: {name} is given twice ({tol[name]:g} and {v:g}); "
                              "give each component once")
        tol[name] = v
    comps = components or list(tol)
    unused = [c for c in tol if c not in comps]
    if unused:  # never dropped without a word: the user meant it compared, or not given
        raise ConfigError(f"--tolerance names {', '.join(unused)}, which --components "
                          f"({','.join(comps)}) leaves out: add it there or drop its tolerance")
    missing = [c for c in comps if c not in tol]
    if missing:
        raise ConfigError(f"--tolerance: no tolerance for {', '.join(missing)}")
    return comps, [1.0 / tol[c] for c in comps]


def overrides_of(args: argparse.Namespace) -> dict:
    """Return the flat parameters the command line sets."""
    o = {"state_topic": args.state_topic, "reference_topic": args.reference_topic,
         "state_type": args.state_type, "reference_type": args.reference_type,
         "state_tf_child": args.state_tf_child, "reference_tf_child": args.reference_tf_child,
         "time_source": args.time_base, "state_time_offset_s": args.time_offset,
         "frame_policy": args.frame_policy, "target_frame": args.target_frame,
         "align": args.align, "align_s": args.align_s, "planar": args.planar,
         "amplitude_floor": args.amplitude_floor}
    comps = [c.strip() for c in args.components.split(",")] if args.components else None
    if args.tolerance:
        comps, weights = _tolerances(args.tolerance, comps)
        o["weights"] = weights
    o["components"] = comps
    return {k: v for k, v in o.items() if v is not None}


def settings_of(items: Sequence[str]) -> dict:
    """Return the parameters of ``--set NAME=VALUE`` options (values read as YAML scalars)."""
    out: dict = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"--set {shown(item)}: give NAME=VALUE, e.g. --set "
                              "reference_wait_s=3")
        if name in out:
            raise ConfigError(f"--set: parameter '{name}' is given twice")
        if name in RETIRED:  # a file's is dropped with a note; one set here is refused
            MonitorConfig.from_flat({name: text})
        if not text.strip() and name in _STRINGS:  # --set phase_topic= : the empty string
            out[name] = ""
            continue
        got = params_from_yaml(f"{name}: {text}", f"--set {name}")
        if set(got) != {name}:  # a mapping ({a: 1}) flattens to other names
            raise ConfigError(f"--set {name}={shown(text.strip())}: give one value (a number, "
                              "a word or a [list]), not a mapping")
        out[name] = got[name]
    return out


#: the string parameters (an empty --set value is the empty string, not YAML's null)
_STRINGS = frozenset(s.name for s in parameter_specs() if s.type is str)


def config_of(args: argparse.Namespace) -> tuple[MonitorConfig, frozenset]:
    """Return the configuration the options give, and the parameters they set."""
    notes: list[str] = []
    values = load_values(args.config, notes)
    values.update(overrides_of(args))
    values.update(settings_of(getattr(args, "set", None) or ()))
    for n in notes:
        print(f"falm: note: {n}", file=sys.stderr)
    return MonitorConfig.from_flat(values), frozenset(values)
