"""The fault matrix: every way the inputs break, and what the replay must do about each.

Cases (each a test, marked ``faultmatrix``; the terminal summary counts them):

* every log format cut short at several points (and a byte short);
* NaN and infinity in each field of each message type, on a share of the states;
* stamps late, duplicated, going back (a log recorded twice), one outlier;
* configurations that are hostile (can never alarm, aliases, unknown names);
* the replay killed with SIGKILL at several points, then run again.

What every case asserts: no traceback; an exit code that tells the truth (0 only
for a complete result, 3 only with a readable prefix marked incomplete, 2 with
one line of at most 200 characters); nothing written outside ``--out`` (no
temporary folder left beside it); no process left. ``make test`` runs the
matrix; ``make fuzz`` runs it with the property tests at many more examples.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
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
    transform,
    write_bag1,
    write_bag2,
    write_ulog,
)
from proctools import alive, descendants

from falm_monitor.cli import main

pytestmark = pytest.mark.faultmatrix
N = 300  # states (and references) per log: 6 s at 50 Hz
T0 = 1.7e9
# the logs are 6 s long: a 2 s window (these tests are about faults, not the window)
ARGS = ["--state-topic", "/state", "--reference-topic", "/ref", "--quiet", "--set",
        "window_s=2"]


def run(args, capsys):
    rc = main(["replay", *args])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err


def words(err: str, tmp: Path) -> int:
    """The length of a line's own words: the paths it names are the user's."""
    return len(err.rstrip("\n").replace(str(tmp), ""))


def assert_truthful(rc: int, err: str, out: Path, tmp: Path) -> dict | None:
    """The exit code, the line and the folder agree; nothing left beside --out."""
    assert rc in (0, 1, 2, 3), (rc, err)
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() \
        else None
    if rc == 0:
        assert s is not None and s["status"] == "ok" and s["complete"] is True, s
        assert s["n_valid"] > 0
    elif rc == 3:
        assert s["status"] == "incomplete" and s["complete"] is False and s["n_state"] > 0
        assert err.count("\n") == 1 and words(err, tmp) <= 200 and "incomplete" in err
    elif rc == 2:
        assert err.count("\n") == 1 and words(err, tmp) <= 200, err
        assert s is None or s["status"] == "failed"
    left = [p.name for p in tmp.iterdir() if ".part-" in p.name or ".old-" in p.name]
    assert not left, left
    return s


# -- logs of every format --------------------------------
def track(n=N):
    t = T0 + np.arange(n) * 0.02
    tau = t - T0
    pos = np.stack([3 * tau, np.sin(tau), 10 + 0 * tau], axis=1)
    return t, pos


def rosbag2(path: Path, storage="mcap", n=N) -> Path:
    t, pos = track(n)
    rng = np.random.default_rng(0)
    st = pos + 0.05 * rng.standard_normal(pos.shape)
    return write_bag2(path, {
        "/ref": ("nav_msgs/msg/Odometry",
                 [(round((a + 0.001) * 1e9), odometry(TS2, a, p)) for a, p in zip(t, pos)]),
        "/state": ("nav_msgs/msg/Odometry",
                   [(round((a + 0.002) * 1e9), odometry(TS2, a, p)) for a, p in zip(t, st)])},
        storage=storage)


def rosbag1(path: Path, n=N) -> Path:
    t, pos = track(n)
    st = pos + 0.05
    return write_bag1(path, {
        "/ref": ("nav_msgs/msg/Odometry",
                 [(round((a + 0.001) * 1e9), odometry(TS1, a, p)) for a, p in zip(t, pos)]),
        "/state": ("nav_msgs/msg/Odometry",
                   [(round((a + 0.002) * 1e9), odometry(TS1, a, p)) for a, p in zip(t, st)])})


def ulog(path: Path, n=N) -> Path:
    t_us = (np.arange(n) * 20_000 + 1_000_000).astype(np.uint64)
    f = {"x": np.linspace(0, 5, n), "y": np.zeros(n), "z": np.full(n, -10.0),
         "vx": np.ones(n), "vy": np.zeros(n), "vz": np.zeros(n)}
    return write_ulog(path, {"vehicle_local_position": {"timestamp": t_us, **f},
                             "vehicle_local_position_setpoint": {"timestamp": t_us + 5, **f}})


def split_mcap(path: Path, n=N) -> Path:
    """Two .mcap files without metadata.yaml (a Foxglove export, a split recording)."""
    a = rosbag2(path.with_name(path.name + "_a"), n=n // 2)
    path.mkdir()
    shutil.move(str(next(a.glob("*.mcap"))), path / "part_0.mcap")
    t, pos = track(n)
    b = write_bag2(path.with_name(path.name + "_b"), {
        "/ref": ("nav_msgs/msg/Odometry", [(round((x + 0.001) * 1e9), odometry(TS2, x, p))
                                           for x, p in zip(t[n // 2:], pos[n // 2:])]),
        "/state": ("nav_msgs/msg/Odometry", [(round((x + 0.002) * 1e9), odometry(TS2, x, p))
                                             for x, p in zip(t[n // 2:], pos[n // 2:])])})
    shutil.move(str(next(b.glob("*.mcap"))), path / "part_1.mcap")
    return path


FORMATS = {
    "mcap": (lambda p: rosbag2(p), lambda b: next(b.glob("*.mcap")), ARGS),
    "sqlite3": (lambda p: rosbag2(p, "sqlite3"), lambda b: next(b.glob("*.db3")), ARGS),
    "ros1": (lambda p: rosbag1(p.with_suffix(".bag")), lambda b: b, ARGS),
    "ulog": (lambda p: ulog(p.with_suffix(".ulg")), lambda b: b,
             ["--components", "position,velocity", "--quiet"]),
    "split_mcap": (split_mcap, lambda b: b / "part_1.mcap", ARGS),
}


@pytest.mark.parametrize("cut", [0.1, 0.5, 0.9, -1])
@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_every_format_cut_short(tmp_path, capsys, fmt, cut):
    make, storage_of, args = FORMATS[fmt]
    log = make(tmp_path / "log")
    f = storage_of(log)
    raw = f.read_bytes()
    f.write_bytes(raw[:len(raw) + cut if cut < 0 else int(cut * len(raw))])
    out = tmp_path / "o"
    rc, err = run([str(log), "--out", str(out), *args], capsys)
    s = assert_truthful(rc, err, out, tmp_path)
    # a log cut short passes for complete only when no message was lost (a byte of an
    # sqlite3 page's free space); else it is the prefix, marked, or refused
    assert rc in (2, 3) or s["n_state"] + s["n_reference"] == 2 * N, (rc, err, s)


# -- bad values in every field of every type --------------------------------
def _msgs(kind, t, pos, bad):
    """Messages of a type; ``bad``: (field, value, rows) to corrupt."""
    field, value, rows = bad
    out = []
    for k, (a, p) in enumerate(zip(t, pos)):
        p = list(p)
        q, v, w, stamp, lla = [0.0, 0.0, 0.0, 1.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.1], a, \
            [45.0 + p[0] * 1e-5, 7.0 + p[1] * 1e-5, 300.0 + p[2]]
        if k in rows:
            target = {"position": p, "quaternion": q, "velocity": v, "rate": w,
                      "lla": lla}.get(field)
            if target is not None:
                target[1 if field != "quaternion" else 0] = value
        if kind == "nav_msgs/msg/Odometry":
            m = odometry(TS2, stamp, p, q, v, w)
        elif kind == "geometry_msgs/msg/PoseStamped":
            m = pose_stamped(TS2, stamp, p, q)
        elif kind == "geometry_msgs/msg/PoseWithCovarianceStamped":
            m = pose_cov(TS2, stamp, p, q)
        elif kind == "geometry_msgs/msg/TransformStamped":
            m = transform(TS2, stamp, "map", "base_link", p, q)
        elif kind == "sensor_msgs/msg/Imu":
            m = imu(TS2, stamp, q, w, frame="map")
        else:
            m = navsatfix(TS2, stamp, *lla, frame="map")
        out.append(m)
    return out


FIELDS = {  # type -> (the fields it carries, the components compared)
    "nav_msgs/msg/Odometry": (("position", "quaternion", "velocity", "rate"),
                              "position,velocity,attitude,angular_rate"),
    "geometry_msgs/msg/PoseStamped": (("position", "quaternion"), "position,attitude"),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (("position", "quaternion"),
                                                    "position,attitude"),
    "geometry_msgs/msg/TransformStamped": (("position", "quaternion"),
                                           "position,attitude"),
    "sensor_msgs/msg/Imu": (("quaternion", "rate"), "attitude,angular_rate"),
    "sensor_msgs/msg/NavSatFix": (("lla",), "position"),
}
BAD_CASES = [(k, f, v) for k, (fs, _) in FIELDS.items() for f in fs
             for v in (math.nan, math.inf)]
# (a header stamp is two integers: it cannot be NaN; the stamp cases are below)
REASON = {"position": "position", "quaternion": "quaternion", "velocity": "velocity",
          "rate": "angular_rate", "lla": "position"}


@pytest.mark.parametrize("kind, field, value", BAD_CASES,
                         ids=[f"{k.split('/')[-1]}-{f}-{v}" for k, f, v in BAD_CASES])
def test_bad_values_in_every_field_of_every_type_are_counted_rejections(
        tmp_path, capsys, kind, field, value):
    t, pos = track()
    rows = set(range(50, N, 25))  # 10 of the states
    comps = FIELDS[kind][1]
    streams = {"/ref": (kind, [(round((a + 0.001) * 1e9), m) for a, m in
                               zip(t, _msgs(kind, t, pos, ("", 0, set())))]),
               "/state": (kind, [(round((a + 0.002) * 1e9), m) for a, m in
                                 zip(t, _msgs(kind, t, pos + 0.05, (field, value, rows)))])}
    log = write_bag2(tmp_path / "log", streams)
    out = tmp_path / "o"
    rc, err = run([str(log), "--out", str(out), *ARGS, "--components", comps,
                   "--amplitude-floor", "1"], capsys)
    s = assert_truthful(rc, err, out, tmp_path)
    assert rc == 0, err
    # each corrupted state is rejected, for its reason, and counted; the rest compared
    got = s["rejected_reasons"]["state"]
    assert got == {REASON[field]: len(rows)}, got
    assert s["n_samples"] >= N - len(rows) - 5


# -- stamps out of order, duplicated, recorded twice, one outlier ---------------------------------
def _stamp_log(path, shape):
    t, pos = track()
    ts = t.copy()
    recv = t + 0.002
    if shape == "late":
        ts[100::40] -= 0.1  # a few states 0.1 s late
    elif shape == "duplicate":
        ts[101::40] = ts[100::40]
    elif shape == "outlier_first":
        ts[0] = 2.1e9
    elif shape == "zero_stamp":
        ts[150] = 0.0
    streams = {"/ref": ("nav_msgs/msg/Odometry", [(round((a + 0.001) * 1e9), odometry(TS2, a, p))
                                                 for a, p in zip(t, pos)]),
               "/state": ("nav_msgs/msg/Odometry", [(round(r * 1e9), odometry(TS2, a, p))
                                                   for a, r, p in zip(ts, recv, pos + 0.05)])}
    if shape == "recorded_twice":
        for topic in streams:
            msgs = streams[topic][1]
            msgs += [(ns + round(10e9), m) for ns, m in list(msgs)]
    return write_bag2(path, streams)


@pytest.mark.parametrize("shape", ["late", "duplicate", "recorded_twice", "outlier_first",
                                   "zero_stamp"])
def test_stamps_out_of_order_are_rules_not_resets(tmp_path, capsys, shape):
    log = _stamp_log(tmp_path / "log", shape)
    out = tmp_path / "o"
    rc, err = run([str(log), "--out", str(out), *ARGS], capsys)
    s = assert_truthful(rc, err, out, tmp_path)
    assert rc == 0, err
    n = s["n_state"]
    lost = sum(s["n_rejected"].values())
    assert lost <= {"late": 8, "duplicate": 8, "recorded_twice": 10, "outlier_first": 3,
                    "zero_stamp": 3}[shape], s["n_rejected"]
    assert s["n_samples"] >= n - lost - 2
    assert 0.0 <= s["first_sample_s"] < 1.0 and abs(s["t_start"] - T0) < 1.0
    for a, b, _c in s["alarm_intervals"]:
        assert b >= a
    if shape == "late":
        assert s["n_rejected"]["late_t"] == len(range(100, N, 40))
    if shape == "recorded_twice":
        assert s["time_jumps_back"] == 1


@pytest.mark.parametrize("shape", ["duplicate", "late"])
def test_the_association_line_adds_up_to_the_samples(tmp_path, capsys, shape):
    """States compared, then dropped by the estimator (a duplicate or late stamp): the
    terminal's association line says how many, so its counts add up to the samples."""
    log = _stamp_log(tmp_path / "log", shape)
    rc, _ = run([str(log), "--out", str(tmp_path / "o"), *[a for a in ARGS if a != "--quiet"]],
                capsys)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    a = s["association"]
    from falm_monitor.core.result import RunResult
    from falm_monitor.io.results.terminal import format_summary

    line = next(ln for ln in format_summary(RunResult.from_json(s)).splitlines()
                if ln.lstrip().startswith("association"))
    nums = [int(x) for x in re.findall(r"(\d+) (?:interpolated|extrapolated|of them)", line)]
    assert rc == 0 and nums[:2] == [a["interpolated"], a["extrapolated"]], line
    assert nums[0] + nums[1] - nums[2] == s["n_samples"] and nums[2] > 0, line
    assert f": {s['n_samples']} samples" in line


