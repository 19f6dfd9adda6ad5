"""The ROS-free pipeline: streaming (node) == vectorised (replay), reference rules."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from parity import tolerance
from props import examples
from rosbags.typesys import Stores, get_typestore

import falm_monitor
from falm_monitor.adapters import CdrExtractor
from falm_monitor.config import MonitorConfig
from falm_monitor.core.association import Clock
from falm_monitor.core.pipeline import MonitorPipeline
from falm_monitor.core.pipeline_batch import FieldArrays, process_arrays
from falm_monitor.core.status import (
    ERROR,
    INDICATOR_LABELS,
    OK,
    STALE,
    WARN,
    indicator_vector,
    monitor_status,
)
from falm_monitor.estimator import INDICATOR_NAMES
from falm_monitor.io.logs.simbags import OdometryEncoder

TS = get_typestore(Stores.ROS2_JAZZY)
ENC = OdometryEncoder("moon", "lander")


def quat_z(a):
    return (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))


def scenario(seed=0, loop=False, late=0.0, late_s=0.15, outlier=False, first=0.0):
    """Interleaved (role, recv_time, raw) of a reference at 20 Hz and a state at 50 Hz.

    A fraction ``late`` of the states carry a stamp ``late_s`` before their slot
    (a delayed message: it arrives in its place, stamped earlier than the one before).
    ``outlier``: one state in the middle stamped 1e8 s ahead (a clock error);
    ``first``: the first state's stamp moved by this many seconds.
    """
    rng = np.random.default_rng(seed)
    msgs = []
    for k in range(1200):  # reference, 60 s
        t = 10.0 + k * 0.05
        if 20.0 < t < 21.0:
            continue  # a reference outage: states go stale
        pos = (100.0 * t, 5.0 * t, 1000.0 - 2.0 * t)
        msgs.append(("ref", t + 0.003, ENC.encode(t, pos, quat_z(0.05 * t), (100.0, 5.0, -2.0),
                                                   (0, 0, 0.05))))
    is_late = rng.random(3000) < late
    for k in range(3000):  # state
        slot = 10.0 + k * 0.02 + 0.004
        t = slot - late_s if is_late[k] and k > 10 else slot
        if outlier and k == 1500:
            t = slot + 1e8
        if k == 0:
            t += first
        grow = math.exp(0.6 * (slot - 50.0)) if slot > 50 else 0.0
        d = rng.normal(size=3) * 0.3 + np.array([grow, 0, 0])
        pos = (100.0 * t + d[0], 5.0 * t + d[1], 1000.0 - 2.0 * t + d[2])
        q = quat_z(0.05 * t + 0.01 * rng.normal())
        if k == 700:
            q = (0.0, 0.0, 0.0, 0.0)  # bad quaternion
        msgs.append(("state", slot + rng.uniform(0.0, 0.015),
                     ENC.encode(t, pos, q, (100.0 + d[0], 5.0, -2.0), (0, 0, 0.05))))
    if loop:  # the bag loops: a second copy with stamps going back
        msgs += [(r, t + 70.0, raw) for r, t, raw in msgs[:400]]
        msgs += [(r, t - 55.0 + 70.0, ENC.encode(t - 55.0, (0, 0, 0), (0, 0, 0, 1), (0, 0, 0),
                                                  (0, 0, 0)))
                 for r, t, raw in [("ref", 10.0 + 0.05 * i, None) for i in range(5)]]
    msgs.sort(key=lambda m: m[1])
    return msgs


CFG = MonitorConfig(components=["position", "velocity", "attitude"],
                    weights=[1.0, 1.0, 100.0], reference_timeout_s=0.2).with_values(
    window_s=1.0, amplitude_floor=1.5, hold_s=0.2)


def run_streaming(msgs, cfg=CFG, clock=Clock.STAMP):
    """The node's path, message by message (on the replay's clock unless told), then flushed."""
    pipe = MonitorPipeline(cfg, clock=clock)
    rows = []
    for role, t, raw in msgs:
        m = TS.deserialize_cdr(raw, "nav_msgs/msg/Odometry")
        if role == "ref":
            rows += pipe.on_reference(m, t)
        else:
            rows += pipe.on_state(m, t)
    rows += pipe.flush()
    return pipe, rows


def run_vectorised(msgs, cfg=CFG, chunk=1000):
    """The replay's path, in chunks, with the end of the log as a last empty chunk."""
    pipe = MonitorPipeline(cfg, clock=Clock.STAMP)
    ext = CdrExtractor("nav_msgs/msg/Odometry", frames=pipe.state.frames_table)
    cols = {n: [] for n in ("t", *INDICATOR_NAMES)}
    events = []
    starts = list(range(0, len(msgs), chunk)) + [len(msgs)]
    for a in starts:
        part = msgs[a:a + chunk]
        arrays = {}
        for role in ("state", "ref"):
            sel = [(a + i, m) for i, m in enumerate(part) if m[0] == role]
            d = ext.extract([m[2] for _, m in sel])
            arrays[role] = FieldArrays.from_extract(
                d, [i for i, _ in sel], [round(m[1] * 1e9) for _, m in sel])
        res, _src = process_arrays(pipe.state, pipe.params, arrays["state"], arrays["ref"],
                                   final=a == len(msgs))
        if res is None:
            continue
        acc = res["accepted"]
        for n in cols:
            cols[n].append(res[n][acc])
        events += res.events
    return pipe, {n: np.concatenate(v) if v else np.zeros(0) for n, v in cols.items()}, events


