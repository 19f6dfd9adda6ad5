"""Offline replay of recorded logs (``falm replay``), no ROS install needed.

Reads rosbag2 folders and files, split mcap folders, ROS 1 bags and PX4 ULog
files (:mod:`falm_monitor.io.logs.bags`, :mod:`falm_monitor.io.logs.ulog`), runs the same
pipeline as the node on the state and reference topics, and writes per log:

* ``indicators.csv``: a row per sample, ``t`` and every indicator (node names);
* ``summary.json``: peaks, means, alarm intervals, counts, topics and config,
  ``"status"``/``"complete"``;
* with ``--write-bag``: ``falm_mcap/``, an mcap bag of the node's output topics.

A log either replays correctly or fails loudly: a pairing whose stamps do not
overlap, whose frames nothing relates, or that yields no valid sample is an
error; a log damaged part-way gives the results of its readable prefix, marked
incomplete. Results are written as a set (:class:`~falm_monitor.io.results.outputs.RunOutput`).

:func:`replay_source` computes a :class:`~falm_monitor.core.result.RunResult`;
:func:`replay_log` opens the log and the run folder around it and writes the
result; the command line is :mod:`falm_monitor.replay_cli` (as evo keeps
``main_ape`` apart from its parser).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

import numpy as np

from .adapters import FrameTable
from .adapters.cdr import header_first
from .adapters.perturbation import Perturbation
from .config import MonitorConfig
from .core.align import (
    NO_ALIGNMENT,
    Alignment,
    AlignmentError,
    fit_alignment,
    window_that_fits,
)
from .core.association import Clock
from .core.frames import check_frames
from .core.pipeline import MonitorPipeline
from .core.pipeline_batch import match_arrays, process_arrays
from .core.result import RunResult
from .core.runstats import Stats, run_result
from .errors import InputError
from .interfaces import (
    AlignMode,
    TimeSource,
)
from .io.logs.extract import Extraction
from .io.logs.probe import check_blank, check_overlap, check_planar, probe
from .io.logs.reading import ChunkTape, open_source, read_chunks
from .io.logs.resolve import resolve
from .io.logs.source import BagReadError, Chunk, LogSource, Plan
from .io.results.outbag import OutputBag
from .io.results.outputs import CSV_COLUMNS, CsvSink, RunOutput
from .io.results.summary import diagnose, write_summary

__all__ = ["CSV_COLUMNS", "open_source", "replay_bag", "replay_log", "replay_source"]



def _phase_header(info) -> bool:
    """Whether the phase topic's messages start with a Header (from the log's definition)."""
    msgdef = getattr(info.connections[0], "msgdef", None) if info.connections else None
    text = ""
    if msgdef is not None and getattr(getattr(msgdef, "format", None), "name", "") == "MSG":
        text = msgdef.data or ""
    return header_first(info.msgtype, text)


def fit_offline(chunks: Iterable[Chunk], config: MonitorConfig, frames: FrameTable
                 ) -> tuple[Alignment, str]:
    """Fit ``align`` on the matched positions of the fit window (the whole overlap: 0).

    Returns the fit and a warning on it ('': none, see :func:`start_after_fit`).

    ``chunks``: the log's first pass (:meth:`~.io.logs.reading.ChunkTape.first`), read with
    the frame codes of ``frames``.
    """
    pipe = MonitorPipeline(config, clock=Clock.STAMP, frames=frames)
    ts, pos_s, pos_r, q0 = [], [], [], None
    t_end = None
    it = iter(chunks)

    def read(whole: bool) -> None:
        """Read matched positions to the fit window's end, or (``whole``) the log's."""
        nonlocal t_end, q0
        for ch in it:
            m = match_arrays(pipe.state, pipe.params, ch.state, ch.reference, ch.tf)
            if m is None or not len(m.idx):
                continue
            st, rf = m.state, m.reference
            if t_end is None:
                t_end = st["t"][0] + config.align_s if config.align_s > 0 else np.inf
                if "quat" in st and "quat" in rf:
                    q0 = (tuple(st["quat"][0]), tuple(rf["quat"][0]))
            if "pos" not in st or "pos" not in rf:
                raise AlignmentError("alignment needs positions in both topics (components "
                                     "must include position)")
            ts.append(st["t"])
            pos_s.append(st["pos"])
            pos_r.append(rf["pos"])
            if not whole and st["t"][-1] > t_end:
                return

    def arrays() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not ts:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        return np.concatenate(ts), np.concatenate(pos_s), np.concatenate(pos_r)

    read(False)
    t, ps, pr = arrays()
    keep = t <= t_end if t_end is not None else np.ones(len(t), dtype=bool)
    try:
        al = fit_alignment(config.align, ps[keep], pr[keep], planar=config.planar,
                           state_quat0=q0[0] if q0 else None, ref_quat0=q0[1] if q0 else None)
    except AlignmentError as err:
        if config.align in (AlignMode.NONE, AlignMode.ORIGIN) or not keep.any():
            raise
        read(True)  # the rest of the log: which window would determine the fit
        t, ps, pr = arrays()
        raise AlignmentError(refused_fit(config, t, ps, pr, str(err))) from None
    return al, start_after_fit(al, t, ps, pr, config)


def refused_fit(config: MonitorConfig, t: np.ndarray, ps: np.ndarray, pr: np.ndarray,
                why: str) -> str:
    """Return the line refusing a fit the motion cannot determine, and a window that can.

    The window is computed on the log (:func:`~.core.align.window_that_fits`); none
    may.
    """
    found = window_that_fits(config.align, t, ps, pr, planar=config.planar,
                             longer_than=config.align_s)
    over = f"the first {config.align_s:g} s" if config.align_s > 0 else "the whole run"
    head = why.split(": ", 1)[-1].split("; fit a window")[0]
    if found is None:
        return (f"--align {config.align} over {over}: {head}; no stretch of this log "
                "determines it: use --align origin")
    w, al = found
    cond = al.conditioning
    fix = "--align-s 0 (the whole run)" if w == 0 else f"--align-s {w:g}"
    return (f"--align {config.align} over {over}: {head}; {fix} determines it "
            f"(+-{cond.rotation_sd_deg:.2g} deg)")


def start_after_fit(alignment: Alignment, t: np.ndarray, ps: np.ndarray, pr: np.ndarray,
                    config: MonitorConfig) -> str:
    """Return a warning when a fit over the whole run leaves the start beyond the limit.

    A drifting estimate fitted end to end is wrong at both ends: its first states
    land more than the divergence limit away and alarm from the start, by the fit,
    not the flight. ``t``, ``ps``, ``pr``: the matched stamps and positions (unaligned
    state, reference); the first 20, weighed by the amplitude's position weights, are
    checked; '' when they are within the limit, or the fit was of the start. The
    window it proposes is one that determines the fit (never one it would refuse).
    """
    if config.align in (AlignMode.NONE, AlignMode.ORIGIN) or config.align_s > 0 or not len(ps):
        return ""
    t_all, ps_all, pr_all = t, ps, pr
    ps, pr = ps[:20], pr[:20]
    pert = Perturbation(config)
    w = [wt for wt, lab in zip(pert.weights, pert.labels) if lab.startswith("position.")]
    limit = math.exp(config.estimator.log_limit)
    if not w or not math.isfinite(limit):
        return ""
    moved, _, _ = alignment.apply_batch(ps, None, None)
    d = (moved - pr)[:, :len(w)] * np.asarray(w)
    worst = float(np.sqrt((d * d).sum(axis=1)).max())
    if worst <= limit:
        return ""
    found = window_that_fits(config.align, t_all, ps_all, pr_all, planar=config.planar)
    fix = (f"fit the start with --align-s {found[0]:g}" if found is not None and found[0] > 0
           else "no shorter stretch determines the fit: try --align origin")
    return (f"--align {config.align} fitted over the whole run leaves its start "
            f"{worst / max(w):.3g} m off (beyond the divergence limit, {limit:g} in dX units): "
            f"alarms at the start are the fit's; {fix}")


def _replay_into(src, chunks: Iterable[Chunk], plan: Plan, pipe: MonitorPipeline, out: Path,
                 write_bag: bool, progress: bool) -> tuple[Stats, int, BagReadError | None]:
    """Run the main pass: ``chunks`` through the pipeline into the run folder.

    The chunks were read with ``pipe.state.frames_table``'s frame codes.
    """
    stats = Stats(log_floor=pipe.state.estimator.params.alarm.log_floor)
    claimed = _claimed(src, plan)
    bar = None
    if progress:
        from tqdm import tqdm  # progress bars: the well-kept standard for this

        bar = tqdm(total=claimed, unit="msg", unit_scale=True, desc=Path(src.path).name,
                   file=sys.stderr, leave=False)
    read, damage = 0, None
    ref_last, ref_steps = None, []
    obag_cm = OutputBag(out / "falm_mcap") if write_bag else None

    def emit(res, recv) -> None:
        if res is None:
            return
        acc = res["accepted"]
        rows = {k: v[acc] for k, v in res.items()}
        stats.add(rows, res.events, None if res.log_floor is None else res.log_floor[acc])
        sink.write(np.column_stack([rows[c].astype(float) for c in CSV_COLUMNS]))
        if obag is not None:
            obag.write(np.round(recv[acc] * 1e9).astype(np.int64), rows)

    try:
        with CsvSink(out / "indicators.csv", parallel=claimed > 400_000) as sink:
            obag = obag_cm.__enter__() if obag_cm is not None else None
            last = None
            try:
                for ch in chunks:
                    read += ch.n_read
                    last = ch
                    if stats.t_log is None and len(ch.state):
                        stats.t_log = _first_stamp(ch.state, pipe.params.config)
                    if len(ref_steps) < 1000 and len(ch.reference):
                        rt = ch.reference.t[np.isfinite(ch.reference.t)]
                        if ref_last is not None and len(rt):
                            rt = np.concatenate([[ref_last], rt])
                        ref_steps += np.diff(rt)[:1000].tolist()
                        ref_last = float(rt[-1]) if len(rt) else ref_last
                    emit(*process_arrays(pipe.state, pipe.params, ch.state, ch.reference,
                                         ch.tf, ch.phase))
                    if bar is not None:
                        bar.update(ch.n_read)
                if last is not None:  # the end of the log: decide the states still held
                    none = np.zeros(0, dtype=np.intp)
                    emit(*process_arrays(pipe.state, pipe.params, last.state.take(none),
                                         last.reference.take(none), final=True))
            except BagReadError as err:
                damage = err
                if last is not None:  # the readable prefix ends here: decide what is held
                    none = np.zeros(0, dtype=np.intp)
                    emit(*process_arrays(pipe.state, pipe.params, last.state.take(none),
                                         last.reference.take(none), final=True))
            finally:
                if obag_cm is not None:
                    obag_cm.__exit__(*sys.exc_info())
    finally:
        if bar is not None:
            bar.close()
    steps = [s for s in ref_steps if s > 0]
    stats.ref_steps = steps
    return stats, read, damage


#: what a run with nothing computed keeps in its summary.json, beside the error
FAILED_KEEPS = ("log", "topics", "n_state", "n_reference", "n_samples", "n_valid",
                "n_rejected", "rejected_reasons", "n_events", "association", "warnings",
                "n_read", "n_claimed", "duration_s")


def _first_stamp(state, config: MonitorConfig) -> float | None:
    """Return the log's start in the monitor's time base: its first plausible state stamp.

    The first state message whose next one follows it by a step of 0 to
    ``max_gap_s``: one outlier stamp at the start (2.1e9 among 1.7e9, or 0)
    must not shift every "since start" time. None while no such pair is seen.
    """
    t = state.t if config.time_source == TimeSource.HEADER else state.recv
    if t is None:
        return None
    t = np.asarray(t, dtype=float)
    t = t[np.isfinite(t)]
    d = np.diff(t)
    ok = np.flatnonzero((d >= 0.0) & (d <= config.estimator.max_gap_s))
    return float(t[ok[0]]) + config.state_time_offset_s if len(ok) else None


def _claimed(src: LogSource, plan: Plan) -> int:
    """Return the messages the log claims on the replayed topics (each topic once)."""
    return src.claimed_on((plan.state_topic, plan.reference_topic, *plan.tf_topics))


def _nothing_computed(result: RunResult, config: MonitorConfig, warnings: list[str]) -> str:
    """Return one line on why a run has no valid sample."""
    n, s = result.n_state, result.n_samples
    also = f"; {warnings[-1]}" if warnings else ""
    if s and not result.n_valid:
        dur = result.duration_s
        w = config.estimator.window_s
        if dur < w:
            return (f"no valid sample: the {s} samples span {dur:.3g} s but window_s is "
                    f"{w:g} s (a valid sample needs a filled window){also}")
        return (f"no valid sample: {s} samples, but the window never held min_samples = "
                f"{config.estimator.min_samples} over window_s = {w:g} s (or max_gap_s = "
                f"{config.estimator.max_gap_s:g} kept resetting it){also}")
    why = warnings[-1] if warnings else "every state was rejected"
    return f"no valid sample from {n} state messages: {why}"


def replay_log(log: Path, config: MonitorConfig, out: Path, *, explicit: frozenset = frozenset(),
               write_bag: bool = False, progress: bool = False, overwrite: bool = False
               ) -> RunResult:
    """Replay one log into ``out``; return its result (also written as summary.json).

    :func:`replay_source` computes (indicators.csv and the output bag stream into the
    run folder as it goes); summary.json is the result's record
    (:func:`~falm_monitor.io.results.summary.write_summary`); the folder is committed
    as a set.

    Args:
        log: the log (see :func:`open_source`).
        config: the monitor configuration.
        out: the run folder (written as a set; a failure leaves a failed marker).
        explicit: the parameters the user set; the others (types) come from the log.
        write_bag: also write the output topics as an mcap bag.
        progress: show a progress bar.
        overwrite: replace a non-empty ``out``.

    Returns:
        The result; ``complete`` is False when the log was damaged part-way (its
        readable prefix was replayed); ``wall_time_s`` the replay's wall time.

    Raises:
        FalmError: the log, its topics, frames or stamps cannot be used; nothing
            valid was computed; the results cannot be written (one line).
    """
    wall = time.perf_counter()
    with RunOutput(out, overwrite) as run, open_source(log) as src:
        result = replay_source(src, log, config, run.path, explicit=explicit,
                               write_bag=write_bag, progress=progress)
        write_summary(run.path / "summary.json", result)
        run.commit()
    return replace(result, wall_time_s=time.perf_counter() - wall)


def replay_source(src: LogSource, log: Path, config: MonitorConfig, folder: Path, *,
                  explicit: frozenset = frozenset(), write_bag: bool = False,
                  progress: bool = False) -> RunResult:
    """Run an opened log through the pipeline; return its result.

    The per-sample outputs (indicators.csv, with ``write_bag`` the output bag) are
    streamed into ``folder``; nothing else is written.

    Raises:
        FalmError: as :func:`replay_log`.
    """
    config, plan = resolve(src, config, set(explicit))
    header = bool(plan.phase_topic) and _phase_header(src.topics[plan.phase_topic])
    pipe = MonitorPipeline(config, clock=Clock.STAMP, phase_header=header)
    ex = Extraction(config, pipe.state.frames_table, pipe.params.perturbation.indices)
    pr = probe(src, config, plan, pipe.params.perturbation.indices)
    check_overlap(pr, config)
    if pr.state_frame is not None and pr.reference_frame is not None:
        check_frames(config, pr.state_frame, pr.reference_frame, pr.tf)
    # the replay's own notes (the reader keeps its notes on the log)
    notes = [n for n in (check_blank(pr, config, set(explicit)), check_planar(pr, config))
             if n]
    alignment = NO_ALIGNMENT
    chunks: Iterable[Chunk] = read_chunks(src, plan, ex)
    if config.align != AlignMode.NONE:  # the fit's chunks kept for the main pass
        tape = ChunkTape(lambda: read_chunks(src, plan, ex))
        alignment, note = fit_offline(tape.first(), config, pipe.state.frames_table)
        if note:
            notes.append(note)
        pipe = MonitorPipeline(config, alignment, clock=Clock.STAMP,
                               frames=pipe.state.frames_table, phase_header=header)
        chunks = tape.second()
    stats, read, damage = _replay_into(src, chunks, plan, pipe, folder, write_bag, progress)
    claimed = _claimed(src, plan)
    if read == 0 and claimed > 0 and damage is None:
        raise InputError(f"{log}: metadata claims {claimed} messages on the state and "
                         "reference topics, but none could be read (truncated or "
                         "corrupted?)")
    topics = {"state": plan.state_topic, "reference": plan.reference_topic,
              "phase": plan.phase_topic,
              "state_type": config.state_type, "reference_type": config.reference_type,
              "tf": list(plan.tf_topics), "frames": {"state": pr.state_frame,
                                                     "reference": pr.reference_frame}}
    result = run_result(log, pipe.figures(), config, stats, topics, {
        "n_read": read, "n_claimed": claimed, "log_kind": src.kind,
        "phase_changes": pipe.state.phase_changes})
    warnings = list(pipe.params.warnings) + list(src.notes) + list(plan.notes) + notes
    warnings += diagnose(result, config, float(np.median(stats.ref_steps))
                         if stats.ref_steps else pr.reference_period)
    done: dict = {}
    if damage is not None:
        done = {"status": "incomplete", "complete": False,
                "incomplete_reason": f"{damage}; results cover the {read} messages before it"}
    elif read != claimed and claimed:
        warnings.append(f"the metadata claims {claimed} messages on these topics; the "
                        f"storage held {read}" + (" (more: files that overlap?)"
                                                  if read > claimed else ""))
    if src.damaged:
        done = {"status": "incomplete", "complete": False, "incomplete_reason": src.damaged}
    result = replace(result, warnings=warnings, **done)
    if not result.n_valid:
        d = result.to_json()
        raise InputError(f"{log}: " + _nothing_computed(result, config, warnings),
                         details={k: d[k] for k in FAILED_KEEPS if k in d})
    return result


def replay_bag(bag: Path, config: MonitorConfig, out: Path, *, write_bag: bool = False,
               progress: bool = False, overwrite: bool = True, explicit=None) -> dict:
    """:func:`replay_log` as earlier versions called it (a library call replaces ``out``).

    ``explicit`` defaults to every topic and type parameter of ``config`` being
    meant (a library caller builds the configuration it wants).
    """
    if explicit is None:
        explicit = frozenset({"state_topic", "reference_topic", "state_type",
                              "reference_type"})
    return replay_log(bag, config, out, explicit=frozenset(explicit), write_bag=write_bag,
                      progress=progress, overwrite=overwrite)
