"""The time-association rule (falm_monitor.core.association), against independent truth.

A state is compared with the reference interpolated at its own stamp, once the
reference has passed it; the tests compute that interpolation with numpy on the
generated truth and compare ||dX|| with it, on bags the tests write:

* a slow reference that arrives late (a localiser at 1.4 Hz, 0.4 s after its
  stamp) against a 20 Hz state;
* a MAV-like estimate at 20 Hz against 200 Hz ground truth with any
  ``--time-offset`` in [-3, 3] s, and the offset hint of a state stamped from 0;
* the node's rules on the receive clock: hold, wait expiry, order, latency.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from bagtools import TS2, odometry, write_bag2
from test_pipeline import ENC, TS

from falm_monitor.cli import main
from falm_monitor.config import MonitorConfig
from falm_monitor.core.association import Clock, wait_of
from falm_monitor.core.pipeline import MonitorPipeline
from falm_monitor.core.status import INDICATOR_LABELS

ODOM = "nav_msgs/msg/Odometry"


def replay(args, capsys):
    rc = main(["replay", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def circle(t, t0):
    """A vehicle on a 20 m circle at 2 m/s: position and velocity at stamps ``t``."""
    w = 0.1
    tau = t - t0
    pos = np.stack([20 * np.cos(w * tau), 20 * np.sin(w * tau), 0.1 * tau], axis=1)
    vel = np.stack([-2 * np.sin(w * tau), 2 * np.cos(w * tau), np.full(len(t), 0.1)], axis=1)
    return pos, vel


def lissajous(t, t0):
    """A vehicle on a 3-D Lissajous figure (curvature and speed vary along it)."""
    tau = t - t0
    a = np.array([1.3, 2.1, 0.9])
    amp = np.array([15.0, 10.0, 3.0])
    ph = np.array([0.0, 0.5, 1.0])
    pos = amp * np.sin(np.outer(tau, a * 0.1) + ph)
    vel = amp * a * 0.1 * np.cos(np.outer(tau, a * 0.1) + ph)
    return pos, vel


def interp(t_ref, values, t):
    return np.stack([np.interp(t, t_ref, values[:, k]) for k in range(values.shape[1])], axis=1)


def slow_late_bag(path, n_state=1200, ref_rate=1.4, lag=0.4, noise=0.02, seed=0):
    """20 Hz state (received 5 ms after its stamp), a slow reference received ``lag`` late."""
    rng = np.random.default_rng(seed)
    t0 = 1.7e9
    ts = t0 + np.arange(n_state) * 0.05
    # the localiser runs from before the first state to after the last
    tr = t0 - 0.3 + np.arange(int((ts[-1] - t0 + 0.3) * ref_rate) + 2) / ref_rate
    rp, rv = circle(tr, t0)
    sp, sv = circle(ts, t0)
    sp = sp + noise * rng.standard_normal(sp.shape)
    sv = sv + noise * rng.standard_normal(sv.shape)
    s_msgs = [(int(round((ts[k] + 0.005) * 1e9)), odometry(TS2, ts[k], sp[k], vel=sv[k]))
              for k in range(n_state)]
    r_msgs = [(int(round((tr[k] + lag) * 1e9)), odometry(TS2, tr[k], rp[k], vel=rv[k]))
              for k in range(len(tr))]
    write_bag2(path, {"/odom": (ODOM, s_msgs), "/localisation": (ODOM, r_msgs)})
    return ts, sp, sv, tr, rp, rv


SLOW = ["--state-topic", "/odom", "--reference-topic", "/localisation", "--quiet",
        "--tolerance", "position=0.5,velocity=0.5"]


def test_slow_late_reference_every_state_interpolated_and_dx_is_the_truth(tmp_path, capsys):
    ts, sp, sv, tr, rp, rv = slow_late_bag(tmp_path / "bag")
    rc, _, err = replay([str(tmp_path / "bag"), "--out", str(tmp_path / "o"), *SLOW], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    a = s["association"]
    inside = (ts >= tr[0]) & (ts <= tr[-1])
    assert inside.all() and s["n_samples"] >= 0.95 * len(ts)
    assert a["interpolated"] == inside.sum() == s["n_samples"] and a["extrapolated"] == 0
    assert a["held"] > 0.9 * len(ts)  # the reference arrives after almost every state
    assert not s["alarm"] and s["level_max"] == 0
    # ||dX|| against the reference interpolated at the state stamps, computed here
    rows = np.loadtxt(tmp_path / "o" / "indicators.csv", delimiter=",", skiprows=1)
    d = np.hstack([(sp - interp(tr, rp, ts)) / 0.5, (sv - interp(tr, rv, ts)) / 0.5])[inside]
    np.testing.assert_array_equal(rows[:, 0], ts[inside])
    lv = rows[:, INDICATOR_LABELS.index("log_norm")]
    np.testing.assert_allclose(np.exp(lv), np.linalg.norm(d, axis=1), rtol=1e-9)


def test_slow_late_reference_the_old_rule_would_have_dropped_most(tmp_path, capsys):
    """What waiting buys: with no wait the same log loses most states (extrapolation)."""
    slow_late_bag(tmp_path / "bag")
    rc, _, err = replay([str(tmp_path / "bag"), "--out", str(tmp_path / "o"), *SLOW,
                         "--set", "reference_wait_s=0"], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert "no reference came within reference_wait_s = 0 s" in err
    fix = re.search(r"--set (reference_wait_s=[0-9.]+)", err).group(1)  # the fix named
    # the failed run keeps its counts, every reason
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["status"] == "failed" and s["n_state"] == 1200
    lost = s["n_rejected"]["beyond_extrapolation"] + s["n_rejected"]["stale_reference"]
    assert lost > 800 and s["association"]["wait_s"] == 0
    rc, out, err = replay([str(tmp_path / "bag"), "--out", str(tmp_path / "o2"), *SLOW[:-3],
                           "--set", fix, "--tolerance", "position=0.5,velocity=0.5"], capsys)
    assert rc == 0, err  # and it works
    assert "association" in out and "1200 interpolated, 0 extrapolated" in out


def mav_bag(path, base=0.0, n_truth=4000, seed=1, latency=0.03, rotation=None):
    """Truth at 200 Hz stamped in epoch time; an estimate at 20 Hz stamped ``base`` earlier.

    Both are received on the bag's one clock, with a few ms of transport lag; with
    ``rotation`` (a scipy Rotation) the estimate is in a frame rotated by it (and moved),
    on a path no rigid motion maps onto itself shifted in time (a circle is one: a time
    shift along it is a rotation about its axis, which no method can tell apart).
    """
    rng = np.random.default_rng(seed)
    t0 = 1.7e9
    tr = t0 + np.arange(n_truth) * 0.005
    ts = t0 + 0.0021 + np.arange(n_truth // 10) * 0.05
    curve = circle if rotation is None else lissajous
    rp, rv = curve(tr, t0)
    sp, sv = curve(ts, t0)
    if rotation is not None:
        sp, sv = rotation.apply(sp) + np.array([3.0, -1.0, 0.5]), rotation.apply(sv)
    sp = sp + 0.01 * rng.standard_normal(sp.shape)
    r_msgs = [(int(round((tr[k] + 0.002 + 0.001 * rng.random()) * 1e9)),
               odometry(TS2, tr[k], rp[k], vel=rv[k])) for k in range(len(tr))]
    s_msgs = [(int(round((ts[k] + latency + 0.01 * rng.random()) * 1e9)),
               odometry(TS2, ts[k] - base, sp[k], vel=sv[k])) for k in range(len(ts))]
    write_bag2(path, {"/mav/estimate": (ODOM, s_msgs), "/vicon/mav": (ODOM, r_msgs)})
    return ts, sp, tr, rp


MAV = ["--state-topic", "/mav/estimate", "--reference-topic", "/vicon/mav", "--quiet",
       "--components", "position", "--tolerance", "position=0.3"]


@pytest.mark.parametrize("offset", [-3.0, -2.5, -1.9, -0.3, 0.15, 0.3, 1.0, 3.0])
def test_any_time_offset_inside_the_overlap_interpolates_the_truth(tmp_path, capsys, offset):
    ts, sp, tr, rp = mav_bag(tmp_path / "bag")
    rc, _, err = replay([str(tmp_path / "bag"), "--out", str(tmp_path / "o"), *MAV,
                         "--time-offset", repr(offset)], capsys)
    assert rc == 0, err
    rows = np.loadtxt(tmp_path / "o" / "indicators.csv", delimiter=",", skiprows=1)
    shifted = ts + offset
    inside = (shifted >= tr[0]) & (shifted <= tr[-1])
    # just outside the truth, within max_extrapolation_s (0.2 s): extrapolated, said so
    near = ~inside & (np.minimum(abs(shifted - tr[0]), abs(shifted - tr[-1])) <= 0.2)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    a = s["association"]
    assert a["interpolated"] == inside.sum() and a["extrapolated"] == near.sum()
    assert len(rows) == (inside | near).sum()
    got = rows[np.isin(np.round(rows[:, 0], 6), np.round(shifted[inside], 6))]
    np.testing.assert_allclose(got[:, 0], shifted[inside], rtol=0, atol=1e-6)
    want = np.linalg.norm((sp - interp(tr, rp, shifted))[inside] / 0.3, axis=1)
    np.testing.assert_allclose(np.exp(got[:, INDICATOR_LABELS.index("log_norm")]), want, rtol=1e-6)


def late_bag(path, stamp_shift, recv_delay):
    """mav_bag's flight, the estimate stamped ``stamp_shift`` off and received ``recv_delay``
    after its time (a batch estimator, a delayed link)."""
    t0 = 1.7e9
    tr = t0 + np.arange(4000) * 0.005
    ts = t0 + 0.0021 + np.arange(400) * 0.05
    rp, rv = circle(tr, t0)
    sp, sv = circle(ts, t0)
    r_msgs = [(int(round((tr[k] + 0.002) * 1e9)), odometry(TS2, tr[k], rp[k], vel=rv[k]))
              for k in range(len(tr))]
    s_msgs = [(int(round((ts[k] + recv_delay) * 1e9)),
               odometry(TS2, ts[k] + stamp_shift, sp[k], vel=sv[k])) for k in range(len(ts))]
    return write_bag2(path, {"/mav/estimate": (ODOM, s_msgs), "/vicon/mav": (ODOM, r_msgs)})


@pytest.mark.parametrize(("shift", "delay"), [(3.0, 0.03), (3.0, 3.03), (0.0, 3.03),
                                              (-3.0, 3.03)])
def test_states_that_lag_their_references_need_no_hand_raised_buffer(tmp_path, capsys, shift,
                                                                      delay):
    """States received 3 s after their references, or stamped 3 s off and given the
    offset: every one interpolated, the first ones too (reference_buffer_s is 2 s), on
    the replay's path and the node's."""
    bag = late_bag(tmp_path / "bag", shift, delay)
    rc, _, err = replay([str(bag), "--out", str(tmp_path / "o"), *MAV, "--time-offset",
                         repr(-shift)], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["association"]["interpolated"] == s["n_samples"] == 400, s["n_rejected"]
    from rosbags.highlevel import AnyReader

    cfg = MonitorConfig(components=["position"], state_time_offset_s=-shift)
    pipe = MonitorPipeline(cfg, clock=Clock.STAMP)
    rows = []
    with AnyReader([bag]) as rd:
        for conn, ts, raw in rd.messages():
            m = rd.deserialize(raw, conn.msgtype)
            rows += (pipe.on_state if conn.topic == "/mav/estimate" else pipe.on_reference)(
                m, ts * 1e-9)
    rows += pipe.flush()
    assert len(rows) == 400 and not any(pipe.state.counters.unmatched().values())


@pytest.mark.parametrize("latency", [0.03, 0.087, 0.25])
def test_the_offset_hints_uncertainty_covers_its_error(tmp_path, capsys, latency):
    """The estimate arrives ``latency`` s after its stamp, the truth 2 ms after its: the
    receive lags alone are off by the difference; the hint says the real offset, within
    the uncertainty it prints."""
    base = 1_700_000_000.0 - 12.345
    mav_bag(tmp_path / "bag", base=base, latency=latency)
    rc, _, err = replay([str(tmp_path / "bag"), "--out", str(tmp_path / "o"), *MAV], capsys)
    assert rc == 2, err
    got = re.search(r"--time-offset (-?[0-9.]+) \(\+-([0-9.]+) s", err)
    hint, unc = float(got.group(1)), float(got.group(2))
    assert abs(hint - base) <= unc < 0.03, (hint - base, unc)


def test_the_offset_hints_interval_covers_it_under_a_rotated_frame_and_latency(tmp_path,
                                                                             capsys):
    """Twenty generated logs: the estimate's frame rotated (up to 120 deg about a random
    axis) and moved, stamped 0.5 s either side of an epoch offset, received 0-100 ms
    after its stamp: the interval the hint states covers the true offset in >= 90 % of
    them (fitting a translation alone put it 80 ms off under +-1 ms)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(49)  # (seeds 44-47 chose the interval's rule)
    covered, widths = 0, []
    for k in range(20):
        base = 1_700_000_000.0 - 12.345 + rng.uniform(-0.5, 0.5)
        rot = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * rng.uniform(0, 2.1))
        mav_bag(tmp_path / f"b{k}", base=base, seed=k, latency=rng.uniform(0.0, 0.1),
                rotation=rot)
        rc, _, err = replay([str(tmp_path / f"b{k}"), "--out", str(tmp_path / f"o{k}"), *MAV],
                            capsys)
        got = re.search(r"--time-offset (-?[0-9.]+) \(\+-([0-9.]+) s", err)
        assert rc == 2 and got, err
        hint, unc = float(got.group(1)), float(got.group(2))
        covered += abs(hint - base) <= unc
        widths.append(unc)
    assert covered >= 18, covered
    assert np.median(widths) < 0.03  # an interval that says something


