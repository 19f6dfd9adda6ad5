"""Frames (issue 12): never subtract poses given in different frames; TF; alignment."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from bagtools import TS2, odometry, tf_message, write_bag2
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from parity import close
from props import examples
from scipy.spatial.transform import Rotation

from falm_monitor.cli import main
from falm_monitor.config import MonitorConfig
from falm_monitor.core.align import AlignmentError, fit_alignment, umeyama
from falm_monitor.core.pipeline import MonitorPipeline
from falm_monitor.core.status import INDICATOR_LABELS
from falm_monitor.core.tf import TfBuffer
from falm_monitor.replay import CSV_COLUMNS

ODOM = "nav_msgs/msg/Odometry"


def motion(n=1500, rate=50.0, t0=1.7e9, diverge_at=None, seed=0):
    """A vehicle on a curve with attitude; the state tracks the reference with noise."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate
    tau = t - t0
    ref = np.stack([3 * tau, 5 * np.sin(0.1 * tau), 0.2 * tau], axis=1)
    yaw = np.arctan2(0.5 * np.cos(0.1 * tau), 3.0)
    q = Rotation.from_euler("z", yaw[:, None]).as_quat()
    v_world = np.stack([np.full(n, 3.0), 0.5 * np.cos(0.1 * tau), np.full(n, 0.2)], axis=1)
    v_body = Rotation.from_quat(q).inv().apply(v_world)  # REP 105: twist in the child frame
    st_pos = ref + 0.05 * rng.standard_normal((n, 3))
    if diverge_at is not None:
        g = np.maximum(tau - diverge_at, 0.0)
        st_pos[:, 1] += np.where(g > 0, 0.3 * np.exp(0.7 * g), 0.0)
    return t, ref, st_pos, q, v_body


def moved(pos, q, tr, rot):
    """Poses expressed in another frame: p' = R p + t, q' = R q."""
    return rot.apply(pos) + tr, (rot * Rotation.from_quat(q)).as_quat()


def bag_of(path, t, st_pos, q, v_body, ref, ref_q, ref_frame, tf=(), state_frame="map"):
    s = [(int(round(t[k] * 1e9)) + 2000, odometry(TS2, t[k], st_pos[k], q[k], v_body[k],
                                                  frame=state_frame))
         for k in range(len(t))]
    r = [(int(round(t[k] * 1e9)) + 1000, odometry(TS2, t[k], ref[k], ref_q[k], v_body[k],
                                                  frame=ref_frame))
         for k in range(len(t))]
    streams = {"/state": (ODOM, s), "/reference": (ODOM, r)}
    if tf:
        streams.update(tf)
    return write_bag2(path, streams)


ARGS = ["--state-topic", "/state", "--reference-topic", "/reference", "--components",
        "position,velocity,attitude", "--tolerance", "position=0.5,velocity=0.5,attitude=0.1",
        "--quiet"]


def run(args, capsys):
    rc = main(["replay", *args])
    return rc, capsys.readouterr().err


def indicators(path):
    return np.loadtxt(path / "indicators.csv", delimiter=",", skiprows=1)


def assert_same(a, b, rtol=1e-9):
    assert a.shape == b.shape
    np.testing.assert_array_equal(a[:, 0], b[:, 0])
    np.testing.assert_array_equal(a[:, -2:], b[:, -2:])
    for j in range(1, a.shape[1] - 2):
        fa, fb = np.isfinite(a[:, j]), np.isfinite(b[:, j])
        np.testing.assert_array_equal(fa, fb)
        assert close(CSV_COLUMNS[j], a[fa, j], b[fa, j], rtol), CSV_COLUMNS[j]


# a rigid transform map <- odom
TR, ROT = np.array([12.0, -3.5, 0.4]), Rotation.from_rotvec([0.0, 0.0, 0.7])


