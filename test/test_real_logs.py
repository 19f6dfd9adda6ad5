"""Real-log defects: every log either replays correctly or fails loudly (issue 11).

Each test builds the log it needs (ROS 1 bags with rosbags.rosbag1.Writer, split
mcap, a topic with a broken definition, NaN references, stamps that do not
overlap, ULog) and checks the replay's answer, not just that it ran.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bagtools import (
    TS1,
    TS2,
    imu,
    navsatfix,
    odometry,
    pose_cov,
    pose_stamped,
    tf_message,
    write_bag1,
    write_bag2,
    write_ulog,
)

from falm_monitor.cli import main

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parent / "shared" / "data" / "rosbag2-fixtures"
ODOM, PCOV = "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped"


def track(n=1500, rate=50.0, t0=1.7e9, diverge_at=None, seed=0):
    """Reference on a circle at 2 m/s, state tracking it with 5 cm noise."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate
    tau = t - t0
    ref = np.stack([10 * np.cos(0.2 * tau), 10 * np.sin(0.2 * tau), np.zeros(n)], axis=1)
    vel = np.stack([-2 * np.sin(0.2 * tau), 2 * np.cos(0.2 * tau), np.zeros(n)], axis=1)
    st = ref + 0.05 * rng.standard_normal((n, 3))
    if diverge_at is not None:
        g = np.maximum(tau - diverge_at, 0.0)
        st[:, 0] += np.where(g > 0, 0.5 * np.exp(0.8 * g), 0.0)
    return t, ref, vel, st


def odom_streams(ts, t, ref, vel, st, state_t=None, frames=("map", "map"), ref_every=1,
                 delay=0.002):
    state_t = t if state_t is None else state_t
    # each state is received 1 ms after its reference
    s = [(int(round((t[k] + delay + 0.001) * 1e9)), odometry(ts, state_t[k], st[k], vel=vel[k],
                                                             frame=frames[0]))
         for k in range(len(t))]
    r = [(int(round((t[k] + delay) * 1e9)), odometry(ts, t[k], ref[k], vel=vel[k],
                                                     frame=frames[1]))
         for k in range(0, len(t), ref_every)]
    return {"/robot/state": (ODOM, s), "/robot/reference": (ODOM, r)}


ARGS = ["--state-topic", "/robot/state", "--reference-topic", "/robot/reference",
        "--components", "position", "--tolerance", "position=0.2", "--quiet"]


def replay(args, capsys):
    rc = main(["replay", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def csv_rows(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


# -- 1. ROS 1 bags ---------------------------------------------------------------------
def test_ros1_bag_replays_as_its_rosbags_convert_conversion(tmp_path, capsys):
    t, ref, vel, st = track(diverge_at=20.0)
    bag1 = write_bag1(tmp_path / "flight.bag", odom_streams(TS1, t, ref, vel, st))
    tool = Path(sys.executable).with_name("rosbags-convert")  # rosbags' own converter
    subprocess.run([str(tool), "--src", str(bag1), "--dst", str(tmp_path / "converted")],
                   check=True, capture_output=True)
    junit = tmp_path / "j.xml"
    rc1, _, err1 = replay([str(bag1), "--out", str(tmp_path / "o1"), *ARGS, "--junit",
                           str(junit)], capsys)
    rc2, _, err2 = replay([str(tmp_path / "converted"), "--out", str(tmp_path / "o2"), *ARGS],
                          capsys)
    assert rc1 == rc2 == 0, (err1, err2)
    a = (tmp_path / "o1" / "indicators.csv").read_bytes()
    assert a == (tmp_path / "o2" / "indicators.csv").read_bytes()
    s = json.loads((tmp_path / "o1" / "summary.json").read_text())
    assert s["n_samples"] == len(t) and not any(s["n_rejected"].values()) and s["alarm"]
    assert s["log_kind"] == "rosbag1"
    assert 'failures="1"' in junit.read_text()


# -- 2. stamps that do not overlap ------------------------------------------------------
def test_no_overlap_in_time_is_refused_with_both_ranges_and_the_fix(tmp_path, capsys):
    t, ref, vel, st = track(n=600)
    state_t = t - 1.7e9  # the state exported with stamps from 0
    bag = write_bag2(tmp_path / "bag", odom_streams(TS2, t, ref, vel, st, state_t=state_t))
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert "0.000..11.980 s" in err and "1700000000.000..1700000011.980 s" in err
    assert "--time-offset 1700000000" in err and "--time-base receive" in err
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o2"), *ARGS, "--time-offset",
                         "1700000000"], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert s["n_samples"] == 600 and s["n_valid"] > 90  # valid once the 10 s window filled
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o3"), *ARGS, "--time-base",
                         "receive"], capsys)
    assert rc == 0, err


# -- 3. zero samples ----------------------------------------------------------------------
def test_same_topic_twice_is_refused_not_a_damaged_bag_warning(tmp_path, capsys):
    t, ref, vel, st = track(n=300)
    bag = write_bag2(tmp_path / "bag", odom_streams(TS2, t, ref, vel, st))
    rc, out, err = replay([str(bag), "--out", str(tmp_path / "o"), "--state-topic",
                           "/robot/state", "--reference-topic", "/robot/state"], capsys)
    assert rc == 2 and "same topic '/robot/state'" in err and "dX would be zero" in err
    assert "metadata claims" not in err + out