def test_the_offset_hint_is_the_real_offset_and_absolute(tmp_path, capsys):
    base = 1_700_000_000.0 - 12.345  # the estimate stamped from 12.345 s, not from epoch
    mav_bag(tmp_path / "bag", base=base)
    for given in ([], ["--time-offset", "100"]):
        rc, _, err = replay([str(tmp_path / "bag"), "--out", str(tmp_path / "o"), *MAV,
                             *given], capsys)
        assert rc == 2 and err.count("\n") == 1 and len(err) <= 200, err
        hint = float(re.search(r"--time-offset (-?[0-9.]+) \(\+-", err).group(1))
        assert abs(hint - base) < 0.1, err
        assert ("not 100" in err) == bool(given)
    rc, _, err = replay([str(tmp_path / "bag"), "--out", str(tmp_path / "o"), *MAV,
                         "--time-offset", f"{hint:.3f}"], capsys)
    assert rc == 0, err


# -- the rule itself, on the node's receive clock -----------------------------------------
CFG = MonitorConfig(components=["position"]).with_values(window_s=1.0, min_samples=3)


def msg(t, x):
    return TS.deserialize_cdr(ENC.encode(t, (x, 0.0, 0.0), (0, 0, 0, 1), (1.0, 0, 0),
                                         (0, 0, 0)), ODOM)