@pytest.mark.parametrize("moving", [False, True])
def test_tf_makes_two_frames_equal_to_one_frame(tmp_path, capsys, moving):
    t, ref, st_pos, q, vb = motion(diverge_at=20.0)
    one = bag_of(tmp_path / "one", t, st_pos, q, vb, ref, q, "map")
    if moving:  # map <- odom drifts (a localisation correcting odometry)
        drift = np.stack([0.01 * (t - t[0]), np.zeros(len(t)), np.zeros(len(t))], axis=1)
        tr_t = TR + drift
        rots = [Rotation.from_rotvec([0, 0, 0.7 + 0.001 * (x - t[0])]) for x in t]
    else:
        tr_t = np.tile(TR, (len(t), 1))
        rots = [ROT] * len(t)
    # the reference published in odom: p_odom = T_odom_map p_map
    ref_o, q_o = [], []
    for k in range(len(t)):
        inv = rots[k].inv()
        ref_o.append(inv.apply(ref[k] - tr_t[k]))
        q_o.append((inv * Rotation.from_quat(q[k])).as_quat())
    ref_o, q_o = np.array(ref_o), np.array(q_o)
    if moving:
        tf = {"/tf": ("tf2_msgs/msg/TFMessage",
                      [(int(round(t[k] * 1e9)), tf_message(TS2, [(t[k], "map", "odom", tr_t[k],
                                                                  rots[k].as_quat())]))
                       for k in range(len(t))])}
    else:
        tf = {"/tf_static": ("tf2_msgs/msg/TFMessage",
                             [(int(t[0] * 1e9) - 10**9, tf_message(
                                 TS2, [(t[0] - 1, "map", "odom", TR, ROT.as_quat())]))])}
    two = bag_of(tmp_path / "two", t, st_pos, q, vb, ref_o, q_o, "odom", tf)
    assert run([str(one), "--out", str(tmp_path / "o1"), *ARGS], capsys)[0] == 0
    rc, err = run([str(two), "--out", str(tmp_path / "o2"), *ARGS], capsys)
    assert rc == 0, err
    a, b = indicators(tmp_path / "o1"), indicators(tmp_path / "o2")
    if moving:  # the first state comes before the first transform sample is usable
        a = a[np.isin(a[:, 0], b[:, 0])]
    assert_same(a, b)
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert s["topics"]["frames"] == {"state": "map", "reference": "odom"} and s["alarm"]


