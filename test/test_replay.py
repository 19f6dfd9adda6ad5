"""`falm replay`: parity with the node pipeline, outputs, gating and bad input."""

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
from parity import close
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from falm_monitor.cli import main
from falm_monitor.config import MonitorConfig
from falm_monitor.core.pipeline import MonitorPipeline
from falm_monitor.core.status import INDICATOR_LABELS
from falm_monitor.estimator.records import INDICATORS
from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag
from falm_monitor.replay import CSV_COLUMNS, replay_bag

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parent / "shared" / "data" / "rosbag2-fixtures"
needs_fixtures = pytest.mark.skipif(not FIXTURES.is_dir(),
                                    reason=f"rosbag2 fixture bags not found at {FIXTURES}")
TS = get_typestore(Stores.ROS2_JAZZY)


def flight(n=4000, rate=50.0, seed=0, diverge_at=None, nan_at=()):
    """Reference and state series of a vehicle moving at 30 m/s, tracking noise 0.2 m."""
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.arange(n) / rate  # epoch stamps
    tau = t - 1.7e9
    pos = np.stack([30.0 * tau, np.zeros(n), 100.0 - 0.5 * tau], axis=1)
    vel = np.tile([30.0, 0.0, -0.5], (n, 1))
    ref = OdometrySeries(t, pos, vel)
    d = 0.2 * rng.standard_normal((n, 3))
    if diverge_at is not None:
        tau = np.maximum(t - 1.7e9 - diverge_at, 0.0)
        d[:, 0] += np.where(tau > 0, 2.0 * np.exp(0.7 * tau), 0.0)
    st_pos = pos + d
    st_vel = vel + 0.1 * rng.standard_normal((n, 3))
    for k in nan_at:
        st_pos[k, 1] = np.nan
    return ref, OdometrySeries(t, st_pos, st_vel)


def make_bag(path, storage="mcap", **kw):
    ref, st = flight(**kw)
    return write_odometry_bag(path, {"/lander/reference": ref, "/lander/state": st},
                              storage=storage, receive_delay_s=0.002)


CFG = MonitorConfig(state_topic="state", reference_topic="reference").with_values(
    window_s=1.0, amplitude_floor=1.5, hold_s=0.2)


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(CSV_COLUMNS)
    return np.array(rows[1:], dtype=float)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_equals_node_pipeline(tmp_path, storage):
    bag = make_bag(tmp_path / "bag", storage, diverge_at=60.0, nan_at=(5, 600))
    s = replay_bag(bag, CFG, tmp_path / "out")
    got = read_csv(tmp_path / "out" / "indicators.csv")
    # the node's path: deserialised message objects, one at a time, in bag order
    pipe = MonitorPipeline(CFG)
    rows = []
    with AnyReader([bag], default_typestore=TS) as reader:
        for conn, ts, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic.endswith("reference"):
                out = pipe.on_reference(msg, ts * 1e-9)
            else:
                out = pipe.on_state(msg, ts * 1e-9)
            rows += [[r.t] + [float(getattr(r, c)) for c in CSV_COLUMNS[1:]] for r in out]
    rows += [[r.t] + [float(getattr(r, c)) for c in CSV_COLUMNS[1:]] for r in pipe.flush()]
    ref = np.array(rows)
    assert got.shape == ref.shape
    np.testing.assert_array_equal(got[:, 0], ref[:, 0])  # %.17g round-trips exactly
    # the flags (the table says which) exactly; the floats to 12 significant digits,
    # values near a column's rounding floor (alpha near 0) against the column's scale,
    # as in the estimator's parity tests. Columns found by the table, never by position
    for j, spec in enumerate(INDICATORS, start=1):
        if spec.flag:
            np.testing.assert_array_equal(got[:, j], ref[:, j], spec.name)
            continue
        fin = np.isfinite(ref[:, j])
        np.testing.assert_array_equal(np.isfinite(got[:, j]), fin, spec.name)
        assert close(spec.name, ref[fin, j], got[fin, j]), spec.name
    assert s.n_state == 4000 and s.n_reference == 4000
    assert s.n_rejected["bad_state"] == 2
    assert s.alarm is True and s.alarm_intervals[0][2] == "growth"
    assert 60.0 <= s.alarm_intervals[0][0] - 1.7e9 <= 60.0 + 1.0 + 0.2
    assert s.alpha_max > 0.5 and s.n_samples == len(got)


