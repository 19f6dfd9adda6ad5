"""Which topics of a log play which role: the plan a replay reads by.

:func:`resolve` takes a source's topic table (:class:`~.source.LogSource`) and the
monitor's configuration, and returns the configuration with the log's types and
the :class:`~.source.Plan`: the state and reference topics (a relative name
matches any namespace), the transform and phase topics. What cannot be compared
is refused here, in one line with the log's topics listed, before anything is
read. A bag's rule (:func:`resolve_bag`): its types unless the configuration
sets them, the pairing rule (:mod:`.pairing`) when no topic is named; a ULog's
(:func:`resolve_ulog`): its topics by the compared components (:data:`.ulog.PAIRS`),
read as Odometry in PX4's local frame.

The sources know nothing of the configuration: this module and the adapter
stage (:mod:`.extract`) are where the monitor's settings meet a log.
"""

from __future__ import annotations

from collections.abc import Callable

from ...adapters.fields import TF_MESSAGE
from ...config import ConfigError, MonitorConfig
from ...errors import InputError
from ...interfaces import TYPES
from . import pairing
from .source import TF_TOPICS, LogSource, Plan, has_topic, match_topic, topic_listing
from .ulog import PAIRS, group_of


def resolve(src: LogSource, config: MonitorConfig, explicit: set[str]
            ) -> tuple[MonitorConfig, Plan]:
    """Find the state and reference topics and types; refuse what cannot be compared.

    ``explicit`` names the parameters the user set (file or command line).

    Raises:
        InputError: a topic absent (the log's topics listed), the same topic
            twice, an unsupported type, a topic with no messages.
    """
    return RESOLVERS.get(src.kind, resolve_bag)(src, config, explicit)


def resolve_bag(src, config: MonitorConfig, explicit: set[str]
                ) -> tuple[MonitorConfig, Plan]:
    """:func:`resolve` of a bag (rosbag2, mcap, ROS 1).

    ``explicit`` names the parameters the user set (file or command line): a type
    set there must match the log; otherwise the log's type is used. No topic given
    and none by the default names: the pairing rule (:mod:`.pairing`).

    Raises:
        InputError: a topic absent (the log's topics listed), the same topic twice
            (but one TF topic read as two child frames), an unsupported type, a
            serialization that is not CDR, a topic with no messages.
    """
    topics = src.topics
    if topics and not any(i.count for i in topics.values()) and not any(src.claimed.values()):
        raise InputError(f"{src.path}: the log is empty: its {len(topics)} topic(s) hold no "
                         "message")
    config, notes = _pair_when_unnamed(src, config, explicit)
    names = {}
    values = {}
    for role in ("state", "reference"):
        name = match_topic(topics, getattr(config, f"{role}_topic"), role)
        info = topics[name]
        key = f"{role}_type"
        if key in explicit and info.msgtype != getattr(config, key):
            raise InputError(f"{role} topic '{name}' has type {info.msgtype}, but the "
                             f"configuration expects {getattr(config, key)} (set {key}, or "
                             f"--{role}-type)")
        if info.serialization not in ("cdr", "ros1"):
            raise InputError(f"{role} topic '{name}' has serialization format "
                             f"'{info.serialization}'; only cdr (and ROS 1 bags) are supported")
        if info.msgtype not in TYPES:
            raise InputError(f"{role} topic '{name}' has type {info.msgtype}, which the "
                             "monitor cannot read (the supported types: falm replay --help; "
                             "which topics can be used: --list)")
        if not info.count:
            claimed = src.claimed.get(name, 0)
            if claimed:
                raise InputError(f"{src.path}: metadata claims {claimed} messages on {role} "
                                 f"topic '{name}', but none could be read (truncated or "
                                 "corrupted?)")
            raise InputError(f"{role} topic '{name}' has no messages in the log")
        names[role] = name
        values[key] = info.msgtype
    if names["state"] == names["reference"] and not _two_children(config, values):
        raise InputError(f"state and reference are the same topic '{names['state']}': dX would "
                         "be zero; give two topics (--list shows them)" + (
                             ", or two child frames (--state-tf-child, --reference-tf-child)"
                             if values["state_type"] == TF_MESSAGE else ""))
    try:
        config = config.with_values(**values)
    except ConfigError as err:
        raise InputError(f"the log's types do not fit the configuration: {err}") from None
    tf = tuple(t for t in TF_TOPICS if t in topics and topics[t].msgtype ==
               "tf2_msgs/msg/TFMessage" and t not in names.values())
    phase = match_topic(topics, config.phase_topic, "phase") if config.phase_topic else ""
    if phase and config.estimator.phase_floors:  # phases named by their text: a String topic
        try:
            config = config.with_values(phase_type=topics[phase].msgtype)
        except ConfigError as err:
            raise InputError(f"the log's phase topic '{phase}': {err}") from None
    return config, Plan(names["state"], names["reference"], tf, phase, notes)


