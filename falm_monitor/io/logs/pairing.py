"""Which topics of a log to compare when none are given: the pairing rule.

A first run on a real bag names no topics, and no real bag has topics called
``state`` and ``reference``. The candidates are the topics of types the monitor
reads (not TFMessage, which needs a child frame, nor /tf and /tf_static), with
messages. A pair (state, reference) is scored by its names: a reference is what
the state is judged against (ground truth, motion capture, a localisation, a
setpoint or plan), a state is an estimate (odometry, an EKF's output).

* One candidate pair, or one pair scoring above every other: it is replayed, and
  the replay says which it took (a note on the terminal, in ``warnings``).
* Otherwise the replay refuses in one line naming the best pairing as a command
  (``--list`` shows all topics).

The components compared are those both types carry (a PoseStamped pair compares
position and attitude), unless the configuration names them.
"""

from __future__ import annotations

import re

from ...interfaces import COMPONENTS, TYPES

#: words in a topic name that make it a reference (ground truth, plan) or a state
REFERENCE_WORDS = ("ground_truth", "groundtruth", "truth", "gt", "vicon", "mocap", "optitrack",
                   "reference", "ref", "setpoint", "target", "desired", "cmd", "plan",
                   "amcl", "localization", "localisation", "map_pose", "leica")
STATE_WORDS = ("odom", "odometry", "estimate", "est", "ekf", "ukf", "filtered", "state",
               "vio", "vo", "slam", "fused", "nav")


def _words(topic: str) -> set[str]:
    return set(re.split(r"[^a-z0-9]+", topic.lower())) - {""}


def _score(topic: str, words: tuple[str, ...]) -> int:
    w = _words(topic)
    low = topic.lower()
    return sum(1 for k in words if k in w or ("_" in k and k in low))


def candidates(topics: dict) -> list[str]:
    """Return the topics a pairing may use: readable types, with messages, not TF."""
    return sorted(t for t, info in topics.items()
                  if getattr(info, "msgtype", None) in TYPES
                  and info.msgtype != "tf2_msgs/msg/TFMessage"
                  and t not in ("/tf", "/tf_static") and info.count)


def shared_components(state_type: str, reference_type: str) -> list[str]:
    """Return the components both types carry, in the schema's order."""
    both = TYPES[state_type].provides & TYPES[reference_type].provides
    return [c for c in COMPONENTS if c in both]


def pairings(topics: dict) -> list[tuple[int, str, str]]:
    """Return (score, state, reference) of every usable pair, best first."""
    cands = candidates(topics)
    out = []
    for s in cands:
        for r in cands:
            if s == r or not shared_components(topics[s].msgtype, topics[r].msgtype):
                continue
            score = (_score(r, REFERENCE_WORDS) - _score(s, REFERENCE_WORDS)
                     + _score(s, STATE_WORDS) - _score(r, STATE_WORDS))
            out.append((score, s, r))
    return sorted(out, key=lambda x: (-x[0], x[1], x[2]))


def choose(topics: dict) -> tuple[str, str] | None:
    """Return the one obvious pairing (module docstring), or None when none is clear."""
    ranked = pairings(topics)
    if not ranked:
        return None
    if len(ranked) == 2 and ranked[0][0] > ranked[1][0]:  # two topics: the names decide
        return ranked[0][1], ranked[0][2]
    if len(ranked) > 2 and ranked[0][0] > 0 and ranked[0][0] > ranked[1][0]:
        return ranked[0][1], ranked[0][2]
    return None


__all__ = ["candidates", "choose", "pairings", "shared_components"]