def test_everything_rejected_is_exit_2_with_junit_error_and_no_results(tmp_path, capsys):
    t, ref, vel, st = track(n=400)
    st[:] = np.nan
    bag = write_bag2(tmp_path / "bag", odom_streams(TS2, t, ref, vel, st))
    junit = tmp_path / "j.xml"
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS, "--junit",
                         str(junit), "--fail-on-alarm"], capsys)
    assert rc == 2 and err.count("\n") == 1
    # every compared element NaN is 'unset' (nothing set), however many components are
    # compared: never blamed on the one compared
    assert "400 of 400 states had no usable sample because the state messages were rejected " \
           "(unset: 400)" in err
    xml = junit.read_text()
    assert 'errors="1"' in xml and "<error" in xml
    marker = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert marker["status"] == "failed" and not (tmp_path / "o" / "indicators.csv").exists()
    # falm report refuses to draw a failed run
    rc, _, err = replay_report([str(tmp_path / "o")], capsys)
    assert rc == 2 and "failed" in err


def replay_report(args, capsys):
    rc = main(["report", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_a_window_longer_than_the_log_is_exit_2_and_says_so(tmp_path, capsys):
    t, ref, vel, st = track(n=40)  # 0.8 s
    bag = write_bag2(tmp_path / "bag", odom_streams(TS2, t, ref, vel, st))
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS], capsys)
    assert rc == 2 and "window_s is 10 s" in err and "span 0.78 s" in err


def test_most_states_rejected_warns_with_the_dominant_reason_and_the_fix(tmp_path, capsys):
    t, ref, vel, st = track(n=3000)
    # the reference publishes every 1.5 s, the timeout is 0.29 s, the wait 0.39 s: most
    # states go stale
    bag = write_bag2(tmp_path / "bag", odom_streams(TS2, t, ref, vel, st, ref_every=75))
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS, "--config",
                         str(write_cfg(tmp_path, max_extrapolation_s=2.0, window_s=0.4,
                                       max_gap_s=2.0, reference_timeout_s=0.29,
                                       reference_wait_s=0.39))], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    stale = s["n_rejected"]["stale_reference"]
    # the rule, computed here: a state more than the wait before the next reference is
    # decided without it, stale when the previous one is over the timeout away; one
    # within the wait is interpolated, stale when both are over the timeout away
    tr = t[::75]
    j = np.searchsorted(tr, t, side="left")
    exact = (j < len(tr)) & (tr[np.minimum(j, len(tr) - 1)] == t)
    nxt = np.where(j < len(tr), tr[np.minimum(j, len(tr) - 1)], np.inf)
    prev = np.where(j > 0, tr[np.maximum(j - 1, 0)], -np.inf)
    waited = nxt - t > 0.39
    want = ~exact & np.where(waited, t - prev > 0.29, np.minimum(t - prev, nxt - t) > 0.29)
    assert stale == int(want.sum()) > 1500
    # the wait is shorter than the reference's period: waiting is the fix (interpolation),
    # not a longer timeout (extrapolation over a slow reference)
    assert any(f"{stale} of 3000 states had no usable sample because no reference came "
               "within reference_wait_s = 0.39 s after them (period 1.5 s): --set "
               "reference_wait_s=3 --set window_s=3" in w for w in s["warnings"]), s["warnings"]


def write_cfg(tmp_path, **values):
    f = tmp_path / "cfg.yaml"
    body = "".join(f"    {k}: {v}\n" for k, v in values.items())
    f.write_text("falm_monitor:\n  ros__parameters:\n" + body)
    return f


# -- 5. NaN references are never extrapolated over -----------------------------------------
def test_nan_references_end_the_history_and_extrapolation_is_bounded(tmp_path, capsys):
    t, ref, vel, st = track(n=2500)
    r = ref.copy()
    r[1000:1400] = np.nan  # an uncontrolled stretch (PX4 setpoints are NaN there)
    streams = odom_streams(TS2, t, r, vel, st)
    bag = write_bag2(tmp_path / "bag", streams)
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS, "--config",
                         str(write_cfg(tmp_path, amplitude_floor=1.0, alpha_threshold=0.05))],
                        capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["n_rejected"]["invalid_reference"] == 400  # the states of the NaN stretch
    assert s["rejected_reasons"]["reference"] == {"unset": 400}  # nothing set, not 'position'
    assert s["alarm"] is False  # extrapolating the circle's chord would have diverged
    # the state is received just after its reference: each sample is extrapolated by 0,
    # beyond the newest only when a reference is late
    t_csv = np.array([float(row[0]) for row in csv_rows(tmp_path / "o" / "indicators.csv")[1:]])
    gap = (t_csv > t[999] + 1e-6) & (t_csv < t[1400] - 1e-6)
    assert not gap.any()


def test_a_nan_component_that_is_not_compared_does_not_reject(tmp_path, capsys):
    t, ref, vel, st = track(n=600)
    v = vel.copy()
    v[:, 2] = np.nan  # vz uncontrolled: not compared with components=position
    bag = write_bag2(tmp_path / "bag", odom_streams(TS2, t, ref, v, st))
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["n_samples"] == 600
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o2"), *ARGS[:4], "--components",
                         "position,velocity", "--quiet"], capsys)
    assert rc == 2 and "velocity: 600" in err  # every state's vz NaN: named


def test_extrapolation_beyond_the_limit_is_counted_not_guessed(tmp_path, capsys):
    t, ref, vel, st = track(n=1000)
    streams = odom_streams(TS2, t, ref, vel, st)
    # the reference stops for good at 10 s: the states after it wait, then are compared
    # with the reference extrapolated at most max_extrapolation_s, then counted
    name, (typ, msgs) = "/robot/reference", streams["/robot/reference"]
    streams[name] = (typ, msgs[:501])
    bag = write_bag2(tmp_path / "bag", streams)
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS, "--config",
                         str(write_cfg(tmp_path, max_extrapolation_s=0.21))], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["n_events"]["extrapolated"] == 10  # 0.02 .. 0.2 s after the last
    assert s["n_rejected"]["beyond_extrapolation"] == 15  # 0.22 .. 0.5 s after it
    assert s["n_rejected"]["stale_reference"] == 499 - 25  # beyond reference_timeout_s
    assert s["association"]["wait_expired"] == 499


