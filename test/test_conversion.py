"""The conversion rule: the node's scalar ``convert`` == the replay's ``convert_batch``.

Hypothesis draws messages of every supported type with NaN, inf and huge values
in every field, zero and non-finite quaternions, and every NavSatFix status; the
two forms must keep the same messages, give the same fields, and reject the rest
with the same reason. A non-finite quaternion element is rejected, never read as
the identity; NavSatFix STATUS_UNKNOWN (-2, "not set") is a fix on both paths; a
message whose every compared element is NaN is 'unset', not blamed on one component.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from parity import contract
from props import examples

from falm_monitor.adapters.cdr import FrameTable
from falm_monitor.adapters.fields import Fields
from falm_monitor.config import MonitorConfig
from falm_monitor.core.conversion import EnuOrigin, FieldArrays, RoleSpec, convert, convert_batch
from falm_monitor.interfaces import MESSAGE_TYPES, TYPES

BAD = [math.nan, math.inf, -math.inf, 1e308, 0.0]
SEEN: Counter = Counter()


def value():
    return st.one_of(st.floats(-100.0, 100.0), st.sampled_from(BAD))


@st.composite
def messages(draw):
    """A type, components it provides, and a batch of messages with bad values in them."""
    msgtype = draw(st.sampled_from([m for m in MESSAGE_TYPES
                                    if m != "tf2_msgs/msg/TFMessage"]))
    provides = sorted(TYPES[msgtype].provides)
    comps = draw(st.lists(st.sampled_from(provides), min_size=1, max_size=len(provides),
                          unique=True))
    n = draw(st.integers(1, 12))
    rows = []
    # a whole message of NaN now and then: nothing set (rule 4, 'unset')
    unset = draw(st.floats(0.0, 0.6))
    for _ in range(n):
        blank = draw(st.floats(0.0, 1.0)) < unset

        def vec(k, blank=blank):
            if blank:
                return (math.nan,) * k
            return tuple(draw(value()) for _ in range(k)) if draw(st.booleans()) else \
                tuple(draw(st.floats(-10.0, 10.0)) for _ in range(k))
        quat = (math.nan,) * 4 if blank else draw(st.one_of(
            st.just((0.0, 0.0, 0.0, 1.0)), st.just((0.0, 0.0, 0.0, 0.0)),
            st.tuples(value(), value(), value(), value())))
        rows.append(dict(t=draw(st.one_of(st.floats(1.0, 1e4), st.sampled_from(BAD[:3]))),
                         pos=vec(3), vel=vec(3), quat=quat, rate=vec(3), arr=vec(1),
                         status=draw(st.sampled_from([-2, -1, 0, 1, 2]))))
    return msgtype, comps, rows


@settings(max_examples=examples(400), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=messages(), header=st.booleans())
def test_scalar_convert_equals_convert_batch_on_bad_input(m, header):
    msgtype, comps, rows = m
    if msgtype == "sensor_msgs/msg/NavSatFix":
        comps = ["position"]
    cfg = MonitorConfig(components=comps, state_type=msgtype,
                        time_source="header" if header else "receive")
    spec = RoleSpec.of(cfg, "state")
    n = len(rows)
    fa = FieldArrays(np.arange(n, dtype=np.int64), np.array([r["t"] for r in rows]),
                     np.ones(n, bool), *(np.array([r[k] for r in rows], dtype=float)
                                         for k in ("pos", "vel", "quat", "rate", "arr")),
                     recv=np.arange(n) * 0.1 + 5.0, frame=np.zeros(n, np.int32),
                     child=np.zeros(n, np.int32),
                     status=np.array([r["status"] for r in rows], np.int8))
    table = FrameTable()
    table.code("map")
    good, idx, why = convert_batch(fa, spec, EnuOrigin(), table)
    origin = EnuOrigin()
    kept, reasons = [], Counter()
    for k, r in enumerate(rows):
        f = Fields(r["t"], r["pos"], r["vel"], r["quat"], r["rate"], r["arr"], frame="map",
                   status=r["status"])
        out, reason = convert(f, float(fa.recv[k]), spec, origin)
        if out is None:
            reasons[reason] += 1
        else:
            kept.append((k, out))
    assert [k for k, _ in kept] == idx.tolist()
    assert +reasons == +why
    for j, (_, f) in enumerate(kept):
        assert f.t == good.t[j]
        for name in ("pos", "vel", "quat", "rate"):
            a = getattr(f, name)
            if a is not None and getattr(good, name) is not None and (
                    name != "quat" or spec.needs_quat):
                # rounding is relative to the vector's size (1e308 components are drawn)
                scale = max(1.0, float(np.max(np.abs(a), where=np.isfinite(a), initial=0.0)))
                contract("convert").check(np.asarray(a) / scale, getattr(good, name)[j] / scale,
                                          name)
    for reason in reasons:
        SEEN[reason] += 1
    SEEN["kept"] += bool(kept)
    if msgtype == "sensor_msgs/msg/NavSatFix":
        SEEN["status_unknown_kept"] += any(rows[k]["status"] == -2 for k, _ in kept)


def test_non_finite_quaternion_elements_are_rejected_on_both_paths():
    cfg = MonitorConfig(components=["position", "attitude"],
                        state_type="geometry_msgs/msg/PoseStamped")
    spec = RoleSpec.of(cfg, "state")
    quats = [(math.nan, math.nan, math.nan, 1.0), (math.inf, 0.0, 0.0, 1.0),
             (0.0, 0.0, 0.0, 1.0)]
    n = len(quats)
    fa = FieldArrays(np.arange(n), np.full(n, 1.0), np.ones(n, bool), np.zeros((n, 3)),
                     None, np.array(quats), recv=np.zeros(n), frame=np.zeros(n, np.int32))
    good, idx, why = convert_batch(fa, spec, EnuOrigin(), FrameTable())
    assert idx.tolist() == [2] and why == Counter({"quaternion": 2})
    for q in quats[:2]:
        assert convert(Fields(1.0, (0, 0, 0), None, q), 0.0, spec, EnuOrigin()) == (
            None, "quaternion")


def test_a_twist_that_overflows_in_rotation_is_rejected_on_both_paths():
    """Finite, but so large that rotating it into the pose frame overflows: 'velocity'."""
    cfg = MonitorConfig(components=["velocity"], state_type="nav_msgs/msg/Odometry")
    spec = RoleSpec.of(cfg, "state")
    q = (0.0, 1.0, 0.0, 0.0)                     # half turn about y: 2 q x v overflows
    vels = [(0.0, 0.0, 1e308), (0.0, 0.0, 1.0)]
    n = len(vels)
    fa = FieldArrays(np.arange(n), np.full(n, 1.0), np.ones(n, bool), np.zeros((n, 3)),
                     np.array(vels), np.array([q] * n), recv=np.zeros(n),
                     frame=np.zeros(n, np.int32))
    good, idx, why = convert_batch(fa, spec, EnuOrigin(), FrameTable())
    assert idx.tolist() == [1] and why == Counter({"velocity": 1})
    np.testing.assert_allclose(good.vel[0], (0.0, 0.0, -1.0), atol=1e-15)
    assert convert(Fields(1.0, (0, 0, 0), vels[0], q), 0.0, spec, EnuOrigin()) == (
        None, "velocity")


def test_generated_inputs_hit_every_check():
    """The property test above met each rejection and each kept case (runs after it)."""
    for name in ("stamp", "unset", "quaternion", "position", "velocity", "angular_rate",
                 "no_fix", "kept", "status_unknown_kept"):
        assert SEEN[name] > 0, name


@pytest.mark.parametrize("nsec", [999_999_999, 1_000_000_000, 1_500_000_000, 2**32 - 1])
def test_a_nanosec_of_a_second_or_more_is_no_time_on_every_path(nsec):
    """builtin_interfaces/Time's nanosec < 1e9: a stamp with more is malformed, and is
    rejected and counted (bad_state, reason 'stamp') on the streaming and the block path,
    never read as a time seconds later; from a message object too."""
    from rosbags.typesys import Stores, get_typestore

    from falm_monitor.adapters import CdrExtractor, fields_from_msg
    from falm_monitor.config import MonitorConfig
    from falm_monitor.core.pipeline import MonitorPipeline

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=100,
                                                                           nanosec=nsec),
                                   frame_id="map")
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=1, y=0, z=0),
                                         orientation=T["geometry_msgs/msg/Quaternion"](
                                             x=0, y=0, z=0, w=1)), covariance=np.zeros(36))
    tw = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                           angular=T["geometry_msgs/msg/Vector3"](x=0, y=0,
                                                                                  z=0)),
        covariance=np.zeros(36))
    msg = T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id="base", pose=pose, twist=tw)
    raw = bytes(ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
    ext = CdrExtractor("nav_msgs/msg/Odometry")
    one = ext.extract_one(raw).t
    block = ext.extract([raw, raw])["t"]
    obj = fields_from_msg(msg, "nav_msgs/msg/Odometry").t
    if nsec < 1_000_000_000:
        assert one == block[0] == obj == pytest.approx(100 + nsec * 1e-9)
        return
    assert math.isnan(one) and np.isnan(block).all() and math.isnan(obj)
    pipe = MonitorPipeline(MonitorConfig())
    pipe.on_reference_raw(raw, 100.0)
    pipe.on_state_raw(raw, 100.0)
    c = pipe.state.counters.as_dict()
    assert c["bad_state_reasons"] == {"stamp": 1} and c["bad_reference_reasons"] == {"stamp": 1}
    assert c["samples"] == 0