def test_receive_clock_hold_interpolate_expire_in_order():
    pipe = MonitorPipeline(CFG, clock=Clock.RECEIVE)
    wait = pipe.params.wait_s
    assert wait == wait_of(CFG.reference_wait_s, CFG.estimator.window_s) == 1.0
    assert pipe.on_reference(msg(10.0, 10.0), 10.4) == ()
    # a state ahead of the newest reference is held, and so is the one behind it
    assert pipe.on_state(msg(10.2, 10.25), 10.21) == ()
    assert pipe.on_state(msg(10.3, 10.35), 10.31) == ()
    assert len(pipe.state.held) == 2
    # the reference that passes both releases both, interpolated (x_ref = t exactly)
    out = pipe.on_reference(msg(10.5, 10.5), 10.9)
    assert [r.t for r in out] == [10.2, 10.3]
    np.testing.assert_allclose([np.exp(r.log_norm) for r in out], [0.05, 0.05], rtol=1e-9)
    assert pipe.state.latency_max_s == pytest.approx(10.9 - 10.21)
    # no reference comes: the wait runs out on the receive clock, then extrapolation
    assert pipe.on_state(msg(10.6, 10.65), 11.0) == ()
    assert pipe.tick(11.0 + wait) == ()  # not yet (more than the wait)
    (r,) = pipe.tick(11.0 + wait + 1e-3)
    assert r.t == 10.6 and np.exp(r.log_norm) == pytest.approx(0.05, rel=1e-9)
    c = pipe.state.counters
    assert (c.held, c.interpolated, c.extrapolated, c.wait_expired) == (3, 2, 1, 1)
    # beyond max_extrapolation_s: rejected and counted, not guessed
    assert pipe.on_state(msg(11.0, 11.0), 12.0) == ()
    assert pipe.flush() == ()
    assert c.beyond_extrapolation == 1 and c.wait_expired == 2