# -- hostile configurations --------------------------------
HOSTILE = [
    ["--set", "growth_condition=p_bound", "--set", "p_max=1.0"],
    ["--set", "alpha_threshold=1e6", "--set", "divergence_factor=0"],
    ["--set", "hold_s=1e6"],
    ["--set", "eps=1000"],
    ["--set", "weights=[1e-300]"],
    ["--tolerance", "position=1e300,velocity=1"],
    ["--tolerance", "position=1,position=2"],
    ["--set", "min_samples=1000000"],
    ["--set", "window_s=0"],
    ["--set", "no_such_parameter=1"],
    ["--set", "components=[position, position]"],
    ["--set", "weights=*a"],
    ["--set", "min_dt_s=1e-3", "--set", "max_gap_s=1e-6"],  # every step a duplicate or a gap
    ["--set", "max_gap_s=1e-5"],  # gaps at any real navigation rate
    ["--set", "warn_p_bound=0.5"],  # retired: refused where it is set, not ignored
    ["--set", "window_s={a: 1}"],  # a mapping flattens to other names
    ["--set", "window_s=[1, {b: 2}]"],
    ["--set", "phase_topic=/phase", "--set", "phase_type=foo"],  # not a type name
    ["--set", "phase_type=std_msgs/String"],
]