def compare(rows, cols):
    assert len(rows) == len(cols["t"]) > 0
    np.testing.assert_array_equal([r.t for r in rows], cols["t"])
    for n in ("alarm", "valid"):
        np.testing.assert_array_equal([getattr(r, n) for r in rows], cols[n])
    for n in INDICATOR_NAMES:
        if n in ("alarm", "valid"):
            continue
        a = np.array([getattr(r, n) for r in rows], dtype=float)
        b = cols[n]
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), n)
        m = np.isfinite(a)
        # j_risk = alpha^2 / beta carries alpha's relative error twice and beta's once
        rtol = 3e-9 if n == "j_risk" else 1e-9
        np.testing.assert_array_less(np.abs(a[m] - b[m]), tolerance(n, a[m], rtol), err_msg=n)


@pytest.mark.parametrize("chunk", [97, 1000, 100000])
def test_streaming_pipeline_equals_vectorised(chunk):
    msgs = scenario()
    pipe_s, rows = run_streaming(msgs)
    pipe_v, cols, events = run_vectorised(msgs, chunk=chunk)
    compare(rows, cols)
    assert pipe_s.state.counters == pipe_v.state.counters
    assert pipe_s.state.estimator.counters == pipe_v.state.estimator.counters
    assert pipe_s.state.estimator.pop_events() == events
    c = pipe_s.state.counters
    assert c.stale_reference > 0 and c.bad_state == 1
    assert any(e.kind == "raised" for e in events)


def _spd_whitening(n: int, seed: int = 3) -> list[float]:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    e, v = np.linalg.eigh(a @ a.T / n + 0.5 * np.eye(n))
    return ((v / np.sqrt(e)) @ v.T).ravel().tolist()  # S^(-1/2) of an SPD S


@pytest.mark.parametrize("form", ["symmetric", "triangular"])
def test_a_full_weight_matrix_gives_the_same_bits_on_both_paths(form):
    """W (9x9) on the scenario (a bad quaternion, a reference outage, a divergence): the
    node's path and the replay's make the same samples, counters and events (W itself
    is applied in the same order on both: config.weights.matvec)."""
    w = np.array(_spd_whitening(9)).reshape(9, 9)
    if form == "triangular":
        w = np.linalg.inv(np.linalg.cholesky(np.linalg.inv(w @ w)))  # inverse Cholesky factor
        w = np.linalg.inv(np.linalg.cholesky(np.linalg.inv(w.T @ w)))
    cfg = CFG.with_values(weights=w.ravel().tolist())
    msgs = scenario()
    pipe_s, rows = run_streaming(msgs, cfg=cfg)
    pipe_v, cols, events = run_vectorised(msgs, cfg=cfg, chunk=700)
    assert pipe_s.params.perturbation.matrix is not None
    np.testing.assert_array_equal([r.t for r in rows], cols["t"])
    compare(rows, cols)  # within the paths' stated tolerance (the attitude error's rounding)
    assert pipe_s.state.counters == pipe_v.state.counters
    assert pipe_s.state.estimator.pop_events() == events
    assert any(e.kind == "raised" for e in events)


