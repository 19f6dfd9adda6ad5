"""Amplitude floors by guidance phase (``phase_floors``): one rule on every path.

A phase listed in ``phase_floors`` has its own amplitude floor and the divergence
limit over it; any other phase, and the time before the first phase message, the
configuration's ``amplitude_floor``. Checked against the closed form of a steady
offset, streaming against batch (property tests whose phase schedules hit every
branch: listed, unlisted, unnamed, with and without a change), the pipeline's
message path against the replay's arrays, and the replay of a bag.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from props import examples

from falm_monitor.cli import main
from falm_monitor.config import ConfigError, EstimatorConfig, MonitorConfig
from falm_monitor.config.phases import floor_text, phase_floors
from falm_monitor.core.association import Clock
from falm_monitor.core.phases import phase_name
from falm_monitor.core.pipeline import MonitorPipeline
from falm_monitor.core.pipeline_batch import FieldArrays, _process_streaming, process_arrays
from falm_monitor.core.result import DiagnosticsReport, InputFigures
from falm_monitor.core.status import OK, diagnostic_values
from falm_monitor.estimator import TransientEstimator
from falm_monitor.io.logs.simbags import OdometrySeries, encode_string, write_odometry_bag

RATE = 20.0
#: the default floor 10 (limit 30) never sees a 5 m offset; phase "quiet" (floor 1,
#: limit 3) does
CFG = EstimatorConfig(window_s=1.0, min_samples=5, amplitude_floor=10.0, divergence_factor=3.0,
                      hold_s=0.5, clear_s=1.0, phase_settle_s=2.0, warning_sigma=0.0,
                      phase_floors="quiet=1, loud=40")


def offset_series(n_s: float = 60.0, level: float = 5.0, seed: int = 1):
    t = np.arange(0.0, n_s, 1.0 / RATE)
    rng = np.random.default_rng(seed)
    dx = np.c_[np.full(len(t), level), np.zeros((len(t), 2))] + rng.normal(0, 0.01, (len(t), 3))
    return t, dx


def both_paths(cfg: EstimatorConfig, t, dx, schedule):
    """Levels and events of the streaming and the batch path, phases set before rows.

    ``schedule``: ascending (row, name, change) with name a phase name or None (a
    phase message that is not a String) and change whether the phase changes there.
    """
    at = {row: (name, change) for row, name, change in schedule}
    est = TransientEstimator(cfg)
    levels = []
    for i, (a, b) in enumerate(zip(t.tolist(), dx.tolist())):
        if i in at:
            name, change = at[i]
            est.set_phase(name)
            if change:
                est.phase_change()
        r = est.update(a, b)
        levels.append(-1 if r is None else int(r.level))  # -1: rejected
    bat = TransientEstimator(cfg)
    cuts = [0, *sorted(at), len(t)]
    parts = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        if a in at:
            name, change = at[a]
            bat.set_phase(name)
            if change:
                bat.phase_change()
        if b > a:
            parts.append(bat.update_batch(t[a:b], dx[a:b]))
    batch = np.concatenate([np.where(p["accepted"], p["level"], -1) for p in parts])
    np.testing.assert_array_equal(levels, batch)
    assert est.pop_events() == [e for p in parts for e in p.events]
    assert est.state.phase_name == bat.state.phase_name
    return np.asarray(levels), est


def first(mask, t):
    return float(t[np.flatnonzero(mask)[0]])


def test_a_phase_with_its_own_floor_sees_an_offset_the_default_floor_hides():
    """A 5 m offset: below the default floor, never an alarm; in phase 'quiet' (floor 1,
    limit 3) the divergence limit raises it hold_s after the settle ends, and in an
    unlisted phase it clears again; the same on both paths."""
    t, dx = offset_series()
    i20, i40 = (int(np.searchsorted(t, x)) for x in (20.0, 40.0))
    levels, est = both_paths(CFG, t, dx, [])
    assert levels.max() == 0
    levels, est = both_paths(CFG, t, dx, [(0, "cruise", False), (i20, "quiet", True),
                                          (i40, "cruise", True)])
    raised = first(levels == 2, t)
    settle_end = 20.0 + CFG.phase_settle_s
    assert settle_end + CFG.hold_s - 1e-9 <= raised <= settle_end + CFG.hold_s + 1.5 / RATE
    assert levels[t >= 40.0 + CFG.clear_s + 2.0 / RATE].max() == 0  # cleared in 'cruise'
    assert not est.alarm
    # a phase named before any change (the first phase message) applies at once
    levels, _ = both_paths(CFG, t, dx, [(0, "quiet", False)])
    assert first(levels == 2, t) == pytest.approx(CFG.hold_s, abs=1.5 / RATE)


def test_a_phase_floor_above_the_default_silences_what_the_default_would_see():
    """Phase 'loud' (floor 40, limit 120): a 50 m offset alarms under the default floor
    (limit 30) and not in 'loud'."""
    t, dx = offset_series(level=50.0)
    base, _ = both_paths(CFG, t, dx, [])
    assert base.max() == 2
    loud, _ = both_paths(CFG, t, dx, [(0, "loud", False)])
    assert loud.max() == 0


_NAMES = st.sampled_from(["quiet", "loud", "cruise", None])


@settings(max_examples=examples(40), deadline=None)
@given(schedule=st.lists(st.tuples(st.integers(0, 1199), _NAMES, st.booleans()),
                         max_size=6, unique_by=lambda x: x[0]),
       level=st.sampled_from([0.5, 2.0, 5.0, 50.0, float("nan")]),
       settle=st.sampled_from([(True, 0.0), (False, 0.0), (True, 3.0), (True, 60.0)]))
def test_streaming_equals_batch_whatever_the_phase_schedule(schedule, level, settle):
    """Listed, unlisted and unnamed phases, with and without a change, at any row; offsets
    below every floor, between them and beyond every limit, and NaN (a rejected row); the
    settling silenced, seen through, or with a limit of its own below or above the offset:
    the two paths give the same levels, events and phase."""
    cfg = dataclasses.replace(CFG, phase_settle_divergence=settle[0],
                              phase_settle_limit=settle[1])
    t, dx = offset_series(level=level if level == level else 5.0)
    if level != level:
        dx[::7, 1] = np.nan
    both_paths(cfg, t, dx, sorted(schedule))


@pytest.mark.parametrize("text, match", [
    ("braking", "is not 'phase=floor'"),
    ("=3", "is not 'phase=floor'"),
    ("a=1=2", "is not 'phase=floor'"),
    ("a=", "give a finite number > 0"),
    ("a=-1", "give a finite number > 0"),
    ("a=0", "give a finite number > 0"),
    ("a=nan", "give a finite number > 0"),
    ("a=inf", "give a finite number > 0"),
    ("a=1, a=2", "is given twice"),
    (",".join(f"p{i}=1" for i in range(65)), "at most 64"),
])
def test_a_bad_phase_floors_value_is_refused_in_one_line(text, match):
    with pytest.raises(ConfigError, match=match) as err:
        MonitorConfig.from_flat({"phase_topic": "/phase", "phase_floors": text})
    assert "\n" not in str(err.value) and len(str(err.value)) <= 200


@pytest.mark.parametrize("values, match", [
    ({"phase_floors": "a=1"}, "set phase_topic"),
    ({"phase_floors": "a=1", "phase_topic": "/p", "phase_type": "std_msgs/msg/UInt8"},
     "publish the phase as a String"),
    ({"phase_floors": "a=2", "phase_topic": "/p", "amplitude_limit": 1.5},
     "must be below amplitude_limit"),
    ({"phase_floors": "a=1e-13", "phase_topic": "/p"}, "must exceed eps"),
    ({"phase_settle_limit": 3.0, "phase_settle_divergence": False},
     "set phase_settle_limit 0, or phase_settle_divergence true"),
    ({"phase_settle_limit": 1e-13}, "'phase_settle_limit' = 1e-13 must exceed eps"),
    ({"phase_floors": "a=1e9", "phase_topic": "/p", "weights": [1e-6]},
     "can never alarm: .* not a phase_floors floor = 1e\\+09"),
])
def test_phase_floors_that_cannot_apply_or_never_alarm_are_refused(values, match):
    with pytest.raises(ConfigError, match=match) as err:
        MonitorConfig.from_flat(values)
    assert "\n" not in str(err.value) and len(str(err.value)) <= 200


@settings(max_examples=examples(30), deadline=None)
@given(st.dictionaries(st.text(st.characters(exclude_characters="=,", categories=(
    "L", "N", "P", "S")), min_size=1, max_size=12).filter(str.isprintable),
    st.floats(1e-6, 1e6, allow_nan=False), max_size=5))
def test_the_parser_reads_back_what_floor_text_writes(floors):
    text = floor_text(floors)
    got = phase_floors(text)
    assert list(got) == list(floors)
    np.testing.assert_allclose(list(got.values()), list(floors.values()), rtol=1e-5)


def test_a_phase_is_named_by_the_text_of_its_string_message():
    assert phase_name(encode_string("terminal")) == "terminal"
    assert phase_name(encode_string("")) == ""
    big = b"\x00\x00\x00\x00" + (9).to_bytes(4, "big") + b"braking!\x00"
    assert phase_name(big) == "braking!"
    for raw in (b"", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00\xff\xff\x00\x00ab",
                b"\x07\x07\x07\x07\x05\x00\x00\x00abcd\x00"):
        assert phase_name(raw) is None


# -- the pipeline: the node's message path against the replay's arrays ---------------------
MCFG = MonitorConfig(components=["position"], phase_topic="/phase").with_values(
    **{f.name: getattr(CFG, f.name) for f in dataclasses.fields(CFG)})


def _arrays(t, pos, seq):
    n = len(t)
    return FieldArrays(seq=seq, t=t, ok=np.ones(n, bool), pos=pos, vel=np.zeros((n, 3)),
                       quat=np.tile([0, 0, 0, 1.0], (n, 1)), recv=t.copy(),
                       frame=np.zeros(n, np.int32))


def _messages():
    """States 5 m off the reference for 60 s, phases 'cruise' at 5 s, 'quiet' at 20 s,
    an unreadable phase message at 40 s: arrival numbers, in order."""
    t, dx = offset_series()
    n = len(t)
    ref_seq, st_seq = 3 * np.arange(n), 3 * np.arange(n) + 1
    phase = [(3 * int(np.searchsorted(t, s)) + 2, raw) for s, raw in (
        (5.0, encode_string("cruise")), (20.0, encode_string("quiet")), (40.0, b"\x01\x02"))]
    return (_arrays(t, np.c_[t, 0 * t, 0 * t] + dx, st_seq), _arrays(t, np.c_[t, 0 * t, 0 * t],
                                                                        ref_seq), phase)


def test_the_node_path_and_the_replay_path_switch_floors_at_the_same_sample():
    state, ref, phase = _messages()
    vec = MonitorPipeline(MCFG, clock=Clock.STAMP)
    vec.state.frames_table.code("map")
    res, _ = process_arrays(vec.state, vec.params, state, ref, phase=phase, final=True)
    lv_vec = res["level"][res["accepted"]]
    events_vec = list(res.events)

    # the node's path: message by message in arrival order (the replay's fallback for a
    # log out of order is that loop)
    st_ = MonitorPipeline(MCFG, clock=Clock.STAMP)
    st_.state.frames_table.code("map")
    one, _ = _process_streaming(st_.state, st_.params, state, ref, None, phase, final=True)
    np.testing.assert_array_equal(one["level"], lv_vec)
    assert list(one.events) == events_vec
    # the floor in force at each row (the summary's growth above it): the same on both
    np.testing.assert_array_equal(one.log_floor, res.log_floor[res["accepted"]])
    t_all = res["t"][res["accepted"]]
    np.testing.assert_allclose(np.exp(one.log_floor), np.where(
        (t_all > 20.0) & (t_all <= 40.0), 1.0, 10.0))
    t = res["t"][res["accepted"]]
    raised = first(lv_vec == 2, t)
    assert 22.0 + CFG.hold_s - 1e-9 <= raised <= 22.0 + CFG.hold_s + 1.5 / RATE
    assert lv_vec[t > 40.0 + CFG.clear_s + 0.2].max() == 0  # unreadable: the default floor
    for pipe in (vec, st_):
        assert pipe.state.phase_changes == 2
        assert pipe.figures().phase_floor == "unnamed (amplitude_floor 10)"


def _diag(pipe) -> dict:
    quiet = InputFigures(0.1, 0, 0, 0, 0)
    return diagnostic_values(DiagnosticsReport(OK, "nominal", None, pipe.figures(),
                                               {"state": quiet, "reference": quiet}, 0.0,
                                               "", "single"))


def test_diagnostics_name_the_phase_in_force_and_its_floor():
    pipe = MonitorPipeline(MCFG)
    assert _diag(pipe)["pipeline.phase"] == "none yet (amplitude_floor 10)"
    pipe.on_phase(encode_string("quiet"))
    assert _diag(pipe)["pipeline.phase"] == "quiet (amplitude floor 1)"
    pipe.on_phase(encode_string("descent"))
    assert _diag(pipe)["pipeline.phase"] == "descent, not in phase_floors (amplitude_floor 10)"
    assert "pipeline.phase" not in _diag(MonitorPipeline(MonitorConfig()))


# -- the replay -----------------------------------------------------------------------------
def _bag(path, phase_type_string=True):
    t, dx = offset_series()
    t = t + 1.7e9
    z = np.zeros((len(t), 3))
    ref = OdometrySeries(t, np.c_[t - 1.7e9, z[:, :2]], z)
    est = OdometrySeries(t, ref.pos + dx, z)
    strings = {"/phase": [(1.7e9 + 5.0, "cruise"), (1.7e9 + 20.0, "quiet")]}
    return write_odometry_bag(path, {"/state": est, "/reference": ref}, strings=strings)


def test_the_replay_applies_the_floors_of_the_phases_in_the_bag(tmp_path):
    bag = _bag(tmp_path / "bag")
    args = ["replay", str(bag), "--state-topic", "/state", "--reference-topic", "/reference",
            "--components", "position", "--set", "phase_topic=/phase",
            "--set", "amplitude_floor=10", "--set", "phase_settle_s=2", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "plain")]) == 0
    plain = json.loads((tmp_path / "plain" / "summary.json").read_text())
    assert not plain["alarm"] and plain["phase_changes"] == 1
    assert plain["time_growing_above_floor_s"] == 0.0 < plain["time_growing_s"]
    assert main([*args, "--set", "phase_floors=quiet=1", "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["alarm"]
    (a0, _, cause), = s["alarm_intervals_since_start"]
    assert cause == "amplitude" and 22.0 <= a0 <= 23.0
    # growth above the floor in force: the 40 s under 'quiet' (about half of it growing)
    assert 10.0 < s["time_growing_above_floor_s"] < 30.0


def test_a_phase_topic_that_is_not_a_string_is_refused_when_phases_have_floors(tmp_path, capsys):
    from bagtools import TS2, odometry, write_bag2

    UInt8 = TS2.types["std_msgs/msg/UInt8"]
    odo = [(int((1.7e9 + k * 0.05) * 1e9), odometry(TS2, 1.7e9 + k * 0.05, (k * 0.1, 0, 0)))
           for k in range(400)]
    bag = write_bag2(tmp_path / "bag", {"/state": ("nav_msgs/msg/Odometry", odo),
                                        "/reference": ("nav_msgs/msg/Odometry", odo),
                                        "/phase": ("std_msgs/msg/UInt8",
                                                   [(int(1.7e9 * 1e9), UInt8(data=1))])})
    rc = main(["replay", str(bag), "--state-topic", "/state", "--reference-topic", "/reference",
               "--set", "phase_topic=/phase", "--set", "phase_floors=braking=2",
               "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "phase topic '/phase'" in err and "std_msgs/msg/UInt8" in err
    assert len(err.strip()) <= 200


# -- a phase storm: changes faster than phase_settle_s ---------------------------------------
#: the shipped timing (window 10 s, settling 5 s = window / 2, hold 0.2 s), floor 1, limit 3
STORM_CFG = EstimatorConfig(amplitude_floor=1.0, divergence_factor=3.0, warning_sigma=0.0)
STORM_RATE = 100.0


def _storm(hz: float, n_s: float = 40.0, start: float = 10.0):
    """1 cm of error until ``start``, then 17 times the limit (51) while the phase
    alternates 'a', 'b' at ``hz``: stamps, errors, the rows where a change lands."""
    t = np.arange(0.0, n_s, 1.0 / STORM_RATE)
    dx = np.zeros((len(t), 3))
    dx[:, 0] = np.where(t < start, 0.01, 17.0 * 3.0)
    dx[:, 1] = 1e-3 * np.sin(7.0 * t)
    rows = np.flatnonzero(np.diff(np.floor((t - start) * hz), prepend=-1.0) > 0)
    rows = rows[t[rows] >= start]
    return t, dx, rows


@pytest.mark.parametrize("hz", [2.0, 10.0])
def test_a_phase_storm_cannot_keep_the_alarm_quiet(hz):
    """Phases alternating at 2 Hz and 10 Hz from 10 s, the error 17 times the limit: the
    first change settles for phase_settle_s, the storm's other changes start nothing
    (counted), so the alarm rises within phase_settle_s + hold_s of the storm's start
    (window_s / 2 + hold_s at the shipped timing) and stays up; the same on both paths."""
    t, dx, rows = _storm(hz)
    schedule = [(0, "a", False)] + [(int(r), "ab"[i % 2 == 0], True)
                                    for i, r in enumerate(rows.tolist())]
    levels, est = both_paths(STORM_CFG, t, dx, schedule)
    c = STORM_CFG
    raised = first(levels == 2, t)
    assert c.phase_settle_s == c.window_s / 2
    assert 10.0 + c.phase_settle_s + c.hold_s - 1e-9 <= raised
    assert raised <= 10.0 + c.phase_settle_s + c.hold_s + 1.5 / STORM_RATE
    assert levels[t >= raised].min() == 2
    assert est.counters.phase_unsettled == len(rows) - 1


def test_changes_slower_than_the_settling_each_settle():
    """A change every 8 s (slower than phase_settle_s): each restarts the settling, none
    is counted as a storm; the divergence alarms in the gaps between settlings."""
    t, dx, _ = _storm(1.0)
    rows = [int(np.searchsorted(t, s)) for s in (10.0, 18.0, 26.0, 34.0)]
    schedule = [(0, "a", False)] + [(r, "ab"[i % 2], True) for i, r in enumerate(rows)]
    levels, est = both_paths(STORM_CFG, t, dx, schedule)
    assert est.counters.phase_unsettled == 0
    assert first(levels == 2, t) == pytest.approx(10.0 + 5.0 + 0.2, abs=1.5 / STORM_RATE)


def test_the_node_and_the_replay_see_a_phase_storm_alike_and_say_so(tmp_path):
    """The 10 Hz storm as a bag: the replay alarms where the pipeline's message path does,
    summary.json counts the changes that did not settle, /diagnostics shows them."""
    t, dx, rows = _storm(10.0)
    t = t + 1.7e9
    z = np.zeros((len(t), 3))
    ref = OdometrySeries(t, np.c_[t - 1.7e9, z[:, :2]], z)
    est = OdometrySeries(t, ref.pos + dx, z)
    strings = {"/phase": [(1.7e9 + 0.005, "a")] + [
        (float(t[r]) - 0.005, "ab"[i % 2 == 0]) for i, r in enumerate(rows.tolist())]}
    bag = write_odometry_bag(tmp_path / "bag", {"/state": est, "/reference": ref},
                             strings=strings)
    args = ["replay", str(bag), "--state-topic", "/state", "--reference-topic", "/reference",
            "--components", "position", "--set", "phase_topic=/phase", "--set",
            "amplitude_floor=1", "--set", "warning_sigma=0", "--quiet", "--out",
            str(tmp_path / "o")]
    assert main(args) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    (a0, _, cause), = s["alarm_intervals_since_start"]
    assert cause == "amplitude" and 15.2 - 1e-6 <= a0 - 0.0 <= 15.2 + 0.02
    assert s["n_events"]["phase_unsettled"] == len(rows) - 1 and s["phase_changes"] == len(rows)
    # the node's message path against the replay's arrays, message by message
    t, dx, rows = _storm(10.0)
    n = len(t)
    cfg = MonitorConfig(components=["position"], phase_topic="/phase").with_values(
        amplitude_floor=1.0, warning_sigma=0.0)
    ref_seq, st_seq = 3 * np.arange(n), 3 * np.arange(n) + 1
    phase = [(0, encode_string("a"))] + [(3 * int(r) - 1, encode_string("ab"[i % 2 == 0]))
                                         for i, r in enumerate(rows.tolist())]
    state = _arrays(t, np.c_[t, 0 * t, 0 * t] + dx, st_seq)
    refs = _arrays(t, np.c_[t, 0 * t, 0 * t], ref_seq)
    vec = MonitorPipeline(cfg, clock=Clock.STAMP)
    vec.state.frames_table.code("map")
    res, _ = process_arrays(vec.state, vec.params, state, refs, phase=phase, final=True)
    one_pipe = MonitorPipeline(cfg, clock=Clock.STAMP)
    one_pipe.state.frames_table.code("map")
    one, _ = _process_streaming(one_pipe.state, one_pipe.params, state, refs, None, phase,
                                final=True)
    np.testing.assert_array_equal(one["level"], res["level"][res["accepted"]])
    assert first(one["level"] == 2, t) == pytest.approx(15.2, abs=0.015)
    for pipe in (vec, one_pipe):
        assert _diag(pipe)["estimator.phase_unsettled"] == str(len(rows) - 1)