def test_outputs_are_deterministic_and_complete(tmp_path):
    bag = make_bag(tmp_path / "bag", n=2000)
    outs = []
    for k in range(2):
        assert main(["replay", str(bag), "--out", str(tmp_path / f"o{k}"), "--quiet"]) == 0
        outs.append(tmp_path / f"o{k}")
    for name in ("indicators.csv", "summary.json"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes()
    s = json.loads((outs[0] / "summary.json").read_text())
    for key in ("alpha_max", "alpha_mean", "instability_frequency", "cumulative_instability",
                "beta_max", "j_risk_min", "p_bound_max", "alarm", "alarm_intervals", "n_state",
                "n_reference", "n_samples", "n_rejected", "duration_s", "topics", "config"):
        assert key in s, key
    assert s["topics"]["state"] == "/lander/state"
    assert s["alarm"] is False and s["duration_s"] == pytest.approx(39.98, abs=1e-6)


def test_fail_on_alarm_junit_and_ranking(tmp_path, capsys):
    calm = make_bag(tmp_path / "calm", n=3000)
    bad = make_bag(tmp_path / "bad", n=3000, diverge_at=40.0)
    junit = tmp_path / "r.xml"
    rc = main(["replay", str(calm), str(bad), "--out", str(tmp_path / "o"), "--junit",
               str(junit), "--fail-on-alarm"])
    assert rc == 1
    out = capsys.readouterr().out
    assert "ranked by transient risk" in out
    rank_lines = [ln for ln in out.splitlines() if ln.strip().startswith(("1 ", "2 "))]
    assert "calm" in rank_lines[0] and "bad" in rank_lines[1]
    assert (tmp_path / "o" / "calm" / "summary.json").exists()
    assert (tmp_path / "o" / "bad" / "indicators.csv").exists()
    xml = junit.read_text()
    assert xml.count("<testcase") == 2 and xml.count("<failure") == 1
    assert main(["replay", str(calm), "--out", str(tmp_path / "o2"), "--quiet",
                 "--fail-on-alarm"]) == 0
    # the ranking's J_risk (of the run's means) is told apart from the logs' own
    assert "not the same number" in out and "j_risk_mean_stable" in out


def test_the_terminal_summary_explains_its_counts_and_summarises_many_intervals(tmp_path):
    """n_samples and n_valid say what they count; 36 warning intervals are a count, the
    total time and the longest three, and where all of them are, not 36 lines."""
    from falm_monitor.io.results.terminal import INTERVALS_INLINE, LONGEST, format_summary

    bag = make_bag(tmp_path / "bag", n=2000)
    assert main(["replay", str(bag), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    from falm_monitor.core.result import RunResult

    lines = format_summary(RunResult.from_json(s)).splitlines()
    n_samples = next(ln for ln in lines if ln.split()[0] == "n_samples")
    n_valid = next(ln for ln in lines if ln.split()[0] == "n_valid")
    assert "paired with a reference" in n_samples and "filled window" in n_valid
    spans = [[1.0 * k, 1.0 * k + 0.1 + 0.01 * (k % 7)] for k in range(36)]
    few = format_summary(RunResult.from_json(
        {**s, "warning_intervals_since_start": spans[:INTERVALS_INLINE]}))
    assert sum(ln.startswith("  warning ") for ln in few.splitlines()) == INTERVALS_INLINE
    many = format_summary(RunResult.from_json(
        {**s, "warning_intervals_since_start": spans})).splitlines()
    listed = [ln for ln in many if ln.strip().startswith("warning ") and ".." in ln]
    assert len(listed) == LONGEST
    head = next(ln for ln in many if "warning intervals:" in ln)
    total = sum(b - a for a, b in spans)
    assert f"36, {total:.3f} s in all" in head
    longest = sorted(spans, key=lambda sp: sp[0] - sp[1])[:LONGEST]
    for a, b in longest:
        assert any(f"{a:.3f} s .. {b:.3f} s" in ln for ln in listed)
    assert any("summary.json warning_intervals_since_start" in ln for ln in many)


def test_write_bag_holds_the_node_topics(tmp_path):
    bag = make_bag(tmp_path / "bag", n=1500, diverge_at=20.0)
    replay_bag(bag, CFG, tmp_path / "o", write_bag=True)
    csvd = read_csv(tmp_path / "o" / "indicators.csv")
    with AnyReader([tmp_path / "o" / "falm_mcap"]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics["/falm/alpha"] == "std_msgs/msg/Float64"
        assert topics["/falm/alarm"] == "std_msgs/msg/Bool"
        assert topics["/falm/indicators"] == "std_msgs/msg/Float64MultiArray"
        alpha = [reader.deserialize(raw, c.msgtype).data for c, _, raw in
                 reader.messages([c for c in reader.connections if c.topic == "/falm/alpha"])]
        alarm = [reader.deserialize(raw, c.msgtype).data for c, _, raw in
                 reader.messages([c for c in reader.connections if c.topic == "/falm/alarm"])]
        level = [reader.deserialize(raw, c.msgtype).data for c, _, raw in
                 reader.messages([c for c in reader.connections if c.topic == "/falm/level"])]
        ind = [reader.deserialize(raw, c.msgtype) for c, _, raw in
               reader.messages([c for c in reader.connections
                                if c.topic == "/falm/indicators"])][:1]
    names = list(CSV_COLUMNS)
    valid = csvd[:, names.index("valid")] == 1
    # what the node publishes: alpha only while the window is valid (never NaN) ...
    np.testing.assert_allclose(np.array(alpha), csvd[valid, names.index("alpha")], rtol=1e-11)
    assert np.isfinite(alpha).all() and 0 < len(alpha) < len(csvd)
    # ... and alarm and level when they change (the level the indicators say, not 0)
    a, lv = csvd[:, names.index("alarm")], csvd[:, names.index("level")]
    assert alarm == [bool(a[0])] + [bool(x) for x, y in zip(a[1:], a[:-1]) if x != y]
    assert level == [int(lv[0])] + [int(x) for x, y in zip(lv[1:], lv[:-1]) if x != y]
    assert True in alarm and 2 in level
    # the node's falm/indicators layout (t first): one layout for the topic everywhere
    assert [d.label for d in ind[0].layout.dim] == list(INDICATOR_LABELS)
    assert [d.label for d in ind[0].layout.dim][1:4] == ["log_norm", "alpha_inst", "alpha"]


def run_cli(args, capsys):
    rc = main(args)
    err = capsys.readouterr().err
    return rc, err


@needs_fixtures
@pytest.mark.parametrize("name, args, match", [
    ("missing", [], "no such file"),
    ("wrong_rmw_test_mcap", [], "wrong_format"),
    ("cdr_test_mcap", [], "none of the 2 topics has a type the monitor reads: /array_topic "
                          "[test_msgs/msg/Arrays], /test_topic [test_msgs/msg/BasicTypes]"),
    ("cdr_test_mcap", ["--state-topic", "state", "--reference-topic", "/test_topic"],
     "state topic 'state' is not in the bag; topics: /array_topic [test_msgs/msg/Arrays], "
     "/test_topic [test_msgs/msg/BasicTypes]"),
    # the type comes from the bag: an unsupported one is named, and where the list is
    ("cdr_test_sqlite3", ["--state-topic", "/test_topic", "--reference-topic", "/array_topic"],
     "has type test_msgs/msg/BasicTypes, which the monitor cannot read (the supported types: "
     "falm replay --help"),
    # a type the user sets must match the bag
    ("cdr_test_sqlite3", ["--state-topic", "/test_topic", "--reference-topic", "/array_topic",
                          "--state-type", "nav_msgs/msg/Odometry"],
     "has type test_msgs/msg/BasicTypes, but the configuration expects nav_msgs/msg/Odometry"),
    ("wbag_mcap", [], "none of the 8 topics has a type the monitor reads: AAA "
                      "[std_msgs/msg/String]"),
])
def test_real_bags_of_the_wrong_kind_are_refused_clearly(tmp_path, capsys, name, args, match):
    rc, err = run_cli(["replay", str(FIXTURES / name), "--out", str(tmp_path / "o"), *args],
                      capsys)
    assert rc == 2
    assert match in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_not_a_bag_truncated_corrupted_and_empty(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, err = run_cli(["replay", str(tmp_path / "empty"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "not a ROS 2 bag" in err
    # truncated mcap: half the file is its prefix (exit 3); cut inside its first chunk,
    # nothing to read (exit 2)
    bag = make_bag(tmp_path / "trunc", n=3000)
    f = next(bag.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    rc, err = run_cli(["replay", str(bag), "--out", str(tmp_path / "o1")], capsys)
    assert rc == 3 and "truncated" in err and err.count("\n") == 1
    f.write_bytes(data[:400])
    rc, err = run_cli(["replay", str(bag), "--out", str(tmp_path / "o1b")], capsys)
    assert rc == 2 and err.startswith("falm: error:") and err.count("\n") == 1
    assert "before its first whole message" in err
    # corrupted sqlite3: garbage over the database
    bag = make_bag(tmp_path / "corrupt", storage="sqlite3", n=1000)
    f = next(bag.glob("*.db3"))
    raw = bytearray(f.read_bytes())
    raw[100:4000] = b"\xff" * 3900
    f.write_bytes(bytes(raw))
    rc, err = run_cli(["replay", str(bag), "--out", str(tmp_path / "o2")], capsys)
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1
    # metadata claims messages, the storage file has none
    bag = make_bag(tmp_path / "claims", n=500)
    ref, st = flight(n=0)  # the same topics, no messages: a valid, empty storage file
    empty = write_odometry_bag(tmp_path / "emptybag", {"/lander/reference": ref,
                                                        "/lander/state": st})
    shutil.copyfile(next(empty.glob("*.mcap")), next(bag.glob("*.mcap")))
    rc, err = run_cli(["replay", str(bag), "--out", str(tmp_path / "o3")], capsys)
    assert rc == 2 and "none could be read" in err


def test_python_m_entry_and_help():
    out = subprocess.run([sys.executable, "-m", "falm_monitor", "replay", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert "--fail-on-alarm" in out and "--write-bag" in out
    bad = subprocess.run([sys.executable, "-m", "falm_monitor", "replay"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


def test_bad_config_is_exit_2(tmp_path, capsys):
    bag = make_bag(tmp_path / "bag", n=200)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("falm_monitor:\n  ros__parameters:\n    window_s: -1.0\n")
    rc, err = run_cli(["replay", str(bag), "--config", str(cfg)], capsys)
    assert rc == 2 and "window_s" in err and math.isfinite(1.0)


@pytest.mark.parametrize("mode", ["file", "message"])
def test_zstd_compressed_bags(tmp_path, mode, monkeypatch):
    """Both modes read alike; a file-compressed bag's decompressed copy never outlives the
    process (unlinked once open), and copies a killed replay left are swept."""
    import tempfile

    from falm_monitor.replay import open_source

    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmpd))
    stale = tmpd / "falm-bag-4194305-x"  # beyond Linux's pid_max: a process long gone
    stale.mkdir()
    (stale / "big.db3").write_bytes(b"0" * 1000)
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from falm_monitor.io.logs.simbags import OdometryEncoder

    ref, st = flight(n=600, diverge_at=5.0)
    path = tmp_path / f"zstd_{mode}"
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if mode == "message"
               else StoragePlugin.SQLITE3)
    w.set_compression(CompressionMode.FILE if mode == "file" else CompressionMode.MESSAGE,
                      CompressionFormat.ZSTD)
    w.open()
    cs = w.add_connection("/lander/state", "nav_msgs/msg/Odometry", typestore=TS)
    cr = w.add_connection("/lander/reference", "nav_msgs/msg/Odometry", typestore=TS)
    enc = OdometryEncoder()
    for (tr, pr, qr, vr, wr), (ts_, ps, qs, vs, ws) in zip(ref.rows(), st.rows()):
        ns = int(round(tr * 1e9))
        w.write(cr, ns, enc.encode(tr, pr, qr, vr, wr))
        w.write(cs, ns + 1000, enc.encode(ts_, ps, qs, vs, ws))
    w.close()
    plain = make_bag(tmp_path / "plain", n=600, diverge_at=5.0)
    with open_source(path) as src:
        assert len(src.topics) == 2 and not list(tmpd.iterdir())
    a = replay_bag(path, CFG, tmp_path / "oa")
    b = replay_bag(plain, CFG, tmp_path / "ob")
    assert a.n_samples == b.n_samples == 600 and a.alarm and b.alarm
    assert a.alpha_max == pytest.approx(b.alpha_max, rel=1e-9)


def test_summary_json_is_the_run_results_record(tmp_path):
    """summary.json is RunResult.to_json: every field of the record but what the process
    measured (the wall time), the optional ones only when set, and it reads back as the
    same record; the terminal table, JUnit and the fleet report format that record."""
    from dataclasses import fields

    from falm_monitor.core.result import NOT_WRITTEN, OPTIONAL, RunResult

    bag = make_bag(tmp_path / "bag", n=1500)
    res = replay_bag(bag, CFG, tmp_path / "o")
    on_disk = json.loads((tmp_path / "o" / "summary.json").read_text())
    names = {f.name for f in fields(RunResult)}
    assert set(on_disk) == {n for n in names - NOT_WRITTEN
                            if n not in OPTIONAL or getattr(res, n) is not None}
    assert res.wall_time_s > 0 and "wall_time_s" not in on_disk
    back = RunResult.from_json(on_disk)
    assert back.to_json() == on_disk == json.loads(json.dumps(res.to_json()))
    # the record is frozen: an output formats it, never changes it
    with pytest.raises(AttributeError):
        res.alarm = not res.alarm
