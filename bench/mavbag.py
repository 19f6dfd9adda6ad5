"""A MAV-like log for timing the replay against evo: a 200 Hz IMU, a 100 Hz motion-capture
ground truth (TransformStamped) and a 100 Hz estimate (Odometry) that drifts from it.

About 26,500 messages over 66 s, the size of a short EuRoC-style recording. Written
with rosbags' writers (through test/bagtools.py), as ROS 1 or rosbag2 (sqlite3, mcap).
``order="merged"`` writes the topics one after the other, each at its header stamps
(a bag merged offline, as ``rosbag`` scripts do): its chunks overlap in time, so a
reader in time order jumps between them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
import bagtools as bt

GT, EST, IMU = "/vicon/firefly/firefly", "/msf_core/odometry", "/imu0"


def write(path: Path, kind: str = "ros1", duration_s: float = 66.0,
          order: str = "receive") -> Path:
    """Write the log; ``kind`` is ros1, sqlite3 or mcap."""
    ts = bt.TS1 if kind == "ros1" else bt.TS2
    rng = np.random.default_rng(7)
    t0 = 1.4e9

    def traj(t):
        w = 0.4
        p = np.stack([2 * np.cos(w * t), 2 * np.sin(w * t), 1 + 0.3 * np.sin(0.7 * t)], -1)
        v = np.stack([-2 * w * np.sin(w * t), 2 * w * np.cos(w * t), 0.21 * np.cos(0.7 * t)], -1)
        yaw = w * t
        q = np.stack([0 * t, 0 * t, np.sin(yaw / 2), np.cos(yaw / 2)], -1)
        return p, v, q

    streams = {}
    t = np.arange(0, duration_s, 0.01)
    p, v, q = traj(t)
    streams[GT] = ("geometry_msgs/msg/TransformStamped",
                   [(int((t0 + ti) * 1e9) + 2_000_000,
                     bt.transform(ts, t0 + ti, "world", "firefly", pi, qi))
                    for ti, pi, qi in zip(t, p, q, strict=True)])
    drift = np.cumsum(0.002 * rng.standard_normal((t.size, 3)), axis=0)
    est = []
    for k, ti in enumerate(t + 0.003):
        ns = int((t0 + ti) * 1e9) + (5_000_000 if order == "receive" else 0)
        est.append((ns, bt.odometry(ts, t0 + ti, p[k] + drift[k], q[k], v[k], (0, 0, 0.4),
                                    frame="world", child="firefly")))
    streams[EST] = ("nav_msgs/msg/Odometry", est)
    ti = np.arange(0, duration_s, 0.005)
    _, _, qi = traj(ti)
    streams[IMU] = ("sensor_msgs/msg/Imu",
                    [(int((t0 + x) * 1e9) + 1_000_000, bt.imu(ts, t0 + x, qq, (0, 0, 0.4)))
                     for x, qq in zip(ti, qi, strict=True)])
    if kind == "ros1":
        return bt.write_bag1(Path(path), streams, merged=order == "merged")
    return bt.write_bag2(Path(path), streams, storage=kind)