def test_a_rejected_reference_decides_the_held_states_first():
    pipe = MonitorPipeline(CFG, clock=Clock.RECEIVE)
    pipe.on_reference(msg(10.0, 10.0), 10.0)
    pipe.on_reference(msg(10.1, 10.1), 10.1)
    assert pipe.on_state(msg(10.15, 10.2), 10.15) == ()
    bad = TS.deserialize_cdr(ENC.encode(10.2, (float("nan"),) * 3, (0, 0, 0, 1), (0, 0, 0),
                                        (0, 0, 0)), ODOM)
    (r,) = pipe.on_reference(bad, 10.2)  # extrapolated 0.05 s from before the rejection
    assert r.t == 10.15 and np.exp(r.log_norm) == pytest.approx(0.05, rel=1e-9)
    assert pipe.state.counters.extrapolated == 1 and pipe.state.references.broken
    # a state older than the first reference after the rejection is never extrapolated
    # back across it
    pipe.on_reference(msg(10.3, 10.3), 10.3)
    pipe.on_reference(msg(10.4, 10.4), 10.4)
    assert pipe.on_state(msg(10.25, 10.25), 10.41) == ()
    assert pipe.state.counters.invalid_reference == 1


def test_receive_and_stamp_clocks_agree_when_the_wait_covers_the_lag():
    """The node (receive clock) == the replay (stamp clock) on a late, slow reference."""
    msgs = []
    for k in range(40):
        t = 10.0 + 0.7 * k
        msgs.append(("ref", t + 0.4, msg(t, t)))
    for k in range(500):
        t = 10.0 + 0.05 * k + 0.01
        msgs.append(("state", t + 0.005, msg(t, t + 0.02 * np.sin(k))))
    msgs.sort(key=lambda m: m[1])
    out = {}
    for clock in Clock:
        # the wait (1.5 s) covers the reference's period and lag (0.7 + 0.4 s)
        pipe = MonitorPipeline(CFG.with_values(reference_timeout_s=1.0, window_s=2.0),
                               clock=clock)
        assert pipe.params.wait_s == 1.5
        rows = []
        for role, recv, m in msgs:
            rows += (pipe.on_reference if role == "ref" else pipe.on_state)(m, recv)
        rows += pipe.flush()
        out[clock] = (np.array([[r.t, r.log_norm] for r in rows]), pipe.state.counters)
    (a, ca), (b, cb) = out[Clock.RECEIVE], out[Clock.STAMP]
    np.testing.assert_array_equal(a, b)
    assert ca == cb and ca.interpolated == len(a) > 480