def test_a_diagonal_matrix_is_the_per_element_weights_to_the_bit():
    per = [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 100.0, 100.0, 100.0]
    a = run_vectorised(scenario(), cfg=CFG.with_values(weights=per), chunk=700)[1]
    b = run_vectorised(scenario(), cfg=CFG.with_values(weights=np.diag(per).ravel().tolist()),
                       chunk=700)[1]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], k)


@pytest.mark.parametrize("late", [0.01, 0.05])
def test_late_states_are_dropped_and_counted_the_window_goes_on(late):
    """A state stamped 0.15 s before the one before it is out of order, not a clock reset."""
    clean_s, clean_rows = run_streaming(scenario())
    msgs = scenario(late=late)
    pipe_s, rows = run_streaming(msgs)
    pipe_v, cols, _ = run_vectorised(msgs, chunk=500)
    compare(rows, cols)
    assert pipe_s.state.estimator.counters == pipe_v.state.estimator.counters
    c, c0 = pipe_s.state.estimator.counters, clean_s.state.estimator.counters
    n_late = c.late_t
    assert n_late > 0 and c.time_backwards == 0
    # each late state costs itself only (those in an outage were never compared)
    assert c.accepted == c0.accepted - n_late
    n_valid = sum(r.valid for r in rows)
    assert n_valid >= sum(r.valid for r in clean_rows) - 3 * n_late
    # the node's clock gives the same rule
    node, _ = run_streaming(msgs, clock=Clock.RECEIVE)
    assert node.state.estimator.counters.late_t == n_late


def test_a_state_stamped_far_ahead_does_not_hold_the_states_behind_it():
    """Decided at the next reference (beyond the lead a window could reach), not at the end."""
    msgs = scenario(outlier=True)
    pipe_s, rows = run_streaming(msgs)
    pipe_v, cols, _ = run_vectorised(msgs, chunk=500)
    compare(rows, cols)
    assert pipe_s.state.counters == pipe_v.state.counters
    clean, clean_rows = run_streaming(scenario())
    assert len(rows) >= len(clean_rows) - 3  # itself, and the reset it causes
    assert pipe_s.state.counters.samples == clean.state.counters.samples - 1
    lost, lost0 = (sum(p.state.counters.unmatched().values()) for p in (pipe_s, clean))
    assert lost == lost0 + 1


@pytest.mark.parametrize("first", [100.0, 59.0, 10.0, -5.0, 1e8])
def test_an_outlier_first_stamp_is_dropped_and_counted_alike_on_both_paths(first):
    """The first state stamped far off: one state lost, one counted rejection, the same on
    the node's path and the replay's, and the time base is the states' that follow."""
    msgs = scenario(first=first)
    pipe_s, rows = run_streaming(msgs)
    pipe_v, cols, _ = run_vectorised(msgs, chunk=500)
    compare(rows, cols)
    assert pipe_s.state.counters == pipe_v.state.counters
    assert pipe_s.state.estimator.counters == pipe_v.state.estimator.counters
    clean, clean_rows = run_streaming(scenario())
    assert pipe_s.state.counters.samples == clean.state.counters.samples - 1
    lost, lost0 = (sum(p.state.counters.unmatched().values()) + p.state.estimator.counters.rejected
                   for p in (pipe_s, clean))
    assert lost == lost0 + 1
    assert rows[0].t == pytest.approx(10.024, abs=1e-9)  # the second state's stamp


def test_reference_loop_takes_streaming_rules_too():
    msgs = scenario(seed=1, loop=True)
    pipe_s, rows = run_streaming(msgs)
    pipe_v, cols, _ = run_vectorised(msgs, chunk=500)
    compare(rows, cols)
    assert pipe_s.state.counters == pipe_v.state.counters
    assert pipe_s.state.counters.reference_backwards >= 1