@pytest.mark.parametrize("extra", HOSTILE, ids=[" ".join(h)[:40] for h in HOSTILE])
def test_hostile_configurations_are_one_line(tmp_path, capsys, extra):
    log = rosbag2(tmp_path / "log", n=100)
    out = tmp_path / "o"
    rc, err = run([str(log), "--out", str(out), *ARGS, *extra], capsys)
    assert_truthful(rc, err, out, tmp_path)
    assert rc == 2, err


@pytest.mark.parametrize("args", [
    ["validate-mc", "--n", "10", "--dx0", "1e-300"],  # rounding, not a perturbation
    ["validate-mc", "--n", "10", "--bound", "inf"],  # an escape that never comes
    ["calibrate", "LOG", "--false-alarms", "inf"],
    ["calibrate", "LOG", "--false-warnings", "inf"],
], ids=["dx0 1e-300", "bound inf", "false-alarms inf", "false-warnings inf"])
def test_hostile_study_and_calibration_options_are_one_line(tmp_path, capsys, args):
    """Refused at once, in one line naming the option and the fix: never a hang (a
    study whose escape bound is infinite ran for ever), never a budget no data can show."""
    log = rosbag2(tmp_path / "log", n=100)
    args = [str(log) if a == "LOG" else a for a in args]
    rc = main([*args, "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and len(err.strip()) <= 200, err
    assert args[-2] in err, err


# -- killed part-way --------------------------------


@pytest.fixture(scope="module")
def long_log(tmp_path_factory):
    return rosbag2(tmp_path_factory.mktemp("long") / "log", n=150_000)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("after_s", [0.3, 1.0, 2.5])
def test_killed_part_way_leaves_no_process_and_no_lie(tmp_path, capsys, long_log, after_s):
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "falm_monitor", "replay", str(long_log),
                          "--out", str(out), *ARGS], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    family: set[int] = set()
    end = time.monotonic() + after_s
    while time.monotonic() < end:
        family |= descendants(p.pid)
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(q) for q in family):
        time.sleep(0.05)
    assert not [q for q in family if alive(q)]
    # what it left never claims to be a result
    s = out / "summary.json"
    assert not s.exists() or json.loads(s.read_text())["status"] != "ok" or \
        json.loads(s.read_text())["complete"]
    # and the next run cleans up after it and completes
    rc, err = run([str(long_log), "--out", str(out), "--overwrite", *ARGS], capsys)
    assert_truthful(rc, err, out, tmp_path)
    assert rc == 0, err