def _two_children(config: MonitorConfig, values: dict) -> bool:
    """One TF topic compared with itself: fine when the two roles read two child frames."""
    return (values["state_type"] == TF_MESSAGE and config.state_tf_child != ""
            and config.reference_tf_child not in ("", config.state_tf_child))


def _pair_when_unnamed(src, config: MonitorConfig, explicit: set[str]
                       ) -> tuple[MonitorConfig, tuple[str, ...]]:
    """No topic given and none by the default names: the pairing rule (:mod:`.pairing`).

    Returns the configuration with the chosen pair, and the note that says so.
    """
    topics = src.topics
    if {"state_topic", "reference_topic"} & set(explicit) or any(
            has_topic(topics, getattr(config, f"{r}_topic")) for r in ("state", "reference")):
        return config, ()
    chosen = pairing.choose(topics)
    if chosen is None:
        ranked = pairing.pairings(topics)
        if not ranked:
            if topics and not any(i.msgtype in TYPES for i in topics.values()):
                raise InputError(f"no topics given, and none of the {len(topics)} topics has a "
                                 f"type the monitor reads: {topic_listing(topics, 75)} "
                                 "(falm replay --help)")
            return config, ()  # one readable topic, no pair: the usual refusal names them
        _, s, r = ranked[0]
        raise InputError(f"no topics given, and several pairings are possible; e.g. "
                         f"--state-topic {s} --reference-topic {r} (--list shows all)")
    s, r = chosen
    values = {"state_topic": s, "reference_topic": r}
    if "components" not in explicit:
        values["components"] = pairing.shared_components(topics[s].msgtype, topics[r].msgtype)
        if "weights" in explicit and len(config.weights) != 1:
            values.pop("components")
    comps = ",".join(values.get("components", config.components))
    others = [f"{a} / {b}" for score, a, b in pairing.pairings(topics)[1:]
              if score > 0 and {a, b} != {s, r}][:2]
    note = (f"no topics given: comparing {s} (state) with {r} (reference), the likely "
            f"pairing; components {comps}" + (
                f"; also possible (state / reference): {'; '.join(others)}" if others else ""))
    try:
        return config.with_values(**values), (note,)
    except ConfigError as err:
        raise InputError(f"the likely pairing {s} / {r} does not fit the configuration: {err}"
                         ) from None


def resolve_ulog(src, config: MonitorConfig, explicit: set[str]
                 ) -> tuple[MonitorConfig, Plan]:
    """:func:`resolve` of a ULog: the topics by the components unless given; as Odometry."""
    if config.phase_topic:
        raise InputError(f"phase_topic '{config.phase_topic}' is set, but a ULog log has "
                         "no ROS topics to take guidance phases from; leave phase_topic "
                         "empty for ULog logs")
    st, rf = ulog_topics(config, explicit)
    st, rf = (match_topic(src.topics, st, "state", "ULog"),
              match_topic(src.topics, rf, "reference", "ULog"))
    if st == rf:
        raise InputError(f"state and reference are the same ULog topic '{st}'")
    # a ULog topic reads like an Odometry whose velocity is in the pose frame (NED)
    config = config.with_values(state_type="nav_msgs/msg/Odometry",
                                reference_type="nav_msgs/msg/Odometry",
                                twist_frame="header")
    return config, Plan(st, rf)


def ulog_topics(config: MonitorConfig, explicit: set[str]) -> tuple[str, str]:
    """Return the state and reference topics of a ULog replay (default: by components)."""
    st, rf, _ = PAIRS[group_of(list(config.components))]
    return (config.state_topic if "state_topic" in explicit else st,
            config.reference_topic if "reference_topic" in explicit else rf)


#: a source's ``kind`` -> its rule (anything else is a bag: :func:`resolve_bag`)
RESOLVERS: dict[str, Callable[..., tuple[MonitorConfig, Plan]]] = {"ulog": resolve_ulog}

__all__ = ["RESOLVERS", "resolve", "resolve_bag", "resolve_ulog", "ulog_topics"]
