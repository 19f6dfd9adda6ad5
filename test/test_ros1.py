"""ROS 1 bags: the fixed-layout conversion to CDR and the cached chunk reader.

The conversion (:func:`falm_monitor.adapters.cdr.ros1_to_cdr`) must give, byte for
byte, what the same message serialised as CDR by rosbags' Jazzy store is; the
reader (:class:`falm_monitor.io.logs.ros1bag.CachedReader`) must yield exactly what
rosbags' own reader yields, in its order, on bags recorded in time order and on bags
merged offline (chunks that overlap in time), reading each chunk once.
"""

from __future__ import annotations

from pathlib import Path

import bagtools as bt
import numpy as np
import pytest
from bagtools import TS1, TS2
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from props import examples
from rosbags.rosbag1 import Reader
from rosbags.typesys import Stores, get_typestore

from falm_monitor.adapters.cdr import LAYOUTS, ROS1_MD5, ros1_to_cdr
from falm_monitor.io.logs import ros1bag
from falm_monitor.io.logs.bags import open_log

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
V3 = st.tuples(FLOATS, FLOATS, FLOATS)
V4 = st.tuples(FLOATS, FLOATS, FLOATS, FLOATS)
NAME = st.text(max_size=12)


def _message(ts, msgtype, t, frame, child, v3, w3, q, status, service, cov_type):
    if msgtype == "nav_msgs/msg/Odometry":
        return bt.odometry(ts, t, v3, q, w3, v3, frame=frame, child=child)
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return bt.pose_stamped(ts, t, v3, q, frame=frame)
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return bt.pose_cov(ts, t, v3, q, frame=frame)
    if msgtype == "geometry_msgs/msg/TwistStamped":
        return bt.twist_stamped(ts, t, v3, w3, frame=frame)
    if msgtype == "geometry_msgs/msg/TransformStamped":
        return bt.transform(ts, t, frame, child, v3, q)
    if msgtype == "sensor_msgs/msg/Imu":
        return bt.imu(ts, t, q, w3, frame=frame)
    assert msgtype == "sensor_msgs/msg/NavSatFix"
    return bt.navsatfix(ts, t, *v3, status=status, frame=frame, service=service,
                        cov_type=cov_type)


@pytest.mark.parametrize("msgtype", sorted(LAYOUTS))
@settings(max_examples=examples(40), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(t=st.floats(0, 2.1e9), frame=NAME, child=NAME, v3=V3, w3=V3, q=V4,
       status=st.integers(-128, 127), service=st.integers(0, 65535),
       cov_type=st.integers(0, 255), cut=st.integers(0, 400))
def test_ros1_to_cdr_is_what_rosbags_serialises_as_cdr(msgtype, t, frame, child, v3, w3, q,
                                                       status, service, cov_type, cut):
    ros1 = bytes(TS1.serialize_ros1(
        _message(TS1, msgtype, t, frame, child, v3, w3, q, status, service, cov_type),
        msgtype))
    cdr = bytes(TS2.serialize_cdr(
        _message(TS2, msgtype, t, frame, child, v3, w3, q, status, service, cov_type),
        msgtype))
    assert ros1_to_cdr(ros1, msgtype) == cdr
    # bytes that do not fit the layout: None (converted the general way), never a guess
    assert ros1_to_cdr(ros1[:len(ros1) - 1 - cut % len(ros1)], msgtype) is None
    assert ros1_to_cdr(ros1 + b"\x00" * (1 + cut % 9), msgtype) is None


@settings(max_examples=examples(200), deadline=None)
@given(raw=st.binary(max_size=200), msgtype=st.sampled_from(sorted(LAYOUTS)))
def test_ros1_to_cdr_never_raises_on_garbage(raw, msgtype):
    out = ros1_to_cdr(raw, msgtype)
    assert out is None or isinstance(out, bytes)


def test_the_md5_table_is_noetics():
    ts = get_typestore(Stores.ROS1_NOETIC)
    assert set(ROS1_MD5) == set(LAYOUTS)
    for msgtype, md5 in ROS1_MD5.items():
        assert ts.generate_msgdef(msgtype)[1] == md5, msgtype


def _streams(n: int = 400):
    """Three topics at different rates, frames of different lengths."""
    rng = np.random.default_rng(3)
    t = 100.0 + 0.01 * np.arange(n)
    odo = [(int(x * 1e9) + 1000, bt.odometry(TS1, x, rng.normal(size=3), frame="odom" * (k % 3),
                                             child="base"))
           for k, x in enumerate(t)]
    pose = [(int(x * 1e9) + 1000, bt.pose_stamped(TS1, x, rng.normal(size=3))) for x in t[::2]]
    imu = [(int(x * 1e9), bt.imu(TS1, x, (0, 0, 0, 1), rng.normal(size=3)))
           for x in np.arange(t[0], t[-1], 0.004)]
    return {"/odom": ("nav_msgs/msg/Odometry", odo), "/pose": ("geometry_msgs/msg/PoseStamped",
                                                            pose),
            "/imu": ("sensor_msgs/msg/Imu", imu)}


def _read(reader_cls, path: Path, topics=None, start=None, stop=None):
    with reader_cls(path) as r:
        conns = [c for c in r.connections if topics is None or c.topic in topics]
        return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages(conns, start, stop)]