def test_a_gap_in_the_reference_within_the_wait_is_interpolated_across(tmp_path, capsys):
    t, ref, vel, st = track(n=1000)
    streams = odom_streams(TS2, t, ref, vel, st)
    name, (typ, msgs) = "/robot/reference", streams["/robot/reference"]
    streams[name] = (typ, [m for k, m in enumerate(msgs) if not 500 < k < 520])  # 0.4 s
    bag = write_bag2(tmp_path / "bag", streams)
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["n_samples"] == 1000 and s["association"]["interpolated"] == 1000
    assert s["association"]["held"] == 1000 - 981  # the states in the gap waited


# -- 6. split mcap without metadata.yaml -------------------------------------------------
def test_a_folder_of_mcap_files_is_read_in_order_as_one_bag(tmp_path, capsys):
    t, ref, vel, st = track(n=1200, diverge_at=15.0)
    streams = odom_streams(TS2, t, ref, vel, st)
    whole = write_bag2(tmp_path / "whole", streams)
    half = {k: (typ, msgs[:len(msgs) // 2]) for k, (typ, msgs) in streams.items()}
    rest = {k: (typ, msgs[len(msgs) // 2:]) for k, (typ, msgs) in streams.items()}
    split = tmp_path / "split"
    split.mkdir()
    for k, part in enumerate((half, rest)):
        b = write_bag2(tmp_path / f"p{k}", part)
        shutil.copyfile(next(b.glob("*.mcap")), split / f"flight_{k}.mcap")
    rc1, _, _ = replay([str(whole), "--out", str(tmp_path / "o1"), *ARGS], capsys)
    rc2, _, _ = replay([str(split), "--out", str(tmp_path / "o2"), *ARGS], capsys)
    assert rc1 == rc2 == 0
    assert ((tmp_path / "o1" / "indicators.csv").read_bytes() ==
            (tmp_path / "o2" / "indicators.csv").read_bytes())
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert any("read its 2 .mcap files in name order as one bag" in w for w in s["warnings"])


# -- 7. a broken topic stops nothing it is not asked for --------------------------------------
def test_a_topic_with_a_broken_definition_or_format_does_not_stop_the_bag(tmp_path, capsys):
    t, ref, vel, st = track(n=800)
    streams = odom_streams(TS2, t, ref, vel, st)
    garbage = [(int(1.7e9 * 1e9) + k, b"\x00\x01\x00\x00" + bytes(12)) for k in range(5)]
    extra = (
        # a service-event topic whose definition does not parse (a 300-character dump today)
        ("/robot/srv/_service_event", "example_interfaces/srv/AddTwoInts_Event",
         {"msgdef": "this is { not a [ definition " * 12, "rihs01": "RIHS01_" + "0" * 64},
         garbage),
        ("/robot/other", "std_msgs/msg/String",
         {"msgdef": "string data", "rihs01": "RIHS01_" + "1" * 64,
          "serialization_format": "wrong_format"}, garbage),
    )
    plain = write_bag2(tmp_path / "plain", streams)
    bag = write_bag2(tmp_path / "bag", streams, extra=extra)
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *ARGS], capsys)
    assert rc == 0, err
    replay([str(plain), "--out", str(tmp_path / "p"), *ARGS], capsys)
    assert ((tmp_path / "o" / "indicators.csv").read_bytes() ==
            (tmp_path / "p" / "indicators.csv").read_bytes())
    # asking for the broken topic: one line that names it
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o2"), "--state-topic",
                         "/robot/srv/_service_event", "--reference-topic",
                         "/robot/reference"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "/robot/srv/_service_event" in err
    assert "not a [ definition" not in err  # no parser dump
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o3"), "--state-topic",
                         "/robot/other", "--reference-topic", "/robot/reference"], capsys)
    assert rc == 2 and "'/robot/other'" in err and "wrong_format" in err


# -- types, components and tolerance from the command line; --list ---------------------------
def test_odometry_against_amcl_pose_with_no_config_file(tmp_path, capsys):
    """The README's example: types from the bag, components and tolerance on the line."""
    t, ref, vel, st = track(n=1000)
    s_msgs = [(int(t[k] * 1e9), odometry(TS2, t[k], st[k], vel=vel[k]))
              for k in range(len(t))]
    r_msgs = [(int(t[k] * 1e9) + 1000, pose_cov(TS2, t[k], ref[k])) for k in range(0, len(t), 5)]
    bag = write_bag2(tmp_path / "bag", {"/odom": (ODOM, s_msgs), "/amcl_pose": (PCOV, r_msgs)})
    rc, out, err = replay([str(bag), "--list"], capsys)
    assert rc == 0, err
    line = next(ln for ln in out.splitlines() if ln.startswith("/amcl_pose"))
    assert PCOV in line and " 200 " in line and "10" in line and "map" in line
    assert "state/reference" in line
    rc, out, err = replay([str(bag), "--out", str(tmp_path / "o"), "--state-topic", "/odom",
                           "--reference-topic", "/amcl_pose", "--components",
                           "position,attitude", "--tolerance", "position=0.5,attitude=0.1"],
                          capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["topics"]["reference_type"] == PCOV and s["config"]["weights"] == [2.0, 10.0]
    assert s["n_valid"] > 450  # of 1000 states over 20 s, valid once the window filled


def test_unsupported_type_is_refused_with_the_supported_list(tmp_path, capsys):
    t, ref, vel, st = track(n=100)
    S = TS2.types["std_msgs/msg/String"]
    msgs = [(int(t[k] * 1e9), S(data="x")) for k in range(len(t))]
    streams = odom_streams(TS2, t, ref, vel, st)
    streams["/chatter"] = ("std_msgs/msg/String", msgs)
    bag = write_bag2(tmp_path / "bag", streams)
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), "--state-topic", "/chatter",
                         "--reference-topic", "/robot/reference"], capsys)
    assert rc == 2 and "std_msgs/msg/String, which the monitor cannot read" in err
    assert "falm replay --help" in err and "(set state_type)" not in err
    # where it sends the user: the help lists every supported type
    with pytest.raises(SystemExit):
        main(["replay", "--help"])
    out = capsys.readouterr().out
    assert all(t in out for t in ("nav_msgs/msg/Odometry", "sensor_msgs/msg/NavSatFix"))