def test_interpolation_is_exact_on_a_linear_reference():
    cfg = MonitorConfig(components=["position", "velocity"]).with_values(eps=1e-9)
    pipe = MonitorPipeline(cfg)
    for k in range(50):  # references at 10 Hz, each followed by a state before it
        t = k * 0.1
        pipe.on_reference(TS.deserialize_cdr(ENC.encode(t, (3.0 * t, -t, 2.0), (0, 0, 0, 1),
                                                        (3.0, -1.0, 0.0), (0, 0, 0)),
                                             "nav_msgs/msg/Odometry"), t)
        if k == 0:
            continue
        t = k * 0.1 - 0.037  # between the last two references
        (r,) = pipe.on_state(TS.deserialize_cdr(ENC.encode(t, (3.0 * t, -t, 2.0),
                                                           (0, 0, 0, 1), (3.0, -1.0, 0.0),
                                                           (0, 0, 0)),
                                                "nav_msgs/msg/Odometry"), t)
        assert r.log_norm < math.log(1e-8)  # dX = 0 up to rounding of 3 t
    # a state 1 s after the newest reference is held, then stale (timeout 0.5 s) once its
    # wait has run out
    t = 4.9 + 1.0
    assert pipe.on_state(TS.deserialize_cdr(ENC.encode(t, (0, 0, 0), (0, 0, 0, 1), (0, 0, 0),
                                                       (0, 0, 0)), "nav_msgs/msg/Odometry"),
                         t) == ()
    assert len(pipe.state.held) == 1
    assert pipe.tick(t + pipe.params.wait_s) == () and len(pipe.state.held) == 1  # not yet
    assert pipe.tick(t + pipe.params.wait_s + 1e-6) == ()
    assert len(pipe.state.held) == 0
    assert pipe.state.counters.stale_reference == 1 and pipe.state.counters.wait_expired == 1


def test_status_levels_and_indicator_vector():
    cfg = MonitorConfig()
    pipe = MonitorPipeline(cfg)
    assert monitor_status(cfg, None, False, None, 0.1).level == STALE
    assert monitor_status(cfg, None, False, 0.1, 5.0).level == STALE
    assert monitor_status(cfg, None, True, 0.1, 0.1).level == ERROR
    from falm_monitor.estimator import Indicators
    from falm_monitor.estimator.records import INDICATORS

    def ind(log_norm, p_bound=1.0, level=0, alarm=False):
        # every field of the table, by name (a column added anywhere gets its default)
        base = {s.name: s.kind(0) for s in INDICATORS}
        return Indicators(**{**base, "t": 1.0, "log_norm": log_norm, "alpha_inst": 0.1,
                             "alpha": 0.2, "alpha_se": 0.04, "alpha_norm": math.nan,
                             "beta": 0.01, "j_risk": 4.0, "p_bound": p_bound,
                             "instability_frequency": 0.5, "cumulative_instability": 0.1,
                             "level": level, "alarm": alarm, "valid": True})

    high = ind(math.log(5.0))
    # the level is the monitor's: p_bound 1 above the floor is a value, not a WARN
    assert monitor_status(cfg, high, False, 0.1, 0.1).level == OK
    assert monitor_status(cfg, ind(math.log(0.5)), False, 0.1, 0.1).level == OK  # below floor
    warned = monitor_status(cfg, ind(math.log(0.5), level=1), False, 0.1, 0.1)
    assert warned.level == WARN and "5.0 standard errors" in warned.message
    alarmed = ind(math.log(5.0), level=2, alarm=True)
    assert monitor_status(cfg, alarmed, True, 0.1, 0.1).level == ERROR
    # silent inputs: STALE, but a latched alarm stays ERROR (an aggregator ranks STALE
    # above ERROR and would hide it), and says the inputs are silent
    latched = monitor_status(cfg, alarmed, True, 5.0, 5.0)
    assert latched.level == ERROR and "state silent for 5.0 s" in latched.message
    assert monitor_status(cfg, high, False, 5.0, 0.1).level == STALE
    # inputs arrive but every state is rejected: the monitor cannot see, never OK
    blind = monitor_status(cfg, high, False, 0.1, 0.1, "late_t", since_sample_s=3.0)
    assert blind.level == WARN and "late_t" in blind.message
    assert monitor_status(cfg, high, False, 0.1, 0.1, "late_t", since_sample_s=0.1).level == OK
    # an input losing messages: WARN above 1 %, ERROR above 25 %, the share named
    from falm_monitor.core.status import loss_fraction

    assert loss_fraction(990, 10) == 0.01 and loss_fraction(0, 0) == 0.0
    some = monitor_status(cfg, high, False, 0.1, 0.1, lost={"state": 0.05, "reference": 0.0})
    assert some.level == WARN and "state input lost 5 %" in some.message
    most = monitor_status(cfg, high, False, 0.1, 0.1, lost={"state": 0.0, "reference": 0.96})
    assert most.level == ERROR and "reference input lost 96 %" in most.message
    assert monitor_status(cfg, high, False, 0.1, 0.1, lost={"state": 0.005}).level == OK
    assert monitor_status(cfg, alarmed, True, 0.1, 0.1, lost={"state": 0.5}).level == ERROR
    from falm_monitor.core.status import INDICATOR_KEYS, indicator_values

    vals = indicator_values(alarmed, True)
    assert list(vals) == list(INDICATOR_KEYS) and vals["level"] == "2"
    assert vals["alarm"] == "true" and vals["alpha [1/s]"] == "0.2"
    assert indicator_values(None, False) == {"level": "0", "alarm": "false"}
    v = indicator_vector(high)
    at = dict(zip(INDICATOR_LABELS, v))  # by name: a column added anywhere moves nothing
    assert len(v) == len(INDICATOR_LABELS) and at["t"] == 1.0 and at["alpha_se"] == 0.04
    assert [at["level"], at["alarm"], at["valid"]] == [0.0, 0.0, 1.0]
    assert pipe.params.warnings == ()