@pytest.mark.parametrize("merged", [False, True])
@pytest.mark.parametrize("compression", ["", "lz4", "bz2"])
def test_cached_reader_yields_what_rosbags_yields(tmp_path, merged, compression, monkeypatch):
    path = bt.write_bag1(tmp_path / "b.bag", _streams(), merged=merged, chunk_bytes=20_000,
                         compression=compression)
    with Reader(path) as r:
        assert len(r.chunk_infos) > 10  # many chunks: the order has to be merged across them
        t0, t1 = r.start_time, r.end_time
    for topics in (None, {"/odom", "/pose"}, {"/imu"}):
        for start, stop in ((None, None), (t0 + (t1 - t0) // 3, None),
                            (None, t0 + (t1 - t0) // 2), (t0 + 10**9, t0 + 2 * 10**9)):
            want = _read(Reader, path, topics, start, stop)
            assert want
            assert _read(ros1bag.CachedReader, path, topics, start, stop) == want
    # a cache of one chunk (the budget below any chunk): still the same messages
    monkeypatch.setattr(ros1bag, "CHUNK_CACHE_BYTES", 1)
    assert _read(ros1bag.CachedReader, path) == _read(Reader, path)


def test_a_merged_bag_reads_each_chunk_once(tmp_path, monkeypatch):
    """Topics merged offline: a time-ordered read alternates between chunks. rosbags'
    reader decompresses a chunk at every switch; the cache reads each once."""
    path = bt.write_bag1(tmp_path / "m.bag", _streams(), merged=True, chunk_bytes=20_000,
                         compression="lz4")
    counts = {}
    for cls in (Reader, ros1bag.CachedReader):
        calls = [0]
        with cls(path) as r:
            n_chunks = len(r.chunk_infos)
            for pos, ch in list(r.chunks.items()):
                def counted(data, _f=ch.decompressor, _calls=calls):
                    _calls[0] += 1
                    return _f(data)
                r.chunks[pos] = ch._replace(decompressor=counted)
            sum(1 for _ in r.messages(r.connections))
        counts[cls] = calls[0]
    assert counts[ros1bag.CachedReader] == n_chunks
    assert counts[Reader] > 5 * n_chunks  # what the cache saves


@pytest.mark.slow
def test_a_replayed_ros1_bag_is_converted_the_fast_way_with_the_general_fallback(tmp_path):
    """Every message of a bag: the fast conversion == rosbags' from the bag's definition."""
    path = bt.write_bag1(tmp_path / "b.bag", _streams(60))
    with open_log(path) as src:
        topics = ["/odom", "/pose", "/imu"]
        got = [(c, bytes(raw)) for c, _, raw in src.messages(topics)]
        native = [bytes(raw) for _, _, raw in src.messages(topics, native=True)]
        assert len(got) == len(native) > 100
        for (conn, cdr), ros1 in zip(got, native):
            assert cdr == bytes(src._general_converter(conn)(ros1)), conn.topic
        fast = src._converter(src.topics["/odom"].connections[0])
        # bytes that do not fit the layout go to rosbags, which says what is wrong
        with pytest.raises(Exception, match="Could not convert|size mismatch"):
            fast(b"\x00" * 30)
