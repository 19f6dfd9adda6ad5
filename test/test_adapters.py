"""Message adapters on rosbags message objects (same field names as rclpy's)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from bagtools import TS2
from hypothesis import given, settings
from hypothesis import strategies as st
from parity import contract
from props import examples
from rosbags.typesys import Stores, get_typestore

from falm_monitor.adapters import (
    FLOAT64_ARRAY,
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    TWIST_STAMPED,
    AdapterError,
    CdrExtractor,
    Perturbation,
    attitude_error,
    attitude_error_batch,
    fields_from_msg,
    slerp,
    slerp_batch,
)
from falm_monitor.config import ConfigError, MonitorConfig
from falm_monitor.io.logs.simbags import OdometryEncoder

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types


def header(t, frame="map"):
    sec = int(math.floor(t))
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))),
        frame_id=frame)


def pose(p, q):
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def twist(v, w):
    V = T["geometry_msgs/msg/Vector3"]
    return T["geometry_msgs/msg/Twist"](linear=V(x=v[0], y=v[1], z=v[2]),
                                        angular=V(x=w[0], y=w[1], z=w[2]))


def make(msgtype, t, p=(1.0, 2.0, 3.0), q=(0.0, 0.0, 0.0, 1.0), v=(4.0, 5.0, 6.0),
         w=(0.1, 0.2, 0.3), frame="map", child="base_link", data=(1.0, 2.0, 3.0)):
    if msgtype == ODOMETRY:
        return T[ODOMETRY](
            header=header(t, frame), child_frame_id=child,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(p, q),
                                                          covariance=np.arange(36.0)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(v, w),
                                                            covariance=np.arange(36.0)))
    if msgtype == POSE_STAMPED:
        return T[POSE_STAMPED](header=header(t, frame), pose=pose(p, q))
    if msgtype == POSE_COV_STAMPED:
        return T[POSE_COV_STAMPED](
            header=header(t, frame),
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(p, q),
                                                          covariance=np.zeros(36)))
    if msgtype == TWIST_STAMPED:
        return T[TWIST_STAMPED](header=header(t, frame), twist=twist(v, w))
    M = T["std_msgs/msg/MultiArrayLayout"]
    D = T["std_msgs/msg/MultiArrayDimension"]
    return T[FLOAT64_ARRAY](layout=M(dim=[D(label="x", size=len(data), stride=1)],
                                     data_offset=0), data=np.array(data, dtype=float))


@pytest.mark.parametrize("msgtype", [ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TWIST_STAMPED,
                                     FLOAT64_ARRAY])
def test_fields_from_message_objects(msgtype):
    q = (0.1, 0.2, 0.3, math.sqrt(1 - 0.14))
    f = fields_from_msg(make(msgtype, 12.25, q=q), msgtype, indices=(2, 0))
    if msgtype == FLOAT64_ARRAY:
        assert f.t is None and f.arr == (3.0, 1.0)
        return
    assert f.t == pytest.approx(12.25, abs=1e-9)
    if msgtype in (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED):
        assert f.pos == (1.0, 2.0, 3.0) and f.quat == pytest.approx(q)
    if msgtype in (ODOMETRY, TWIST_STAMPED):
        assert f.vel == (4.0, 5.0, 6.0) and f.rate == (0.1, 0.2, 0.3)


@pytest.mark.parametrize("msgtype", [ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TWIST_STAMPED,
                                     FLOAT64_ARRAY])
@pytest.mark.parametrize("little", [True, False])
def test_cdr_extraction_equals_full_deserialisation(msgtype, little):
    rng = np.random.default_rng(0)
    msgs, raws = [], []
    for k in range(60):
        # frame ids of several lengths: several CDR layouts in one batch
        frame = "m" * int(rng.integers(0, 9))
        child = "c" * int(rng.integers(0, 5))
        q = rng.normal(size=4)
        m = make(msgtype, 1e9 + k * 0.37, p=rng.normal(size=3), q=q / np.linalg.norm(q),
                 v=rng.normal(size=3), w=rng.normal(size=3), frame=frame, child=child,
                 data=rng.normal(size=5))
        msgs.append(m)
        raws.append(bytes(TS.serialize_cdr(m, msgtype, little_endian=little)))
    ext = CdrExtractor(msgtype, indices=(4, 1))
    out = ext.extract(raws)
    assert out["ok"].all()
    for k in range(len(msgs)):
        back = TS.deserialize_cdr(raws[k], msgtype)
        f = fields_from_msg(back, msgtype, (4, 1))
        if f.t is not None:
            assert out["t"][k] == f.t
        for name in ("pos", "vel", "quat", "rate", "arr"):
            v = getattr(f, name)
            if v is not None:
                np.testing.assert_array_equal(out[name][k], v)


def test_cdr_extraction_marks_malformed_messages():
    good = bytes(TS.serialize_cdr(make(ODOMETRY, 5.0), ODOMETRY))
    bad = [b"", good[:40], b"\x07\x07" + good[2:], good[:-300]]
    out = CdrExtractor(ODOMETRY).extract([good, *bad])
    assert out["ok"].tolist() == [True, False, False, False, False]


def test_handwritten_odometry_encoder_matches_rosbags():
    enc = OdometryEncoder("moon", "lander")
    raw = enc.encode(1234.5678, (1.0, 2.0, 3.0), (0.0, 0.6, 0.0, 0.8), (4.0, 5.0, 6.0),
                     (7.0, 8.0, 9.0))
    m = TS.deserialize_cdr(raw, ODOMETRY)
    assert m.header.frame_id == "moon" and m.child_frame_id == "lander"
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1234, 567800000)
    assert m.pose.pose.orientation.y == 0.6 and m.twist.twist.angular.z == 9.0
    assert raw == bytes(TS.serialize_cdr(m, ODOMETRY))  # byte for byte


def test_attitude_error_is_rotation_vector_and_wraps():
    def q_axis(axis, angle):
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        return (*(a * math.sin(angle / 2)), math.cos(angle / 2))

    e = attitude_error(q_axis([0, 0, 1], 0.3), q_axis([0, 0, 1], 0.5))
    assert e == pytest.approx((0.0, 0.0, 0.2), abs=1e-12)
    # across +-pi: 179 deg vs -179 deg is 2 deg, not 358
    e = attitude_error(q_axis([1, 0, 0], math.radians(179)), q_axis([1, 0, 0], math.radians(-179)))
    assert np.linalg.norm(e) == pytest.approx(math.radians(2), abs=1e-9)
    # q and -q: one rotation
    q = q_axis([1, 2, 3], 1.0)
    assert np.linalg.norm(attitude_error(q, tuple(-c for c in q))) == pytest.approx(0, abs=1e-12)
    qs = np.array([q_axis(np.random.default_rng(i).normal(size=3), i * 0.7) for i in range(20)])
    qr = np.roll(qs, 1, axis=0)
    contract("attitude_error").check(attitude_error_batch(qr, qs),
                                     [attitude_error(a, b) for a, b in zip(qr, qs)])


def test_slerp_halfway_and_shortest_path():
    q0 = (0.0, 0.0, 0.0, 1.0)
    q1 = (0.0, 0.0, math.sin(0.5), math.cos(0.5))  # 1 rad about z
    mid = slerp(q0, q1, 0.5)
    assert attitude_error(q0, mid) == pytest.approx((0, 0, 0.5), abs=1e-12)
    assert slerp(q0, tuple(-c for c in q1), 0.5) == pytest.approx(mid)  # sign-flipped q1
    u = np.array([0.0, 0.25, 0.5, 1.0, 1.2])
    got = slerp_batch(np.tile(q0, (5, 1)), np.tile(q1, (5, 1)), u)
    contract("slerp").check(got, [slerp(q0, q1, x) for x in u])


def test_perturbation_mixed_types_weights_and_errors():
    cfg = MonitorConfig(state_type=POSE_STAMPED, reference_type=ODOMETRY,
                        components=["position", "attitude"], weights=[2.0, 10.0])
    p = Perturbation(cfg)
    assert p.dim == 6 and p.weights == (2.0,) * 3 + (10.0,) * 3
    s = fields_from_msg(make(POSE_STAMPED, 1.0, p=(1.0, 1.0, 1.0)), POSE_STAMPED)
    r = fields_from_msg(make(ODOMETRY, 1.0, p=(0.0, 1.0, 3.0)), ODOMETRY)
    assert p.vector(s, r) == pytest.approx([2.0, 0.0, -4.0, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="does not carry velocity"):
        Perturbation(MonitorConfig(state_type=POSE_STAMPED, components=["velocity"]))
    with pytest.raises(ConfigError, match="weights"):
        Perturbation(MonitorConfig(weights=[1.0, 2.0, 3.0]))
    per_elem = Perturbation(MonitorConfig(weights=[1, 2, 3, 4, 5, 6]))
    assert per_elem.weights == (1, 2, 3, 4, 5, 6)
    arr = Perturbation(MonitorConfig(state_type=FLOAT64_ARRAY, reference_type=FLOAT64_ARRAY,
                                     components=["array"], array_indices=[0, 2]))
    assert arr.dim == 2 and arr.labels == ["array[0]", "array[2]"]
    with pytest.raises(AdapterError, match="array_indices"):
        fields_from_msg(make(FLOAT64_ARRAY, 0, data=(1.0,)), FLOAT64_ARRAY, (3,))


def test_phase_payloads_are_compared_without_their_header():
    """A mode message with a Header differs every message by its stamp: not a change."""
    from bagtools import TS2, pose_stamped

    from falm_monitor.adapters.cdr import header_first, without_header
    from falm_monitor.core.pipeline import MonitorPipeline

    assert header_first("geometry_msgs/msg/PoseStamped")  # from the type store
    assert not header_first("std_msgs/msg/String")
    assert not header_first("my_pkg/msg/NotKnown")
    assert header_first("my_pkg/msg/Mode", "# a mode\n\nstd_msgs/Header header\nuint8 mode\n")
    assert header_first("my_pkg/Mode", "Header header\nuint8 mode\n")  # ROS 1 text
    assert not header_first("my_pkg/msg/Mode", "uint8 mode\nstd_msgs/Header header\n")
    PS = "geometry_msgs/msg/PoseStamped"

    def raw(t, x, frame="map"):
        return bytes(TS2.serialize_cdr(pose_stamped(TS2, t, (x, 0, 0), frame=frame), PS))

    assert without_header(raw(1.0, 2.0)) == without_header(raw(7.5, 2.0))
    assert without_header(raw(1.0, 2.0)) != without_header(raw(1.0, 3.0))
    assert without_header(b"\x00\x01\x00\x00") == b"\x00\x01\x00\x00"  # too short: whole
    pipe = MonitorPipeline(phase_header=True)
    changes = [pipe.on_phase(raw(t, x)) for t, x in ((1.0, 0.0), (2.0, 0.0), (3.0, 1.0),
                                                     (4.0, 1.0))]
    assert changes == [False, False, True, False] and pipe.state.phase_changes == 1
    pipe = MonitorPipeline()  # compared whole, every stamp would be a change
    assert pipe.on_phase(raw(1.0, 1.0)) is False and pipe.on_phase(raw(5.0, 1.0))


_NAME = st.sampled_from(["map", "/map", "odom", "/base_link", "", "a/b"])
_VAL = st.one_of(st.floats(-1e6, 1e6), st.just(math.nan), st.just(math.inf))


@settings(max_examples=examples(100), deadline=None)
@given(st.lists(st.tuples(st.integers(-5, 2**31 - 1), st.integers(0, 2**32 - 1), _NAME, _NAME,
                          st.tuples(*[_VAL] * 7)), max_size=4))
def test_a_tf_message_reads_the_same_as_an_object_and_as_cdr(trs):
    """tf_from_msg (the node's TFMessage objects) == parse_tf_message (the replay's CDR),
    bad nanosec (NaN stamp), NaN and infinite values and '/'-prefixed names included."""
    from falm_monitor.adapters import parse_tf_message, tf_from_msg

    T = TS2.types
    msg = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=parent),
        child_frame_id=child, transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=v[3], y=v[4], z=v[5], w=v[6])))
        for sec, nsec, parent, child, v in trs])
    raw = bytes(TS2.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
    as_obj = tf_from_msg(TS2.deserialize_cdr(raw, "tf2_msgs/msg/TFMessage"))
    as_cdr = parse_tf_message(raw)
    assert len(as_obj) == len(as_cdr) == len(trs)
    for a, b, (_sec, nsec, *_rest) in zip(as_obj, as_cdr, trs):
        assert repr(a) == repr(tuple(b[:3]) + (tuple(b[3]), tuple(b[4])))  # NaN == NaN
        assert math.isnan(a[0]) == (nsec >= 1_000_000_000)