def test_diagnostics_and_the_summary_read_one_frozen_record_of_the_pipeline():
    """/diagnostics and summary.json format pipe.figures(): one count, one value."""
    import dataclasses
    from pathlib import Path

    from falm_monitor.core.result import DiagnosticsReport, InputFigures
    from falm_monitor.core.runstats import Stats, run_result
    from falm_monitor.core.status import diagnostic_values

    pipe, rows = run_streaming(scenario())
    fig = pipe.figures()
    with pytest.raises(dataclasses.FrozenInstanceError):
        fig.alarm = False
    assert fig.alarm == pipe.state.estimator.alarm and fig.pipeline["n_state"] == 3000
    quiet = InputFigures(0.1, 0, 0, 0, 0)
    vals = diagnostic_values(DiagnosticsReport(OK, "nominal", rows[-1], fig,
                                               {"state": quiet, "reference": quiet}, 0.25,
                                               "", "single"))
    assert {k: vals[f"pipeline.{k}"] for k in fig.pipeline} == {
        k: str(v) for k, v in fig.pipeline.items()}
    assert {k: vals[f"estimator.{k}"] for k in fig.estimator} == {
        k: str(v) for k, v in fig.estimator.items()}
    assert vals["alarm"] == str(fig.alarm).lower() and vals["input.busy_fraction"] == "0.250"
    assert vals["association.held_now"] == "0" and vals["association.wait_s"] == f"{fig.wait_s:g}"
    assert "pipeline.phase_changes" not in vals and "alignment" not in vals
    result = run_result(Path("x.mcap"), fig, pipe.params.config, Stats(), {}, {
        "n_read": 0, "n_claimed": 0, "log_kind": "mcap", "phase_changes": 0})
    summary = result.to_json()
    assert summary["n_state"] == fig.pipeline["n_state"] and "bag" not in summary
    assert {k: summary["n_rejected"][k] for k in fig.unmatched} == fig.unmatched
    assert summary["association"]["clock"] == fig.clock == "stamp"
    assert "tf" not in summary and fig.tf is None


def test_a_busy_node_is_never_ok_but_an_alarm_stays_error():
    cfg = MonitorConfig()
    st = monitor_status(cfg, None, False, 0.1, 0.1, busy=0.95)
    assert st.level == WARN and st.message.startswith("busy 95 % of the time")
    assert monitor_status(cfg, None, False, 0.1, 0.1, busy=0.85).level == OK
    assert monitor_status(cfg, None, True, 0.1, 0.1, busy=0.95).level == ERROR
    assert monitor_status(cfg, None, False, 5.0, 0.1, busy=0.95).level == STALE

