"""The nominal logs ``falm calibrate`` measures: read through the replay's pipeline, checked.

:func:`read_nominal` runs a log up to dX with unit weights (and each sample's
guidance phase, for ``--phase-floors``); :func:`not_nominal` states the two rules
by which a log is refused as not nominal.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import MonitorConfig
from .core.association import Clock
from .core.frames import check_frames
from .core.phases import sample_phases
from .core.pipeline import MonitorPipeline
from .core.pipeline_batch import perturbations
from .errors import InputError, short
from .interfaces import AlignMode
from .io.logs.bags import BagReadError
from .io.logs.extract import Extraction
from .io.logs.probe import check_overlap, probe
from .io.logs.reading import ChunkTape, open_source, read_chunks
from .io.logs.resolve import resolve
from .replay import fit_offline


class Nominal:
    """Hold one log's nominal samples: stamps, dX with unit weights, and what was said."""

    def __init__(self, log: Path, t: np.ndarray, dx: np.ndarray, config: MonitorConfig,
                 labels: list[str], notes: list[str],
                 phases: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.log, self.t, self.dx, self.config = log, t, dx, config
        self.labels, self.notes = labels, notes
        # each sample's phase name and the rows where a change starts (core.phases)
        self.names, self.changes = phases if phases is not None else (
            np.full(len(t), None, dtype=object), np.zeros(0, dtype=np.intp))
        self.z_cache: dict = {}  # z_series by configuration (warning_sigma left out)

    @property
    def hours(self) -> float:
        return float(self.t[-1] - self.t[0]) / 3600.0 if len(self.t) > 1 else 0.0


def read_nominal(log: Path, config: MonitorConfig, explicit: frozenset,
                 phases: bool = False) -> Nominal:
    """Run ``log`` through the replay's pipeline up to dX, with unit weights.

    ``phases``: also each sample's guidance phase (phase_topic, a std_msgs/String).
    """
    unit = MonitorConfig.from_flat({**config.to_flat(), "weights": [1.0]})
    with open_source(log) as src:
        cfg, plan = resolve(src, unit, set(explicit) | {"weights"})
        if phases:
            _check_phase_topic(log, src, plan)
        pipe = MonitorPipeline(cfg, clock=Clock.STAMP)
        ex = Extraction(cfg, pipe.state.frames_table, pipe.params.perturbation.indices)
        pr = probe(src, cfg, plan, pipe.params.perturbation.indices)
        check_overlap(pr, cfg)
        if pr.state_frame is not None and pr.reference_frame is not None:
            check_frames(cfg, pr.state_frame, pr.reference_frame, pr.tf)
        chunks = read_chunks(src, plan, ex)
        if cfg.align != AlignMode.NONE:  # the fit's chunks kept for the pass below
            tape = ChunkTape(lambda: read_chunks(src, plan, ex))
            pipe = MonitorPipeline(cfg, fit_offline(tape.first(), cfg, pipe.state.frames_table)[0],
                                   clock=Clock.STAMP, frames=pipe.state.frames_table)
            chunks = tape.second()
        ts, dxs, notes, last = [], [], list(src.notes) + list(plan.notes), None
        seqs, phase_msgs = [], []
        try:
            for ch in chunks:
                last = ch
                p = perturbations(pipe.state, pipe.params, ch.state, ch.reference, ch.tf)
                if p is None:
                    raise InputError(f"{log}: references out of stamp order (a bag loop?): "
                                     "calibrate needs a log in time order")
                ts.append(p.t)
                dxs.append(p.dx)
                seqs.append(p.seq)
                phase_msgs += ch.phase or []
        except BagReadError as err:
            notes.append(f"damaged: {err}; calibrated on the messages before it")
        if last is not None:
            none = np.zeros(0, dtype=np.intp)
            p = perturbations(pipe.state, pipe.params, last.state.take(none),
                              last.reference.take(none), final=True)
            if p is not None:
                ts.append(p.t)
                dxs.append(p.dx)
                seqs.append(p.seq)
    t = np.concatenate(ts) if ts else np.zeros(0)
    dx = np.concatenate(dxs) if dxs else np.zeros((0, pipe.params.perturbation.dim))
    ok = np.isfinite(t) & np.isfinite(dx).all(axis=1)
    if ok.sum() < 100:
        raise InputError(f"{log}: {int(ok.sum())} usable samples; calibrate needs at least "
                         "100 per log (check the topics with falm replay --list)")
    names, changes = sample_phases(np.concatenate(seqs) if seqs else np.zeros(0, np.int64),
                                   phase_msgs)
    rows = np.flatnonzero(ok)  # a change on a dropped row starts at the next kept one
    changes = np.unique(np.searchsorted(rows, changes))
    changes = changes[changes < len(rows)]
    return Nominal(log, t[ok], dx[ok], cfg, list(pipe.params.perturbation.labels), notes,
                   (names[ok], changes.astype(np.intp)))


def _check_phase_topic(log: Path, src, plan) -> None:
    """--phase-floors names phases by their text: the log needs a String phase topic."""
    if not plan.phase_topic:
        raise InputError("--phase-floors reads the guidance phases of phase_topic: set "
                         "--set phase_topic=/your/phase (a std_msgs/String topic)")
    kind = src.topics[plan.phase_topic].msgtype
    if kind != "std_msgs/msg/String":
        raise InputError(f"{short(str(log), 60)}: phase topic '{plan.phase_topic}' is {kind}; "
                         "--phase-floors names phases by std_msgs/String text")


#: a nominal log's error does not grow: its RMS over the last tenth at most this many
#: times its RMS over the first half, per component (stationary noise: about 1; a random
#: walk's drift: about 2; a diverging error: orders of magnitude)
GROWTH_LIMIT = 5.0
#: nor is one log's error scale this many times the median of the others' (3 logs or more)
SCALE_LIMIT = 5.0


def not_nominal(logs: list[Nominal]) -> str:
    """Return why a log is not nominal ('' when every one is): the two rules above."""
    comps = component_of(logs[0].labels)
    for n in logs:
        k = len(n.t)
        for c in dict.fromkeys(comps):
            cols = np.array(comps) == c
            first = float(np.sqrt(np.mean(n.dx[: k // 2, cols] ** 2)))
            last = float(np.sqrt(np.mean(n.dx[k - k // 10:, cols] ** 2)))
            if last > GROWTH_LIMIT * first and last > 0:
                return (f"{short(str(n.log), 60)} is not nominal: its {c} error grows "
                        f"x{last / max(first, 1e-300):.3g} from its first half to its last "
                        f"tenth (limit x{GROWTH_LIMIT:g}); calibrate on fault-free logs")
    if len(logs) >= 3:
        for c in dict.fromkeys(comps):
            cols = np.array(comps) == c
            rms = np.array([float(np.sqrt(np.mean(n.dx[:, cols] ** 2))) for n in logs])
            for i, n in enumerate(logs):
                others = float(np.median(np.delete(rms, i)))
                if others > 0 and rms[i] > SCALE_LIMIT * others:
                    return (f"{short(str(n.log), 60)} is not nominal: its {c} error is "
                            f"x{rms[i] / others:.3g} the other logs' median (limit "
                            f"x{SCALE_LIMIT:g}); calibrate on fault-free logs")
    return ""


def component_of(labels: list[str]) -> list[str]:
    return [lb.split(".")[0].split("[")[0] for lb in labels]