def test_different_frames_without_tf_are_refused_and_ignore_runs_as_before(tmp_path, capsys):
    t, ref, st_pos, q, vb = motion()
    ref_o, q_o = moved(ref, q, -ROT.inv().apply(TR), ROT.inv())
    bag = bag_of(tmp_path / "bag", t, st_pos, q, vb, ref_o, q_o, "odom")
    rc, err = run([str(bag), "--out", str(tmp_path / "o"), *ARGS], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert "frame 'map'" in err and "'odom'" in err and "--align se3" in err
    assert "--frame-policy ignore" in err
    cfg = tmp_path / "c.yaml"
    cfg.write_text("falm_monitor:\n  ros__parameters:\n    frame_policy: ignore\n")
    rc, err = run([str(bag), "--out", str(tmp_path / "o2"), *ARGS, "--config", str(cfg)],
                  capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert s["n_samples"] == len(t)
    # compared as they are: the map->odom offset is in dX (at least its position part)
    lv = indicators(tmp_path / "o2")[:, INDICATOR_LABELS.index("log_norm")]
    dist = np.linalg.norm(st_pos - ref_o, axis=1)
    assert np.all(lv >= np.log(dist / 0.5) - 1e-9) and dist.min() > 5.0


@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_alignment_recovers_a_known_offset_and_removes_false_alarms(tmp_path, capsys, mode):
    t, ref, st_pos, q, vb = motion(n=2000, seed=4)
    st_pos = ref.copy()  # noise-free estimate of the reference ...
    scale = 1.7 if mode == "sim3" else 1.0
    rot = Rotation.from_rotvec([0.2, -0.1, 0.9])
    tr = np.array([4.0, -2.0, 1.5])
    est = rot.apply(st_pos) * scale + tr  # ... in the estimator's own frame
    est_q = (rot * Rotation.from_quat(q)).as_quat()
    bag = bag_of(tmp_path / "bag", t, est, est_q, vb * scale, ref, q, "mocap",
                 state_frame="odom_estimator")
    args = ["--state-topic", "/state", "--reference-topic", "/reference", "--components",
            "position", "--tolerance", "position=0.1", "--quiet"]
    rc, err = run([str(bag), "--out", str(tmp_path / "un"), *args, "--frame-policy", "ignore",
                   "--amplitude-floor", "1.0"], capsys)
    assert rc == 0, err
    un = json.loads((tmp_path / "un" / "summary.json").read_text())
    assert un["alarm"] is True  # unaligned: the frame offset reads as growing error
    rc, err = run([str(bag), "--out", str(tmp_path / "al"), *args, "--align", mode,
                   "--amplitude-floor", "1.0"], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "al" / "summary.json").read_text())
    a = s["alignment"]
    inv = rot.inv()  # the fit takes the estimate onto the truth: x -> inv(R)(x - t)/s
    np.testing.assert_allclose(Rotation.from_quat(a["rotation_xyzw"]).as_matrix(),
                               inv.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(a["scale"], 1.0 / scale, rtol=1e-9)
    np.testing.assert_allclose(a["translation"], -inv.apply(tr) / scale, atol=1e-8)
    assert a["residual_rms"] < 1e-8 and s["alarm"] is False
    # a result of the run: its own field and line, not a warning
    assert not any("alignment" in w for w in s["warnings"])
    from falm_monitor.core.result import RunResult
    from falm_monitor.io.results.terminal import format_summary

    line = next(ln for ln in format_summary(RunResult.from_json(s)).splitlines()
                if ln.startswith("  alignment"))
    assert line.split()[:2] == ["alignment", f"{mode}:"] and "residual" in line


@pytest.mark.parametrize("components", ["position", "position,attitude"])
def test_origin_alignment_is_evos_whatever_is_compared(tmp_path, capsys, components):
    """evo's origin alignment: the first estimated pose onto the first true pose, rotation
    included, also when only positions are compared (it ignored the rotation then)."""
    t, ref, _st, q, vb = motion(n=1500, seed=5)
    rng = np.random.default_rng(5)
    rot = Rotation.from_rotvec([0.05, -0.08, 0.6])  # the estimator's frame against the truth
    tr = np.array([3.0, -1.0, 0.5])
    est = rot.apply(ref) + tr + 0.01 * rng.standard_normal(ref.shape)
    est[0] = rot.apply(ref[0]) + tr
    est_q = (rot * Rotation.from_quat(q)).as_quat()
    bag = bag_of(tmp_path / "bag", t, est, est_q, vb, ref, q, "mocap",
                 state_frame="odom_estimator")
    rc, err = run([str(bag), "--out", str(tmp_path / "o"), "--state-topic", "/state",
                   "--reference-topic", "/reference", "--components", components,
                   "--tolerance", ",".join(f"{c}=0.1" for c in components.split(",")),
                   "--align", "origin", "--quiet",
                   "--amplitude-floor", "1.0"], capsys)
    assert rc == 0, err
    a = json.loads((tmp_path / "o" / "summary.json").read_text())["alignment"]
    # evo (trajectory.align_origin): T = T_ref0 * inv(T_est0), independently here
    r0, e0 = Rotation.from_quat(q[0]), Rotation.from_quat(est_q[0])
    R = r0 * e0.inv()
    np.testing.assert_allclose(Rotation.from_quat(a["rotation_xyzw"]).as_matrix(),
                               R.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(a["translation"], ref[0] - R.apply(est[0]), atol=1e-8)
    moved = R.apply(est) + (ref[0] - R.apply(est[0]))
    assert np.sqrt(((moved - ref) ** 2).sum(axis=1).mean()) < 0.05  # the noise, no more
    # the node's path (fitted as messages come) takes the same rotation
    from rosbags.highlevel import AnyReader

    from falm_monitor.config import MonitorConfig
    from falm_monitor.core.frames import OnlineAligner
    from falm_monitor.core.pipeline import Clock, MonitorPipeline

    cfg = MonitorConfig(components=components.split(","), align="origin",
                        state_type=ODOM, reference_type=ODOM)
    pipe = MonitorPipeline(cfg, clock=Clock.STAMP, aligner=OnlineAligner(cfg))  # as the node
    with AnyReader([bag]) as rd:
        for conn, ts, raw in rd.messages():
            m = rd.deserialize(raw, conn.msgtype)
            (pipe.on_state if conn.topic == "/state" else pipe.on_reference)(m, ts * 1e-9)
    np.testing.assert_allclose(Rotation.from_quat(pipe.state.alignment.quat).as_matrix(),
                               R.as_matrix(), atol=1e-9)


def test_a_whole_run_fit_that_leaves_the_start_off_says_so_and_names_align_s(tmp_path, capsys):
    """A drifting estimate fitted end to end starts metres off: said, with --align-s."""
    t, ref, _st, q, vb = motion(n=3000, seed=6)
    rot = Rotation.from_rotvec([0.0, 0.0, 0.4])
    tau = (t - t[0]) / (t[-1] - t[0])
    drift = np.stack([30.0 * tau ** 2, 10.0 * tau, 0 * tau], axis=1)  # 30 m by the end
    est = rot.apply(ref + drift) + np.array([2.0, 1.0, 0.0])
    bag = bag_of(tmp_path / "bag", t, est, (rot * Rotation.from_quat(q)).as_quat(), vb, ref,
                 q, "mocap", state_frame="odom_estimator")
    args = ["--state-topic", "/state", "--reference-topic", "/reference", "--components",
            "position", "--tolerance", "position=1", "--quiet", "--align", "se3"]
    rc, err = run([str(bag), "--out", str(tmp_path / "w"), *args], capsys)
    s = json.loads((tmp_path / "w" / "summary.json").read_text())
    said = [w for w in s["warnings"] if "whole run" in w]
    assert said and "--align-s" in said[0] and len(said[0]) <= 200, s["warnings"]
    moved = Rotation.from_quat(s["alignment"]["rotation_xyzw"]).apply(est[:20]) + \
        s["alignment"]["translation"]
    off = float(np.linalg.norm(moved - ref[:20], axis=1).max())
    assert off > 3.0 and f"{off:.3g} m off" in said[0]  # measured independently
    # the window the hint names is one the fit takes (computed on the log, never refused)
    window = re.search(r"--align-s (\d+(?:\.\d+)?)$", said[0]).group(1)
    rc, err = run([str(bag), "--out", str(tmp_path / "s"), *args, "--align-s", window], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert not [w for w in s["warnings"] if "whole run" in w]


def _still_then_moving(seed=3, still_s=12.0, n=600, rate=10.0, noise=0.005):
    """A visual-SLAM-like log at 10 Hz: the first ``still_s`` barely move (millimetres),
    then a loop of metres; the estimate in a frame rotated 40 deg, with 5 mm of noise."""
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.arange(n) / rate
    tau = t - t[0]
    go = np.maximum(tau - still_s, 0.0)
    ref = np.stack([4 * np.sin(0.2 * go), 3 * (1 - np.cos(0.2 * go)), 0.3 * np.sin(0.1 * go)],
                   axis=1) + 0.002 * np.sin(np.outer(tau, [1.0, 1.3, 0.7]))
    rot = Rotation.from_rotvec([0.1, -0.05, np.radians(40.0)])
    est = rot.apply(ref) + np.array([1.0, -2.0, 0.5]) + noise * rng.standard_normal((n, 3))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return t, ref, est, q, rot


def test_a_fit_the_motion_cannot_determine_is_refused_naming_a_window_that_can(tmp_path,
                                                                              capsys):
    """--align se3 --align-s 10 on a start that moves by millimetres (the rotation would
    be fitted to the noise: 136 deg once, and an alarm to the end) is refused in one line
    naming a window computed on the log; that window fits, and so does the whole run,
    both to the true rotation within their stated uncertainty (+-3 sd), as evo's
    Umeyama does."""
    from falm_monitor.core.align import umeyama

    t, ref, est, q, rot = _still_then_moving()
    bag = bag_of(tmp_path / "bag", t, est, q, np.zeros_like(est), ref, q, "mocap",
                 state_frame="slam")
    args = ["--state-topic", "/state", "--reference-topic", "/reference", "--components",
            "position", "--tolerance", "position=0.5", "--quiet", "--align", "se3"]
    rc, err = run([str(bag), "--out", str(tmp_path / "s10"), *args, "--align-s", "10"], capsys)
    assert rc == 2 and err.count("\n") == 1 and len(err.strip()) <= 200, err
    assert "undetermined" in err and "first 10 s" in err, err
    named = re.search(r"--align-s (\d+(?:\.\d+)?) determines it \(\+-([\d.e-]+) deg\)", err)
    assert named, err
    window = float(named.group(1))
    assert 12.0 < window <= 60.0  # the still start and a little motion, computed
    truth = rot.inv()
    for extra, out in ((["--align-s", named.group(1)], "named"), ([], "whole")):
        rc, err = run([str(bag), "--out", str(tmp_path / out), *args, *extra], capsys)
        assert rc == 0, err
        a = json.loads((tmp_path / out / "summary.json").read_text())["alignment"]
        off = np.degrees((Rotation.from_quat(a["rotation_xyzw"]) * truth.inv()).magnitude())
        assert a["rotation_sd_deg"] <= 1.0 and off <= 3 * a["rotation_sd_deg"] + 1e-6, (off, a)
        assert a["spread_m"] > 1.0 and 0 < a["sv_ratio"] <= 1.0
    # the whole run, as evo's Umeyama (its own SVD here, independently)
    R, _, _ = umeyama(est, ref, with_scale=False)
    np.testing.assert_allclose(Rotation.from_quat(a["rotation_xyzw"]).as_matrix(), R,
                               atol=1e-9)


def test_the_conditioning_of_a_fit_is_measured_and_reported():
    from falm_monitor.core.align import conditioning

    rng = np.random.default_rng(1)
    src = rng.normal(size=(400, 3)) * [10.0, 5.0, 0.0]  # planar motion: fine for SE(3)
    c = conditioning(src, src, 0.01, planar=False)
    assert c.spread_m == pytest.approx(np.sqrt((src.var(axis=0)).sum()), rel=1e-9)
    assert c.rotation_sd_deg == pytest.approx(np.degrees(0.01 / (20 * src[:, 1].std())),
                                              rel=0.05)
    assert c.determined and c.sv_ratio < 1e-9  # no spread in z: its singular value is 0
    tiny = rng.normal(size=(21, 3)) * 0.002
    assert not conditioning(tiny, tiny, 0.005, planar=False).determined
    with pytest.raises(AlignmentError, match="undetermined"):
        fit_alignment("se3", tiny, tiny + 0.005 * rng.normal(size=(21, 3)))


def test_umeyama_against_a_direct_fit_and_degenerate_input():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = Rotation.from_rotvec([0.3, 0.4, -0.2]).as_matrix()
    dst = 2.0 * src @ R.T + np.array([1.0, 2.0, 3.0])
    Rf, tf, sf = umeyama(src, dst, True)
    np.testing.assert_allclose(Rf, R, atol=1e-12)
    np.testing.assert_allclose(tf, [1, 2, 3], atol=1e-12)
    assert sf == pytest.approx(2.0, rel=1e-12)
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(AlignmentError, match="on a line"):
        umeyama(line, line + 1.0, False)
    # origin: the first pose onto the first pose
    a = fit_alignment("origin", src + 5.0, src, state_quat0=(0, 0, 0, 1),
                      ref_quat0=(0, 0, 0, 1))
    np.testing.assert_allclose(a.translation, [-5, -5, -5])
    # planar: a rotation about z only, z left alone
    yaw = Rotation.from_euler("z", 0.5)
    p2 = fit_alignment("se3", yaw.apply(src) + [1, 1, 7], src, planar=True)
    np.testing.assert_allclose(Rotation.from_quat(p2.quat).as_euler("zyx")[0], -0.5,
                               atol=1e-12)
    assert p2.translation[2] == 0.0


def test_planar_compares_x_y_and_heading_only():
    cfg = MonitorConfig(components=["position", "velocity", "attitude", "angular_rate"],
                        planar=True)
    pipe = MonitorPipeline(cfg)
    assert pipe.params.perturbation.labels == ["position.x", "position.y", "velocity.x",
                                               "velocity.y", "attitude.yaw", "angular_rate.z"]
    from falm_monitor.adapters.fields import Fields

    q = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_quat()
    qr = Rotation.from_euler("xyz", [0.0, 0.0, 0.6]).as_quat()
    s = Fields(0.0, (1.0, 2.0, 50.0), (1.0, 0.0, 9.0), tuple(q), (0.1, 0.2, 0.3))
    r = Fields(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), tuple(qr), (0.0, 0.0, 0.1))
    v = pipe.params.perturbation.vector(s, r)
    yaw_s = math.atan2(2 * (q[3] * q[2] + q[0] * q[1]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))
    np.testing.assert_allclose(v, [1.0, 2.0, 1.0, 0.0, yaw_s - 0.6, 0.2], atol=1e-12)


# -- the shared ROS-free TF buffer: scalar (node) == batch (replay) ----------------------------
@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), tol=st.sampled_from([0.0, 0.05, 0.3]))
def test_tf_buffer_scalar_equals_batch_and_obeys_its_rules(seed, tol):
    rng = np.random.default_rng(seed)
    buf_s, buf_b = TfBuffer(tol, 1.0), TfBuffer(tol, 1.0)
    # map <- odom (dynamic), odom <- base (dynamic), base <- lidar (static)
    rows = []
    t = 0.0
    for k in range(80):
        t += rng.uniform(0.01, 0.15)
        child = "odom" if k % 2 else "base"
        parent = "map" if child == "odom" else "odom"
        trans = tuple(rng.normal(size=3))
        quat = tuple(Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_quat())
        rows.append((parent, child, t, trans, quat, False))
    rows.insert(3, ("base", "lidar", 0.0, (0.1, 0.0, 0.2), (0.0, 0.0, 0.0, 1.0), True))
    queries = []
    for seq, (p, c, ts, tr, q, stat) in enumerate(rows):
        buf_b.add(p, c, ts, tr, q, stat, seq, prune=False)
        buf_s.add(p, c, ts, tr, q, stat, seq)
        tq = ts + rng.uniform(-0.4, 0.4)
        queries.append((tq, seq + 1, buf_s.lookup("map", "lidar", tq)))
    tq = np.array([x[0] for x in queries])
    sq = np.array([x[1] for x in queries])
    tr_b, q_b, ok_b = buf_b.lookup_batch("map", "lidar", tq, sq)
    ok_s = np.array([x[2] is not None for x in queries])
    np.testing.assert_array_equal(ok_b, ok_s)
    for k, (_, _, pose) in enumerate(queries):
        if pose is not None:
            np.testing.assert_allclose(tr_b[k], pose[0], atol=1e-12)
            d = abs(float(np.dot(q_b[k], pose[1])))
            assert d == pytest.approx(1.0, abs=1e-12)
    assert ok_s.any()


def test_tf_rules_static_chain_tolerance_and_no_extrapolation():
    b = TfBuffer(tolerance_s=0.1, buffer_s=5.0)
    b.add("world", "map", 0.0, (1.0, 0.0, 0.0), (0, 0, 0, 1), static=True)
    b.add("map", "odom", 10.0, (0.0, 0.0, 0.0), (0, 0, 0, 1))
    b.add("map", "odom", 11.0, (2.0, 0.0, 0.0), Rotation.from_rotvec([0, 0, 1.0]).as_quat())
    # a static edge holds at any time; the dynamic one interpolates (lerp, slerp) ...
    tr, q = b.lookup("world", "odom", 10.5)
    np.testing.assert_allclose(tr, (2.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(q).as_rotvec(), [0, 0, 0.5], atol=1e-12)
    # ... is held within the tolerance and refused beyond it, never extrapolated
    assert b.lookup("world", "odom", 11.05)[0] == pytest.approx((3.0, 0.0, 0.0))
    assert b.lookup("world", "odom", 11.2) is None
    assert b.lookup("world", "odom", 9.95) is not None and b.lookup("world", "odom", 9.8) is None
    # the inverse direction and unconnected frames
    tr, _ = b.lookup("odom", "world", 10.0)
    np.testing.assert_allclose(tr, (-1.0, 0.0, 0.0), atol=1e-12)
    assert b.lookup("odom", "elsewhere", 10.0) is None and not b.can_transform("a", "odom")
    # an out-of-order sample is dropped and counted
    assert not b.add("map", "odom", 10.5, (0, 0, 0), (0, 0, 0, 1))
    assert b.counters.out_of_order == 1


def test_aligning_reads_the_log_once_and_a_reread_gives_the_same_run(tmp_path, capsys,
                                                                     monkeypatch):
    """The fit's pass keeps its chunks for the replay; past the budget the log is read
    again. Both give the same files; the first reads each message once."""
    from falm_monitor.io.logs import bags, reading

    t, ref, st_pos, q, vb = motion(n=1200, seed=5)
    rot = Rotation.from_rotvec([0.0, 0.0, 0.4])
    est = rot.apply(st_pos) + [2.0, -1.0, 0.0]
    bag = bag_of(tmp_path / "bag", t, est, (rot * Rotation.from_quat(q)).as_quat(), vb, ref, q,
                 "mocap", state_frame="odom")
    yielded = [0]
    original = bags.BagSource.messages

    def counted(self, *a, **kw):
        for m in original(self, *a, **kw):
            yielded[0] += 1
            yield m

    monkeypatch.setattr(bags.BagSource, "messages", counted)
    args = ["--state-topic", "/state", "--reference-topic", "/reference", "--components",
            "position,attitude", "--align", "se3", "--quiet", "--set", "window_s=2"]
    outs, reads = {}, {}
    default = reading.KEEP_MESSAGES
    for keep in (default, 100):
        monkeypatch.setattr(reading, "KEEP_MESSAGES", keep)
        yielded[0] = 0
        rc, err = run([str(bag), "--out", str(tmp_path / f"o{keep}"), *args], capsys)
        assert rc == 0, err
        outs[keep] = ((tmp_path / f"o{keep}" / "indicators.csv").read_bytes(),
                      json.loads((tmp_path / f"o{keep}" / "summary.json").read_text()))
        reads[keep] = yielded[0]
    once, twice = reads[default], reads[100]
    assert twice - once == 2 * len(t)  # the reread: one more pass over both topics
    assert once < 3 * len(t)  # one pass (2n) and the probe's head and tail
    assert outs[default] == outs[100]


@pytest.mark.parametrize("case", ["z_up", "optical_named", "z_forward"])
def test_planar_in_a_frame_whose_z_is_not_up_is_said(tmp_path, capsys, case):
    """--planar takes x-y as the ground plane: a camera optical frame (z forward, y down),
    by its name or by where the motion is, gets a warning; a z-up frame none."""
    t, ref, st_pos, q, vb = motion(n=1500, seed=6)
    frame = "map"
    if case != "z_up":  # the same ground motion seen from a forward-looking camera
        to_optical = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        ref, st_pos = ref @ to_optical.T, st_pos @ to_optical.T
        frame = "camera_color_optical_frame" if case == "optical_named" else "cam"
    bag = bag_of(tmp_path / "bag", t, st_pos, q, vb, ref, q, frame, state_frame=frame)
    rc, err = run([str(bag), "--out", str(tmp_path / "o"), "--state-topic", "/state",
                   "--reference-topic", "/reference", "--components", "position",
                   "--planar", "--quiet"], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    said = [w for w in s["warnings"] if w.startswith("--planar")]
    if case == "z_up":
        assert not said, said
    else:
        assert len(said) == 1 and len(said[0]) <= 200, said
        assert ("optical frame" if case == "optical_named" else "spreads most along z") \
            in said[0]