def test_the_indicator_table_drives_every_output():
    """CSV columns and formats, falm/indicators' labels and vector: the table's order."""
    from falm_monitor.estimator import Indicators
    from falm_monitor.estimator.records import INDICATORS
    from falm_monitor.io.results.outputs import CSV_COLUMNS, CSV_FORMATS, csv_text

    names = [s.name for s in INDICATORS]
    assert list(CSV_COLUMNS) == list(INDICATOR_LABELS) == ["t", *names]
    # the record is made from the table, and refuses values for another table
    assert list(Indicators._fields) == ["t", *names]
    with pytest.raises(TypeError):
        Indicators._make([0.0] * len(names))
    assert [f == "%d" for f in CSV_FORMATS[1:]] == [s.flag for s in INDICATORS]
    _, rows = run_streaming(scenario())
    ind = next(r for r in rows if r.valid and r.alarm is not None)
    # the step fills every field of the table (it builds the record with tuple.__new__,
    # which checks no length)
    assert tuple.__len__(ind) == len(Indicators._fields), (
        f"estimator/streaming.py step's last statement gives {tuple.__len__(ind)} values, the "
        f"table (estimator/records.py INDICATORS) {len(Indicators._fields)} fields")
    vec = indicator_vector(ind)
    assert vec == [float(getattr(ind, n)) for n in INDICATOR_LABELS]
    # each column written with its format: a float keeps its digits, a flag is 0/1
    block = np.array([vec])
    cells = csv_text(block).strip().split(",")
    assert len(cells) == len(CSV_COLUMNS)
    for cell, spec, v in zip(cells[1:], INDICATORS, vec[1:]):
        if spec.flag:
            assert cell in ("0", "1")
        elif math.isfinite(v):
            assert float(cell) == pytest.approx(v, rel=1e-11, abs=1e-300)
    with pytest.raises(ValueError, match="indicator table"):
        csv_text(np.zeros((1, len(CSV_COLUMNS) + 1)))


def test_the_csv_writer_process_writes_the_bytes_the_replay_would(tmp_path):
    """indicators.csv from the writer process (long logs) equals the in-process file,
    NaN, infinities and a one-row block included; a block of another width is refused
    before it reaches the process."""
    from falm_monitor.io.results.outputs import CSV_FORMATS, CsvSink

    rng = np.random.default_rng(3)
    blocks = [rng.standard_normal((n, len(CSV_FORMATS))) for n in (1, 3000, 7)]
    blocks[1][5, 2:5] = [np.nan, np.inf, -np.inf]
    for b in blocks:
        b[:, 0] += 1.7e9
    text = {}
    for parallel in (False, True):
        path = tmp_path / f"{parallel}.csv"
        with CsvSink(path, parallel) as sink:
            for b in blocks:
                sink.write(b)
            if parallel:
                with pytest.raises(ValueError, match="indicator table"):
                    sink.write(np.zeros((2, len(CSV_FORMATS) + 1)))
        text[parallel] = path.read_bytes()
    assert text[True] == text[False] and text[True].count(b"\n") == 1 + 3008


@settings(max_examples=examples(200), deadline=None)
@given(rate=st.sampled_from([10.0, 50.0, 100.0, 1000.0]), n=st.integers(20, 300),
       at=st.floats(0.1, 0.9), offset=st.one_of(st.floats(-1e9, 1e9), st.sampled_from(
           [0.0, 1e8, -1e8, 10.0, 59.0, -5.0, 61.0])),
       replace=st.booleans(), lost=st.integers(0, 30), seed=st.integers(0, 2**16))