def test_the_fixture_bags_cases_on_a_bag_the_test_writes(tmp_path, capsys):
    """What the ../shared fixture tests check, without them: a missing topic lists the
    bag's topics with their types, a type set by the user must match the bag, and no
    pair of topics of types the monitor cannot read computes anything."""
    t, ref, vel, st = track(n=200)
    S, Int = TS2.types["std_msgs/msg/String"], TS2.types["std_msgs/msg/Int32"]
    other = write_bag2(tmp_path / "other", {
        "AAA": ("std_msgs/msg/String", [(int(t[k] * 1e9), S(data="x")) for k in range(50)]),
        "/count": ("std_msgs/msg/Int32", [(int(t[k] * 1e9), Int(data=k)) for k in range(50)])})
    rc, _, err = replay([str(other), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert ("none of the 2 topics has a type the monitor reads: /count [std_msgs/msg/Int32], "
            "AAA [std_msgs/msg/String]") in err
    # a topic named that is not there: the bag's topics listed with their types
    rc, _, err = replay([str(other), "--out", str(tmp_path / "o"), "--state-topic", "state",
                         "--reference-topic", "AAA"], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert ("state topic 'state' is not in the bag; topics: /count [std_msgs/msg/Int32], "
            "AAA [std_msgs/msg/String]") in err
    for a in ("AAA", "/count"):
        for b in ("AAA", "/count"):
            rc, _, err = replay([str(other), "--out", str(tmp_path / "o"), "--overwrite",
                                 "--state-topic", a, "--reference-topic", b, "--quiet"], capsys)
            assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, (a, b, err)
    bag = write_bag2(tmp_path / "bag", odom_streams(TS2, t, ref, vel, st))
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o2"), *ARGS, "--state-type",
                         "geometry_msgs/msg/PoseStamped"], capsys)
    assert rc == 2 and ("has type nav_msgs/msg/Odometry, but the configuration expects "
                        "geometry_msgs/msg/PoseStamped") in err


def test_one_tf_topic_with_two_child_frames_is_state_and_reference(tmp_path, capsys):
    """An estimate and its ground truth as two child frames of one /tf: compared, and the
    same run as with each on its own topic (the reference part of a message first)."""
    n = 900
    t = 1.7e9 + np.arange(n) * 0.02
    rng = np.random.default_rng(2)
    gt = np.stack([0.5 * np.arange(n) * 0.02, np.sin(0.02 * np.arange(n)), np.zeros(n)], 1)
    est = gt + np.cumsum(0.002 * rng.standard_normal((n, 3)), axis=0)

    def tr(k, child, pos):
        return (t[k], "world", child, tuple(pos[k]))

    shared = write_bag2(tmp_path / "shared", {"/tf": ("tf2_msgs/msg/TFMessage", [
        (int(t[k] * 1e9), tf_message(TS2, [tr(k, "base_link", est), tr(k, "base_link_gt", gt)]))
        for k in range(n)])})
    apart = write_bag2(tmp_path / "apart", {
        "/tf_gt": ("tf2_msgs/msg/TFMessage", [(int(t[k] * 1e9), tf_message(
            TS2, [tr(k, "base_link_gt", gt)])) for k in range(n)]),
        "/tf_est": ("tf2_msgs/msg/TFMessage", [(int(t[k] * 1e9) + 1, tf_message(
            TS2, [tr(k, "base_link", est)])) for k in range(n)])})
    args = ["--state-tf-child", "base_link", "--reference-tf-child", "base_link_gt",
            "--components", "position", "--tolerance", "position=0.05", "--quiet"]
    rc, _, err = replay([str(shared), "--out", str(tmp_path / "o1"), "--state-topic", "/tf",
                         "--reference-topic", "/tf", *args], capsys)
    assert rc == 0, err
    rc, _, err = replay([str(apart), "--out", str(tmp_path / "o2"), "--state-topic", "/tf_est",
                         "--reference-topic", "/tf_gt", *args], capsys)
    assert rc == 0, err
    a, b = ((tmp_path / o / "indicators.csv").read_bytes() for o in ("o1", "o2"))
    assert a == b and len(a.splitlines()) > 800
    s = json.loads((tmp_path / "o1" / "summary.json").read_text())
    assert s["n_read"] == s["n_claimed"] == n  # each message read once, counted once
    lv = np.array([float(r[1]) for r in csv_rows(tmp_path / "o1" / "indicators.csv")[1:]])
    np.testing.assert_allclose(np.exp(lv[1:]), np.linalg.norm(est - gt, axis=1)[-len(lv) + 1:]
                               / 0.05, rtol=1e-9)
    # the same child frame for both (or none given): dX would be zero, refused
    for extra in (["--state-tf-child", "base_link", "--reference-tf-child", "base_link"], []):
        a2 = [x for x in args if x not in ("--state-tf-child", "base_link",
                                           "--reference-tf-child", "base_link_gt")]
        rc, _, err = replay([str(shared), "--out", str(tmp_path / "o3"), "--state-topic",
                             "/tf", "--reference-topic", "/tf", *a2, *extra], capsys)
        assert rc == 2 and "same topic" in err and "--reference-tf-child" in err, err


@pytest.mark.parametrize("kind", ["tf", "imu", "navsat"])
def test_new_input_types_replay(tmp_path, capsys, kind):
    n = 800
    t = 1.7e9 + np.arange(n) * 0.02
    rng = np.random.default_rng(1)
    if kind == "tf":
        trs = [(t[k], "odom", "base_link", (0.1 * k * 0.02, 0, 0)) for k in range(n)]
        st = [(int(t[k] * 1e9), tf_message(TS2, [trs[k], (t[k], "odom", "wheel",
                                                           (0, 0, 1))])) for k in range(n)]
        rf = [(int(t[k] * 1e9) + 10, tf_message(TS2, [(t[k], "odom", "goal",
                                                       (0.1 * k * 0.02 + 0.3, 0, 0))]))
              for k in range(n)]
        streams = {"/tf_state": ("tf2_msgs/msg/TFMessage", st),
                   "/tf_goal": ("tf2_msgs/msg/TFMessage", rf)}
        args = ["--state-tf-child", "base_link", "--reference-tf-child", "goal",
                "--components", "position", "--tolerance", "position=0.1"]
        expect = math.log(3.0)  # ||dX|| = 0.3 m / 0.1 m
    elif kind == "imu":
        q = [(0, 0, math.sin(0.01 * k), math.cos(0.01 * k)) for k in range(n)]
        st = [(int(t[k] * 1e9), imu(TS2, t[k], q[k], (0, 0, 0.5))) for k in range(n)]
        rf = [(int(t[k] * 1e9) + 10, imu(TS2, t[k], q[k], (0, 0, 0.4))) for k in range(n)]
        streams = {"/imu": ("sensor_msgs/msg/Imu", st), "/imu_ref": ("sensor_msgs/msg/Imu", rf)}
        args = ["--components", "attitude,angular_rate", "--tolerance",
                "attitude=0.1,angular_rate=0.05"]
        expect = math.log(2.0)  # rate error 0.1 rad/s at 0.05
    else:
        lat = 48.0 + 1e-5 * np.arange(n)  # north at ~1.1 m a step
        st = [(int(t[k] * 1e9), navsatfix(TS2, t[k], lat[k], 11.0, 500.0,
                                          status=-1 if k < 10 else 0)) for k in range(n)]
        rf = [(int(t[k] * 1e9) + 10, navsatfix(TS2, t[k], lat[k], 11.0 + 2e-5, 500.0))
              for k in range(n)]
        streams = {"/fix": ("sensor_msgs/msg/NavSatFix", st),
                   "/fix_rtk": ("sensor_msgs/msg/NavSatFix", rf)}
        args = ["--components", "position", "--tolerance", "position=1.0"]
        expect = None
    topics = list(streams)
    bag = write_bag2(tmp_path / "bag", streams)
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), "--state-topic", topics[0],
                         "--reference-topic", topics[1], "--quiet", *args], capsys)
    assert rc == 0, err
    rows = csv_rows(tmp_path / "o" / "indicators.csv")
    lv = np.array([float(r[1]) for r in rows[1:]])
    if expect is not None:  # the first sample holds a single reference: from the second on
        np.testing.assert_allclose(lv[1:], expect, atol=1e-6)
    else:  # 2e-5 deg of longitude east: (N + h) cos(lat) dlon on WGS-84, one shared origin
        s = json.loads((tmp_path / "o" / "summary.json").read_text())
        assert s["rejected_reasons"]["state"] == {"no_fix": 10}
        la = np.radians(lat[11:])  # the samples (the first fix without a reference dropped)
        e2 = 1 / 298.257223563 * (2 - 1 / 298.257223563)
        east = (6378137.0 / np.sqrt(1 - e2 * np.sin(la) ** 2) + 500.0) * np.cos(la) * \
            np.radians(2e-5)
        np.testing.assert_allclose(np.exp(lv[-len(east):]), east, rtol=1e-6)
    assert rng is not None