# -- the edges of the API: values that are not real numbers ------------------------------------
NOT_REAL_VALUES = [1j, 1 + 0j, 10**400, -(10**400), "a", None, b"x", object(), [1.0, 2.0]]


def _id(v) -> str:  # the same on every xdist worker (an object's repr has its address)
    return type(v).__name__ if isinstance(v, object) and type(v) is object else repr(v)[:12]


def _measure_functions():
    import inspect

    import falm_monitor.measure as m

    for name in m.__all__:
        f = getattr(m, name)
        if not inspect.isfunction(f):
            continue
        req = [p for p in inspect.signature(f).parameters.values()
               if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        if any(p.annotation in ("VectorField", "Sequence[VectorField]") for p in req):
            continue  # takes a vector field: called with arrays it builds itself
        yield name, f, req


@pytest.mark.parametrize("value", NOT_REAL_VALUES, ids=_id)
def test_every_analysis_function_refuses_what_is_not_real_in_one_line(value):
    """Complex, an int beyond float, text, None, an object, in any argument: MeasureError
    (a ValueError) of one short line, never a TypeError or OverflowError from inside."""
    from falm_monitor.measure import MeasureError

    tried = 0
    for name, f, req in _measure_functions():
        for i in range(len(req)):
            args = [np.eye(2) if p.name == "A" else [("x", 0.1, 1.0)] if p.name == "designs"
                    else np.ones(2) if p.name in ("x", "dx") else 1.0 for p in req]
            args[i] = value
            try:
                f(*args)
            except MeasureError as err:
                assert "\n" not in str(err) and len(str(err)) <= 200, (name, str(err))
            except Exception as err:  # the defect this test is for
                pytest.fail(f"{name}(arg {i} = {value!r}) raised {type(err).__name__}: {err}")
            tried += 1
    assert tried >= 20


@pytest.mark.parametrize("value", NOT_REAL_VALUES[:-1] + [float("nan"), float("inf"), 1e308],
                         ids=_id)
def test_the_streaming_update_never_raises_and_the_batch_refuses_types_in_one_line(value):
    from falm_monitor.config import EstimatorConfig
    from falm_monitor.estimator import TransientEstimator, estimate_batch

    cfg = EstimatorConfig()
    e = TransientEstimator(cfg)
    for k in range(30):
        e.update(k * 0.1, [1.0, 2.0], 1.0)
    before = e.counters.rejected
    for args in ((3.1, [1.0, 2.0], value), (value, [1.0, 2.0], 1.0), (3.2, [value, 1.0], 1.0),
                 (3.3, value, 1.0)):
        e.update(*args)  # counted, never raised
    # a bad stamp, element and vector each rejected (1e308 is a fine value, but not a
    # vector); the speed is optional: a bad one is counted apart and the sample kept
    assert e.counters.rejected == before + (1 if value == 1e308 else 3)
    for which in range(3):
        arrs = [np.arange(10.0), np.ones((10, 2)), np.ones(10)]
        a = np.array(arrs[which], dtype=object)
        a.flat[3] = value
        arrs[which] = a
        try:
            estimate_batch(arrs[0], arrs[1], cfg, speed=arrs[2])
        except ValueError as err:
            assert "\n" not in str(err) and len(str(err)) <= 200