def test_an_input_stamp_outlier_costs_one_event_and_real_losses_are_counted(
        rate, n, at, offset, replace, lost, seed):
    """The node's loss estimate from header stamps: one stray stamp anywhere (a
    driver's zero, a clock error of any size, forward or back) is at most one counted
    event and never a phantom loss; ``lost`` messages missing in a run are counted
    exactly; a little jitter changes neither."""
    from falm_monitor.core.status import InputRate

    rng = np.random.default_rng(seed)
    base = 1000.0 + np.arange(n) / rate + rng.uniform(-0.05, 0.05, n) / rate
    k = int(at * n)
    if k < 12:  # the period is learned on the first steps
        k = 12
    stray = base[k] + offset
    ts = list(base)
    if abs(offset) > 2.0 / rate:
        if replace:
            ts[k] = stray
        else:
            ts.insert(k, stray)
        r = InputRate()
        for t in ts:
            r.add(t)
        assert r.dropped == 0 and r.jumps <= 1, (r.dropped, r.jumps)
    if lost and k + lost + 2 < n:
        ts = list(base[:k]) + list(base[k + lost:])
        r = InputRate()
        for t in ts:
            r.add(t)
        assert r.dropped == lost and r.jumps == 0, (r.dropped, r.jumps)
        assert r.received == len(ts)


# -- following the pipeline's state ---------------------------------------------------------
def package_stacks(run) -> set[tuple[str, ...]]:
    """Every call stack inside the package while ``run()`` runs, as the files it passes
    through (a function calling another of its own file is one visit)."""
    import sys

    pkg = str(Path(falm_monitor.__file__).resolve().parent)
    stacks: set[tuple[str, ...]] = set()

    def prof(frame, event, arg):
        if event != "call":
            return
        files = []
        f = frame
        while f is not None:
            if f.f_code.co_filename.startswith(pkg):
                files.append(f.f_code.co_filename[len(pkg) + 1:])
            f = f.f_back
        files.reverse()
        stacks.add(tuple(x for i, x in enumerate(files) if i == 0 or files[i - 1] != x))

    sys.setprofile(prof)
    try:
        run()
    finally:
        sys.setprofile(None)
    return stacks


def revisits(stacks) -> list[str]:
    """The stacks that come back to a file they left (A -> B -> A)."""
    return sorted(" > ".join(s) for s in stacks if len(set(s)) < len(s))


def test_following_the_state_through_process_arrays_visits_no_file_twice():
    """The chunk's state goes down from pipeline_batch through each stage's module and
    comes back only by returning: no call stack inside the package re-enters a file it
    left, on the vectorised path and on the streaming fallback (a reference loop), with
    phase messages and the end of a log."""
    def fa(n, t0=0.0, off=0.0, seq0=0):
        t = t0 + 0.1 * np.arange(n)
        return FieldArrays(seq=seq0 + 2 * np.arange(n), t=t, ok=np.ones(n, bool),
                           pos=np.c_[t, 0 * t, 0 * t] + off, vel=np.ones((n, 3)),
                           quat=np.tile([0, 0, 0, 1.0], (n, 1)), recv=t.copy(),
                           frame=np.zeros(n, np.int32))

    def vectorised():
        pipe = MonitorPipeline(MonitorConfig(), clock=Clock.STAMP)
        pipe.state.frames_table.code("map")
        process_arrays(pipe.state, pipe.params, fa(200, off=0.01, seq0=1), fa(200))
        process_arrays(pipe.state, pipe.params, fa(50, 20.0, 0.01, 401),
                       fa(50, 20.0, 0.0, 400), phase=[(450, b"a"), (460, b"b")], final=True)
        assert pipe.state.counters.samples == 250 and pipe.state.phase_changes == 1

    def fallback():
        pipe = MonitorPipeline(MonitorConfig(), clock=Clock.STAMP)
        pipe.state.frames_table.code("map")
        ref = fa(100)
        ref.t[50:] -= 3.0  # references out of stamp order: the streaming path
        process_arrays(pipe.state, pipe.params, fa(100, off=0.01, seq0=1), ref,
                       phase=[(30, b"a")], final=True)
        assert pipe.state.counters.samples > 0

    for run in (vectorised, fallback):
        stacks = package_stacks(run)
        assert any("core/matching.py" in s for s in stacks)  # the path was followed
        assert revisits(stacks) == [], revisits(stacks)
    # the check sees a stack that comes back
    assert revisits({("core/pipeline_batch.py", "core/matching.py", "core/pipeline_batch.py")})