# -- PX4 ULog -------------------------------------------------------------------------------
def px4_log(path, n=3000, diverge_at=None):
    t_us = (np.arange(n) * 20_000 + 1_000_000).astype(np.uint64)
    tau = np.arange(n) * 0.02
    sp = {"x": 5 * np.sin(0.3 * tau), "y": np.zeros(n), "z": -10 + 0 * tau,
          "vx": 1.5 * np.cos(0.3 * tau), "vy": np.zeros(n), "vz": np.zeros(n)}
    pre = tau < 4.0  # before take-off the setpoints are NaN
    for k in sp:
        sp[k] = np.where(pre, np.nan, sp[k])
    rng = np.random.default_rng(3)
    lp = {k: np.nan_to_num(v, nan=0.0) + 0.02 * rng.standard_normal(n) for k, v in sp.items()}
    if diverge_at is not None:
        lp["x"] += np.where(tau > diverge_at, 0.3 * np.exp(0.9 * (tau - diverge_at)), 0.0)
    return write_ulog(path, {"vehicle_local_position": {"timestamp": t_us, **lp},
                             "vehicle_local_position_setpoint": {"timestamp": t_us + 5, **sp}})


def test_px4_ulog_replays_with_nan_setpoints_rejected(tmp_path, capsys):
    pytest.importorskip("pyulog")
    log = px4_log(tmp_path / "flight.ulg", diverge_at=40.0)
    rc, _, err = replay([str(log), "--out", str(tmp_path / "o"), "--components",
                         "position,velocity", "--tolerance", "position=0.5,velocity=0.5",
                         "--quiet", "--write-bag"], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["topics"]["state"] == "vehicle_local_position"
    # every setpoint field NaN together (before take-off): 'unset', not blamed on position
    assert s["rejected_reasons"]["reference"] == {"unset": 200}
    # the first state comes before any setpoint; the next 200 after NaN ones
    assert s["n_rejected"]["no_reference"] == 1 and s["n_rejected"]["invalid_reference"] == 200
    onset = 41.0 - s["t_start"]  # divergence at 40 s of flight, the log starts at 1 s
    assert s["alarm"] is True
    assert onset < s["alarm_intervals_since_start"][0][0] < onset + 2.0
    assert (tmp_path / "o" / "falm_mcap").is_dir()
    rc, out, _ = replay([str(log), "--list"], capsys)
    assert rc == 0 and "vehicle_local_position_setpoint" in out


@pytest.mark.parametrize("blank", ["all", "z"])
def test_px4_nan_setpoints_get_the_hint_their_cause_calls_for(tmp_path, capsys, blank):
    """All six setpoint fields NaN together: the source set nothing (leaving one component
    out would not help); only z NaN: an uncontrolled axis, leave that component out."""
    pytest.importorskip("pyulog")
    n = 3000
    t_us = (np.arange(n) * 20_000 + 1_000_000).astype(np.uint64)
    tau = np.arange(n) * 0.02
    sp = {"x": 5 * np.sin(0.3 * tau), "y": np.zeros(n), "z": np.full(n, -10.0),
          "vx": 1.5 * np.cos(0.3 * tau), "vy": np.zeros(n), "vz": np.zeros(n)}
    lp = {k: v + 0.02 * np.random.default_rng(1).standard_normal(n) for k, v in sp.items()}
    off = tau < 36.0  # most of the log
    for k in (sp if blank == "all" else ("z", "vz")):
        sp[k] = np.where(off, np.nan, sp[k])
    log = write_ulog(tmp_path / "f.ulg", {
        "vehicle_local_position": {"timestamp": t_us, **lp},
        "vehicle_local_position_setpoint": {"timestamp": t_us + 5, **sp}})
    rc, out, err = replay([str(log), "--out", str(tmp_path / "o"), "--components",
                           "position,velocity", "--tolerance", "position=0.5,velocity=0.5"],
                          capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    hint = [w for w in s["warnings"] if "rejected" in w]
    assert len(hint) == 1 and len(hint[0]) <= 200 and hint[0] in out, s["warnings"]
    if blank == "all":
        assert s["rejected_reasons"]["reference"] == {"unset": int(off.sum())}
        assert "set nothing" in hint[0] and "uncontrolled axis" not in hint[0]
    else:
        assert s["rejected_reasons"]["reference"] == {"position": int(off.sum())}
        assert "uncontrolled axis" in hint[0] and "set nothing" not in hint[0]


# -- no input gives exit 0 with nothing computed ------------------------------------------------
@pytest.mark.skipif(not FIXTURES.is_dir(), reason=f"fixture bags not found at {FIXTURES}")
def test_no_fixture_bag_and_topic_pair_gives_exit_0(tmp_path, capsys):
    from falm_monitor.io.logs.bags import open_log

    for bag in sorted(FIXTURES.iterdir()):
        if not bag.is_dir():
            continue
        try:
            with open_log(bag) as src:
                topics = sorted(src.topics)
        except Exception:
            topics = []
        pairs = [(a, b) for a in topics for b in topics][:12] or [("state", "reference")]
        for a, b in pairs:
            rc, out, err = replay([str(bag), "--out", str(tmp_path / "o"), "--overwrite",
                                   "--state-topic", a, "--reference-topic", b, "--quiet"],
                                  capsys)
            assert rc == 2 and err.count("\n") == 1, (bag.name, a, b, err)


@pytest.mark.parametrize("cut", [0.25, 0.5, 0.75, -3])
def test_a_truncated_ulog_keeps_its_prefix_and_says_incomplete(tmp_path, capsys, cut):
    """Cut at a fraction of its size or a few bytes short: exit 3, complete false, the prefix."""
    pytest.importorskip("pyulog")
    log = px4_log(tmp_path / "flight.ulg")
    raw = log.read_bytes()
    k = len(raw) + cut if cut < 0 else int(cut * len(raw))
    cutlog = tmp_path / "cut.ulg"
    cutlog.write_bytes(raw[:k])
    args = ["--components", "position,velocity", "--tolerance", "position=0.5,velocity=0.5",
            "--quiet"]
    rc, _, err = replay([str(log), "--out", str(tmp_path / "full"), *args], capsys)
    assert rc == 0, err
    full = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert full["complete"] is True
    rc, _, err = replay([str(cutlog), "--out", str(tmp_path / "o"), *args], capsys)
    assert rc == 3 and err.count("\n") == 1 and "truncated" in err, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["status"] == "incomplete" and s["complete"] is False
    n, n_full = (x["n_state"] + x["n_reference"] for x in (s, full))
    assert 0 < n < n_full  # a few bytes short: the last message lost
    if cut > 0:
        assert abs(s["n_state"] / full["n_state"] - cut) < 0.1


def test_refusals_are_one_short_line_with_the_fix(tmp_path, capsys):
    """An empty bag, a type without the default components, many topics, an unknown type."""
    t, ref, vel, st = track(n=100)
    S = TS2.types["std_msgs/msg/String"]
    empty = write_bag2(tmp_path / "empty", {})
    poses = write_bag2(tmp_path / "poses", {
        "/s": ("geometry_msgs/msg/PoseStamped",
               [(int(t[k] * 1e9), pose_stamped(TS2, t[k], st[k])) for k in range(100)]),
        "/r": ("geometry_msgs/msg/PoseStamped",
               [(int(t[k] * 1e9), pose_stamped(TS2, t[k], ref[k])) for k in range(100)]),
        **{f"/topic_with_a_long_name_{i:02d}": ("std_msgs/msg/String", [(int(t[0] * 1e9),
                                                                          S(data="x"))])
           for i in range(30)}})
    strings = write_bag2(tmp_path / "strings", {
        f"/log_{i}": ("std_msgs/msg/String", [(int(t[0] * 1e9), S(data="x"))]) for i in range(3)})
    cases = [([str(empty)], "holds no topics at all"),
             ([str(strings)], "none of the 3 topics has a type the monitor reads"),
             ([str(poses), "--state-topic", "/s", "--reference-topic", "/r"],
              "--components position,attitude"),
             ([str(poses)], "several pairings are possible"),
             ([str(poses), "--state-topic", "/x", "--reference-topic", "/r"], "more (--list)"),
             ([str(poses), "--state-topic", "/s", "--reference-topic",
               "/topic_with_a_long_name_00"], "supported types: falm replay --help")]
    for args, words in cases:
        rc, _, err = replay([*args, "--out", str(tmp_path / "o"), "--overwrite"], capsys)
        line = err.rstrip("\n").replace(str(tmp_path), "")
        assert rc == 2 and err.count("\n") == 1 and words in err, err
        assert len(line) <= 200, (len(line), line)


def test_no_topics_given_the_obvious_pairing_is_replayed_and_said(tmp_path, capsys):
    """A first run names no topics: the one clear pairing runs, said; else one line naming it."""
    t, ref, vel, st = track(n=700)  # 14 s: the default 10 s window fills
    streams = {"/robot/odom": ("nav_msgs/msg/Odometry",
                               [(int(t[k] * 1e9), odometry(TS2, t[k], st[k], vel=vel[k]))
                                for k in range(len(t))]),
               "/vicon/robot": ("geometry_msgs/msg/PoseStamped",
                                [(int(t[k] * 1e9), pose_stamped(TS2, t[k], ref[k]))
                                 for k in range(len(t))])}
    bag = write_bag2(tmp_path / "bag", streams)
    rc, out, err = replay([str(bag), "--out", str(tmp_path / "o")], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert (s["topics"]["state"], s["topics"]["reference"]) == ("/robot/odom", "/vicon/robot")
    assert s["config"]["components"] == ["position", "attitude"]  # what both types carry
    assert any("no topics given: comparing /robot/odom (state) with /vicon/robot" in w
               for w in s["warnings"]) and "no topics given" in out
    # two estimates with nothing in their names to tell them apart: one line, the command
    amb = write_bag2(tmp_path / "amb", {
        "/a/pose": streams["/vicon/robot"], "/b/pose": streams["/vicon/robot"],
        "/c/pose": streams["/vicon/robot"]})
    rc, _, err = replay([str(amb), "--out", str(tmp_path / "o2")], capsys)
    assert rc == 2 and err.count("\n") == 1 and len(err.replace(str(tmp_path), "")) <= 201
    assert "--state-topic /a/pose --reference-topic /b/pose" in err


def test_no_topics_given_the_pairing_chosen_names_the_others_and_the_refusals_name_it(
        tmp_path, capsys):
    """Two estimates against one truth (ORB-SLAM and S-PTAM): the one run is said with the
    other; a frame refusal names the topics it compared; an empty bag is called empty."""
    t, ref, vel, st = track(n=700)
    pose = [(int(t[k] * 1e9), pose_stamped(TS2, t[k], ref[k])) for k in range(len(t))]
    odom = [(int(t[k] * 1e9), odometry(TS2, t[k], st[k], vel=vel[k])) for k in range(len(t))]
    bag = write_bag2(tmp_path / "bag", {
        "/orb_slam/odom": ("nav_msgs/msg/Odometry", odom),
        "/sptam/pose": ("geometry_msgs/msg/PoseStamped", pose[::2]),
        "/ground_truth/pose": ("geometry_msgs/msg/PoseStamped", pose)})
    rc, out, err = replay([str(bag), "--out", str(tmp_path / "o")], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    note = next(w for w in s["warnings"] if w.startswith("no topics given"))
    assert "comparing /orb_slam/odom (state) with /ground_truth/pose" in note
    assert "also possible (state / reference): " in note
    assert "/sptam/pose / /ground_truth/pose" in note
    # frames that differ: the refusal says which pairing it compared
    other = [(ns, pose_stamped(TS2, tt, p, frame="odom")) for (ns, _), tt, p in
             zip(pose, t, ref)]
    bag2 = write_bag2(tmp_path / "bag2", {"/robot/odom": ("nav_msgs/msg/Odometry", odom),
                                          "/vicon/robot": ("geometry_msgs/msg/PoseStamped",
                                                           other)})
    rc, _, err = replay([str(bag2), "--out", str(tmp_path / "o2")], capsys)
    assert rc == 2 and "state /robot/odom in frame 'map'" in err, err
    assert "reference /vicon/robot in 'odom'" in err
    assert len(err.rstrip("\n").replace(str(tmp_path), "")) <= 200
    # a bag whose topics hold no message
    empty = write_bag2(tmp_path / "empty", {"/a": ("nav_msgs/msg/Odometry", []),
                                            "/b": ("geometry_msgs/msg/PoseStamped", [])})
    rc, _, err = replay([str(empty), "--out", str(tmp_path / "o3")], capsys)
    assert rc == 2 and "the log is empty: its 2 topic(s) hold no message" in err, err


def test_a_state_without_velocity_is_not_compared_as_zero_velocity(tmp_path, capsys):
    """An estimate format that leaves the twist 0: refused with the components to compare."""
    t, ref, vel, st = track(n=400)
    streams = odom_streams(TS2, t, ref, vel, st)
    topic, (kind, msgs) = "/robot/state", streams["/robot/state"]
    streams[topic] = (kind, [(ns, odometry(TS2, t[k], st[k])) for k, (ns, _m) in
                             enumerate(msgs)])  # zero twist
    bag = write_bag2(tmp_path / "bag", streams)
    args = [str(bag), "--state-topic", "/robot/state", "--reference-topic",
            "/robot/reference", "--quiet"]
    rc, _, err = replay([*args, "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and err.count("\n") == 1, err
    assert "state's velocity is 0 in every message" in err and "--components position" in err
    # asked for: compared, and said
    rc, _, err = replay([*args, "--components", "position,velocity", "--out",
                         str(tmp_path / "o2")], capsys)
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert any("velocity is 0 in every message" in w for w in s["warnings"])


def test_px4_list_says_what_each_topic_can_be(tmp_path, capsys):
    """The pair the replay picks is marked, other topics have no frame, zero stamps are not
    a range, and a topic logged twice says which instance is read."""
    pytest.importorskip("pyulog")
    n = 200
    t_us = (np.arange(n) * 20_000 + 1_000_000).astype(np.uint64)
    f = {"x": np.zeros(n), "y": np.zeros(n), "z": np.zeros(n), "vx": np.zeros(n),
         "vy": np.zeros(n), "vz": np.zeros(n)}
    batt = t_us.copy()
    batt[:5] = 0  # not set before the clock started
    log = write_ulog(tmp_path / "f.ulg", {
        "vehicle_local_position": {"timestamp": t_us, **f},
        "vehicle_local_position_setpoint": {"timestamp": t_us + 5, **f},
        "battery_status": {"timestamp": batt, "voltage": np.full(n, 16.0)},
        "sensor_gps": {"timestamp": t_us, "alt": np.zeros(n)},
        "sensor_gps#1": {"timestamp": t_us, "alt": np.zeros(n)}})
    rc, out, _ = replay([str(log), "--list"], capsys)
    assert rc == 0
    rows = {ln.split()[0]: ln for ln in out.splitlines() if ln and not ln.startswith("(")}
    assert "state (kinematics)" in rows["vehicle_local_position"]
    assert "reference (kinematics)" in rows["vehicle_local_position_setpoint"]
    assert "px4_local_ned" in rows["vehicle_local_position"]
    assert "px4_local_ned" not in rows["battery_status"]
    assert "0.000.." not in rows["battery_status"] and "1.100.." in rows["battery_status"]
    assert "instance 0 of 2" in rows["sensor_gps"]
    rate = float(rows["battery_status"].split()[3])
    assert rate == pytest.approx(50.0, rel=0.01)


def test_no_line_the_replay_prints_is_over_200_characters(tmp_path, capsys):
    """Every refusal and every note this test knows how to cause, measured: each refusal
    is one line, and no line (the log's path left out) is over 200 characters."""
    t, ref, vel, st = track(n=700)
    names = "/a_rather_long_namespace/of_a_vehicle/state_estimate_odometry_filtered"
    long_frames = ("a_long_odometry_frame_name_of_the_estimator", "a_long_mocap_frame_name")
    bags = {
        "frames": write_bag2(tmp_path / "frames", odom_streams(TS2, t, ref, vel, st,
                                                               frames=long_frames)),
        "offset": write_bag2(tmp_path / "offset", odom_streams(TS2, t, ref, vel, st,
                                                               state_t=t - 1.7e9)),
        "plain": write_bag2(tmp_path / "plain", odom_streams(TS2, t, ref, vel, st)),
        "short": write_bag2(tmp_path / "short", odom_streams(TS2, t[:200], ref, vel, st)),
        "long_names": write_bag2(tmp_path / "names", {
            names: ("nav_msgs/msg/Odometry", odom_streams(TS2, t, ref, vel, st)[
                "/robot/state"][1])}),
    }
    plain = str(bags["plain"])
    refusals = [
        [str(bags["frames"]), *ARGS],
        [str(bags["offset"]), *ARGS],
        [str(bags["offset"]), *ARGS, "--time-offset", "5"],
        [plain, *ARGS[:2], "--reference-topic", "/robot/state", *ARGS[4:]],
        [plain, "--state-topic", "/nope" * 20, *ARGS[2:]],
        [plain, *ARGS, "--state-type", "geometry_msgs/msg/PoseStamped"],
        [str(bags["short"]), *ARGS],
        [plain, *ARGS, "--set", "window_s=-1"],
        [plain, *ARGS, "--set", "no_such_parameter=1"],
        [plain, *ARGS, "--tolerance", "attitude=0.1"],
        [plain, *ARGS, "--align", "se3", "--components", "velocity", "--tolerance",
         "velocity=0.1"],
        [str(bags["long_names"]), "--reference-topic", names],
        [str(tmp_path / "does_not_exist")],
    ]
    for args in refusals:
        rc, out, err = replay([*args, "--out", str(tmp_path / "o"), "--overwrite"], capsys)
        assert rc == 2 and err.count("\n") == 1, (args, err)
        line = err.rstrip("\n").replace(str(tmp_path), "")
        assert len(line) <= 200, (len(line), line)
    # notes of runs that compute: every printed line short as well
    notes = [[str(bags["frames"]), *ARGS[:-1], "--frame-policy", "ignore", "--planar"],
             [plain, *ARGS[:-1], "--align", "se3", "--set", "reference_wait_s=0"]]
    for args in notes:
        rc, out, err = replay([*args, "--out", str(tmp_path / "o"), "--overwrite"], capsys)
        assert rc == 0, err
        for ln in (out + err).splitlines():
            ln = ln.replace(str(tmp_path), "")
            assert len(ln) <= 200, (len(ln), ln)
