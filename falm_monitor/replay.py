"""Offline replay of recorded ROS 2 bags (``falm replay``), no ROS install needed.

Reads sqlite3 and mcap bags with ``rosbags`` (the bag's own message definitions,
the ROS2_JAZZY typestore as fallback), runs the same pipeline as the node on the
state and reference topics, and writes per bag:

* ``indicators.csv``: a row per sample, ``t`` and every indicator (node names);
* ``summary.json``: peaks, means, alarm intervals, counts, topics and config;
* with ``--write-bag``: ``falm_mcap/``, an mcap bag of the node's output topics.

Fast path: the needed fields are read straight from the CDR bytes
(:class:`~falm_monitor.adapters.CdrExtractor`) and processed in chunks by the
vectorised pipeline, so memory stays bounded and the replay runs near the speed
of reading the bag. Exit codes: 0 done, 1 alarm with ``--fail-on-alarm``, 2 bad
usage or input (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from .adapters import HAS_HEADER, CdrExtractor
from .config import ConfigError, MonitorConfig, load_config
from .errors import FalmError
from .estimator import INDICATOR_NAMES
from .pipeline import FieldArrays, MonitorPipeline, process_arrays

CHUNK = 1 << 16  # messages per vectorised chunk
CSV_COLUMNS = ("t", *INDICATOR_NAMES)
OUTPUT_TOPICS = {  # the node's output topics and types
    "alpha": "std_msgs/msg/Float64",
    "beta": "std_msgs/msg/Float64",
    "j_risk": "std_msgs/msg/Float64",
    "p_bound": "std_msgs/msg/Float64",
    "log_norm": "std_msgs/msg/Float64",
    "alarm": "std_msgs/msg/Bool",
    "indicators": "std_msgs/msg/Float64MultiArray",
}


class ReplayError(FalmError):
    """The bag or the requested topics cannot be replayed (message says why)."""


# -- opening bags --------------------------------------------------------------------
def open_bag(path: Path):
    """Open a rosbag2 folder (or a single .db3/.mcap file) with ``rosbags``' AnyReader.

    Raises:
        ReplayError: missing path, not a bag, unreadable or unsupported storage.
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise ReplayError(f"{path}: no such file or directory")
    if path.is_dir() and not (path / "metadata.yaml").exists():
        raise ReplayError(f"{path}: not a ROS 2 bag (no metadata.yaml)")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError, UnicodeDecodeError) as err:
        raise ReplayError(f"{path}: cannot open bag: {_one_line(err)}") from None
    except Exception as err:  # sqlite3/mcap/yaml errors surface as many types
        raise ReplayError(f"{path}: cannot open bag ({type(err).__name__}): "
                          f"{_one_line(err)}") from None
    return reader


def _one_line(err: BaseException) -> str:
    text = str(err) or type(err).__name__
    return " ".join(text.split())[:300]


def _topics_listing(reader) -> str:
    items = sorted({(c.topic, c.msgtype) for c in reader.connections})
    return ", ".join(f"{t} [{m}]" for t, m in items) or "none"


def resolve_topic(reader, name: str, msgtype: str, role: str) -> list:
    """Return the bag connections of a configured topic (relative names: any namespace).

    Raises:
        ReplayError: topic absent (listing the bag's topics with types), of another
            type than configured, or not CDR-serialised.
    """
    conns = [c for c in reader.connections if c.topic == name]
    if not conns and not name.startswith("/"):
        conns = [c for c in reader.connections if c.topic == "/" + name]
        if not conns:
            conns = [c for c in reader.connections if c.topic.endswith("/" + name)]
            if len({c.topic for c in conns}) > 1:
                raise ReplayError(
                    f"{role} topic '{name}' matches several topics: "
                    f"{', '.join(sorted({c.topic for c in conns}))}; give the full name"
                )
    if not conns:
        raise ReplayError(f"{role} topic '{name}' is not in the bag; topics: "
                          f"{_topics_listing(reader)}")
    types = {c.msgtype for c in conns}
    if types != {msgtype}:
        raise ReplayError(
            f"{role} topic '{conns[0].topic}' has type {', '.join(sorted(types))}, but the "
            f"configuration expects {msgtype} (set {role}_type)"
        )
    for c in conns:
        fmt = getattr(c.ext, "serialization_format", "cdr")
        if fmt != "cdr":
            raise ReplayError(f"{role} topic '{c.topic}' has serialization format '{fmt}'; "
                              "only cdr is supported")
    return conns


# -- outputs -------------------------------------------------------------------------------
def _csv_text(block: np.ndarray) -> str:
    fmt = ",".join(["%.17g"] + ["%.12g"] * (block.shape[1] - 3) + ["%d", "%d"])
    return "".join(fmt % r + "\n" for r in map(tuple, block.tolist()))


def _csv_worker(path: str, queue) -> None:  # runs in a child process
    with open(path, "a", encoding="ascii", newline="") as fh:
        while True:
            block = queue.get()
            if block is None:
                break
            fh.write(_csv_text(block))


class CsvSink:
    """Writes ``indicators.csv``; big replays format rows in a second process.

    Formatting a row costs about as much as reading a message, so on long bags
    another core does it while this one reads the bag; the bytes are the same.
    """

    def __init__(self, path: Path, parallel: bool) -> None:
        self.path = path
        path.write_text(",".join(CSV_COLUMNS) + "\n", encoding="ascii")
        self._proc = None
        self._fh = None
        if parallel:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            self._queue = ctx.Queue(maxsize=4)
            self._proc = ctx.Process(target=_csv_worker, args=(str(path), self._queue),
                                     daemon=True)
            self._proc.start()
        else:
            self._fh = open(path, "a", encoding="ascii", newline="")  # noqa: SIM115

    def write(self, block: np.ndarray) -> None:
        if not len(block):
            return
        if self._proc is not None:
            self._queue.put(block)
        else:
            self._fh.write(_csv_text(block))

    def close(self) -> None:
        if self._proc is not None:
            self._queue.put(None)
            self._proc.join()
            if self._proc.exitcode != 0:
                raise ReplayError(f"writing {self.path} failed (exit {self._proc.exitcode})")
            self._proc = None
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _float64_cdr(v: float) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", v)


def _bool_cdr(v: bool) -> bytes:
    return b"\x00\x01\x00\x00" + (b"\x01" if v else b"\x00") + b"\x00\x00\x00"


class OutputBag:
    """An mcap bag of the node's output topics (Foxglove, PlotJuggler, ros2 bag play)."""

    def __init__(self, path: Path, namespace: str = "/falm") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_JAZZY)
        if path.exists():
            import shutil

            shutil.rmtree(path)
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.conns = {name: self.writer.add_connection(f"{namespace}/{name}", typ,
                                                       typestore=self.ts)
                      for name, typ in OUTPUT_TOPICS.items()}
        M = self.ts.types["std_msgs/msg/Float64MultiArray"]
        L = self.ts.types["std_msgs/msg/MultiArrayLayout"]
        D = self.ts.types["std_msgs/msg/MultiArrayDimension"]
        self._array = (M, L, D)

    def write(self, stamps_ns: np.ndarray, res: dict[str, np.ndarray]) -> None:
        M, L, D = self._array
        names = list(INDICATOR_NAMES)
        layout = L(dim=[D(label=n, size=1, stride=1) for n in names], data_offset=0)
        cols = {n: res[n] for n in names}
        for i, ts in enumerate(stamps_ns.tolist()):
            for name in ("alpha", "beta", "j_risk", "p_bound", "log_norm"):
                self.writer.write(self.conns[name], ts, _float64_cdr(float(cols[name][i])))
            self.writer.write(self.conns["alarm"], ts, _bool_cdr(bool(cols["alarm"][i])))
            data = np.array([float(cols[n][i]) for n in names])
            raw = self.ts.serialize_cdr(M(layout=layout, data=data), M.__msgtype__)
            self.writer.write(self.conns["indicators"], ts, bytes(raw))

    def close(self) -> None:
        self.writer.close()


# -- summary ---------------------------------------------------------------------------
@dataclass
class _Stats:
    n: int = 0
    n_valid: int = 0
    alpha_max: float = -math.inf
    alpha_sum: float = 0.0
    beta_max: float = -math.inf
    beta_sum: float = 0.0
    j_risk_min: float = math.inf
    p_bound_max: float = -math.inf
    freq: float = 0.0
    cum: float = 0.0
    t_first: float | None = None
    t_last: float | None = None
    intervals: list = field(default_factory=list)
    open_interval: list | None = None

    def add(self, res: dict[str, np.ndarray], events) -> None:
        t = res["t"]
        if not len(t):
            return
        self.n += len(t)
        v = res["valid"]
        if self.t_first is None:
            self.t_first = float(t[0])
        self.t_last = float(t[-1])
        if v.any():
            a, b, j, pb = res["alpha"][v], res["beta"][v], res["j_risk"][v], res["p_bound"][v]
            self.n_valid += int(v.sum())
            self.alpha_max = max(self.alpha_max, float(a.max()))
            self.alpha_sum += float(a.sum())
            self.beta_max = max(self.beta_max, float(b.max()))
            self.beta_sum += float(b.sum())
            self.j_risk_min = min(self.j_risk_min, float(j.min()))
            self.p_bound_max = max(self.p_bound_max, float(pb.max()))
        self.freq = float(res["instability_frequency"][-1])
        self.cum = float(res["cumulative_instability"][-1])
        for ev in events:
            if ev.kind == "raised":
                self.open_interval = [ev.t, None, ev.cause]
            elif self.open_interval is not None:
                self.open_interval[1] = ev.t
                self.intervals.append(self.open_interval)
                self.open_interval = None


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _summary(bag: Path, pipe: MonitorPipeline, stats: _Stats, topics: dict) -> dict:
    intervals = list(stats.intervals)
    if stats.open_interval is not None:  # still raised at the end of the bag
        intervals.append([stats.open_interval[0], stats.t_last, stats.open_interval[2]])
    est = pipe.estimator.counters.as_dict()
    pc = pipe.counters.as_dict()
    rejected = {k: pc[k] for k in ("no_reference", "stale_reference", "bad_state")}
    rejected.update({k: est[k] for k in ("nonfinite_t", "nonfinite_dx", "bad_length",
                                         "duplicate_t")})
    events = {k: pc[k] for k in ("bad_reference", "reference_duplicate", "reference_backwards")}
    events.update({k: est[k] for k in ("time_backwards", "gap", "floored", "nonfinite_speed",
                                       "nonfinite_indicator")})
    dur = (stats.t_last - stats.t_first) if stats.t_first is not None else 0.0
    return {
        "bag": str(bag),
        "alpha_max": _num(stats.alpha_max),
        "alpha_mean": stats.alpha_sum / stats.n_valid if stats.n_valid else None,
        "beta_max": _num(stats.beta_max),
        "beta_mean": stats.beta_sum / stats.n_valid if stats.n_valid else None,
        "j_risk_min": _num(stats.j_risk_min),
        "p_bound_max": _num(stats.p_bound_max),
        "instability_frequency": stats.freq,
        "cumulative_instability": stats.cum,
        "alarm": bool(intervals),
        "alarm_intervals": intervals,
        "n_state": pc["n_state"],
        "n_reference": pc["n_reference"],
        "n_samples": stats.n,
        "n_valid": stats.n_valid,
        "n_rejected": rejected,
        "n_events": events,
        "duration_s": dur,
        "t_start": stats.t_first,
        "t_end": stats.t_last,
        "topics": topics,
        "config": pipe.config.to_flat(),
    }


# -- the replay itself --------------------------------------------------------------------
@dataclass
class _RoleBuf:
    raws: list = field(default_factory=list)
    seq: list = field(default_factory=list)
    recv: list = field(default_factory=list)


def _arrays(ext: CdrExtractor, buf: _RoleBuf, use_header: bool, has_header: bool
            ) -> FieldArrays:
    d = ext.extract(buf.raws)
    recv = np.asarray(buf.recv, dtype=np.int64)
    t = d["t"] if (use_header and has_header) else recv * 1e-9
    return FieldArrays(np.asarray(buf.seq, dtype=np.int64), t, d["ok"], d.get("pos"),
                       d.get("vel"), d.get("quat"), d.get("rate"), d.get("arr"))


def replay_bag(bag: Path, config: MonitorConfig, out: Path, *, write_bag: bool = False,
               progress: bool = False) -> dict:
    """Replay one bag into ``out``; return its summary (also written as summary.json).

    Raises:
        ReplayError: the bag, its topics or its contents cannot be used.
    """
    pipe = MonitorPipeline(config)
    reader = open_bag(bag)
    try:
        st_conns = resolve_topic(reader, config.state_topic, config.state_type, "state")
        rf_conns = resolve_topic(reader, config.reference_topic, config.reference_type,
                                 "reference")
        st_ids = {id(c) for c in st_conns}
        claimed = sum(c.msgcount for c in st_conns + rf_conns)
        topics = {"state": st_conns[0].topic, "reference": rf_conns[0].topic,
                  "state_type": config.state_type, "reference_type": config.reference_type}
        out.mkdir(parents=True, exist_ok=True)
        sink = CsvSink(out / "indicators.csv", parallel=claimed > 400_000)
        obag = OutputBag(out / "falm_mcap") if write_bag else None
        st_ext = CdrExtractor(config.state_type, pipe.perturbation.indices)
        rf_ext = CdrExtractor(config.reference_type, pipe.perturbation.indices)
        use_header = config.time_source == "header"
        stats = _Stats()
        bar = None
        if progress:
            from tqdm import tqdm  # progress bars: the well-kept standard for this

            bar = tqdm(total=claimed, unit="msg", unit_scale=True, desc=bag.name,
                       file=sys.stderr, leave=False)
        read = 0
        try:
            it = reader.messages(connections=st_conns + rf_conns)
            single = st_conns[0] if len(st_conns) == 1 else None
            while True:
                # the per-message loop is the replay's floor: keep it to appends
                sb, rb = _RoleBuf(), _RoleBuf()
                roles = bytearray()
                s_raw, s_recv = sb.raws.append, sb.recv.append
                r_raw, r_recv = rb.raws.append, rb.recv.append
                role = roles.append
                for conn, ts, raw in islice(it, CHUNK):
                    if conn is single or (single is None and id(conn) in st_ids):
                        s_raw(raw)
                        s_recv(ts)
                        role(1)
                    else:
                        r_raw(raw)
                        r_recv(ts)
                        role(0)
                n = len(roles)
                if n == 0:
                    break
                flags = np.frombuffer(bytes(roles), dtype=np.uint8)
                sb.seq = np.flatnonzero(flags) + read
                rb.seq = np.flatnonzero(flags == 0) + read
                read += n
                sa = _arrays(st_ext, sb, use_header, HAS_HEADER[config.state_type])
                ra = _arrays(rf_ext, rb, use_header, HAS_HEADER[config.reference_type])
                res, src = process_arrays(pipe, sa, ra)
                if res is not None:
                    acc = res["accepted"]
                    rows = {k: v[acc] for k, v in res.items()}
                    stats.add(rows, res.events)
                    block = np.column_stack(
                        [rows[c].astype(float) for c in CSV_COLUMNS])
                    sink.write(block)
                    if obag is not None:
                        obag.write(np.asarray(sb.recv, dtype=np.int64)[src[acc]], rows)
                if bar is not None:
                    bar.update(n)
                if n < CHUNK:
                    break
        except ReplayError:
            raise
        except Exception as err:  # storage errors mid-bag: truncated or corrupted files
            raise ReplayError(f"{bag}: reading failed after {read} messages "
                              f"({type(err).__name__}): {_one_line(err)}") from None
        finally:
            if bar is not None:
                bar.close()
            sink.close()
            if obag is not None:
                obag.close()
    finally:
        reader.close()
    if read == 0 and claimed > 0:
        raise ReplayError(f"{bag}: metadata claims {claimed} messages on the state and "
                          "reference topics, but none could be read (truncated or corrupted?)")
    summary = _summary(bag, pipe, stats, topics)
    summary["n_read"] = read
    summary["n_claimed"] = claimed
    if pipe.warnings:
        summary["warnings"] = list(pipe.warnings)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n",
                                      encoding="utf-8")
    return summary


# -- reports on the terminal ---------------------------------------------------------------
def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def format_summary(s: dict) -> str:
    """Return a terminal table of one bag's summary."""
    keys = ["alpha_max", "alpha_mean", "beta_max", "j_risk_min", "p_bound_max",
            "instability_frequency", "cumulative_instability", "alarm", "n_state",
            "n_reference", "n_samples", "duration_s"]
    lines = [f"{s['bag']}  ({s['topics']['state']} vs {s['topics']['reference']})"]
    lines += [f"  {k:<24} {_fmt(s[k])}" for k in keys]
    for a, b, cause in s["alarm_intervals"]:
        lines.append(f"  alarm {a:.3f} s .. {b:.3f} s  ({cause})")
    rej = {k: v for k, v in s["n_rejected"].items() if v}
    if rej:
        lines.append("  rejected: " + ", ".join(f"{k}={v}" for k, v in rej.items()))
    if s["n_read"] < s["n_claimed"]:
        lines.append(f"  warning: read {s['n_read']} of the {s['n_claimed']} messages the "
                     "metadata claims")
    return "\n".join(lines)


def rank_runs(summaries: Sequence[dict], horizon: float) -> str:
    """Rank replayed runs by transient risk, the sign rule of theory.md s.3 applied.

    Alarmed runs last; then by the Chernoff bound of (mean alpha, mean beta) over
    ``horizon`` with alpha > 0 ranked below every contracting run
    (:func:`falm_monitor.measure.rank_designs`), so a large J_risk with growing alpha
    never reads as safe.
    """
    from .measure import rank_designs

    named = {}
    for s in summaries:
        a = s["alpha_mean"] if s["alpha_mean"] is not None else 0.0
        b = s["beta_mean"] if s["beta_mean"] is not None else 0.0
        named[s["bag"]] = (a, max(b, 1e-300))
    rows = rank_designs(named, horizon)
    by = {s["bag"]: s for s in summaries}
    rows.sort(key=lambda r: by[r.name]["alarm"])  # stable: alarmed runs last
    head = (f"{'rank':>4}  {'bag':<28} {'alarm':>5} {'alpha_mean':>11} {'beta_mean':>10} "
            f"{'J_risk':>9} {'p_bound':>8} {'alpha_max':>10} {'cum_inst':>9}")
    lines = ["runs ranked by transient risk (lowest first)", head, "-" * len(head)]
    for i, r in enumerate(rows, 1):
        s = by[r.name]
        lines.append(f"{i:>4}  {Path(r.name).name[:28]:<28} {_fmt(s['alarm']):>5} "
                     f"{r.alpha:>11.4g} {r.beta:>10.4g} {r.j_risk:>9.3g} {r.p_bound:>8.3g} "
                     f"{_fmt(s['alpha_max']):>10} {s['cumulative_instability']:>9.4g}")
    return "\n".join(lines)


def write_junit(path: Path, results: Sequence[tuple[str, dict | None, str | None]]) -> None:
    """JUnit XML: one test case per bag, failed when alarmed, error when unreadable."""
    fails = sum(1 for _, s, e in results if e is None and s and s["alarm"])
    errors = sum(1 for _, _, e in results if e is not None)
    parts = [f'<?xml version="1.0" encoding="UTF-8"?>\n<testsuite name="falm replay" '
             f'tests="{len(results)}" failures="{fails}" errors="{errors}">']
    for bag, s, err in results:
        name = escape(str(bag), {'"': "&quot;"})
        dur = s["duration_s"] if s else 0.0
        parts.append(f'  <testcase classname="falm.replay" name="{name}" time="{dur:.3f}">')
        if err is not None:
            parts.append(f'    <error message="{escape(err, {chr(34): "&quot;"})}"/>')
        elif s["alarm"]:
            msg = "; ".join(f"{a:.3f}-{b:.3f} s {c}" for a, b, c in s["alarm_intervals"])
            parts.append(f'    <failure message="transient-instability alarm: '
                         f'{escape(msg, {chr(34): "&quot;"})}"/>')
        parts.append("  </testcase>")
    parts.append("</testsuite>\n")
    path.write_text("\n".join(parts), encoding="utf-8")


# -- command line -------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bags", nargs="+", metavar="BAG", type=Path,
                   help="rosbag2 folders (sqlite3 or mcap) or single .db3/.mcap files")
    p.add_argument("--config", type=Path, help="ROS 2 parameter file (config/monitor.yaml)")
    p.add_argument("--state-topic", help="state topic (overrides the config)")
    p.add_argument("--reference-topic", help="reference topic (overrides the config)")
    p.add_argument("--time-base", choices=("header", "receive"),
                   help="sample time: header stamps (default, what the node sees) or bag "
                        "receive time")
    p.add_argument("--out", type=Path, default=Path("falm-replay"),
                   help="output folder (default ./falm-replay); one sub-folder per bag "
                        "when several")
    p.add_argument("--write-bag", action="store_true",
                   help="also write the monitor's output topics as an mcap bag")
    p.add_argument("--fail-on-alarm", action="store_true",
                   help="exit 1 when any bag raised the alarm (CI gating)")
    p.add_argument("--junit", type=Path, metavar="FILE",
                   help="write JUnit XML, one test case per bag")
    p.add_argument("--quiet", action="store_true", help="no tables, no progress bar")


def _out_dirs(bags: Sequence[Path], out: Path) -> list[Path]:
    if len(bags) == 1:
        return [out]
    seen: dict[str, int] = {}
    dirs = []
    for b in bags:
        name = b.name or "bag"
        k = seen.get(name, 0)
        seen[name] = k + 1
        dirs.append(out / (name if k == 0 else f"{name}-{k}"))
    return dirs


def run(args: argparse.Namespace) -> int:
    overrides = {"state_topic": args.state_topic, "reference_topic": args.reference_topic,
                 "time_source": args.time_base}
    config = load_config(args.config, overrides)
    progress = not args.quiet and sys.stderr.isatty()
    results: list[tuple[str, dict | None, str | None]] = []
    summaries = []
    bad = False
    for bag, out in zip(args.bags, _out_dirs(args.bags, args.out)):
        try:
            s = replay_bag(bag, config, out, write_bag=args.write_bag, progress=progress)
        except (ReplayError, ConfigError) as err:
            print(f"falm: error: {err}", file=sys.stderr)
            results.append((str(bag), None, str(err)))
            bad = True
            continue
        results.append((str(bag), s, None))
        summaries.append(s)
        if not args.quiet:
            print(format_summary(s))
            print(f"  outputs: {out}/")
    if args.junit:
        write_junit(args.junit, results)
    if not args.quiet and len(summaries) > 1:
        print(rank_runs(summaries, config.estimator.horizon_s))
    if bad:
        return 2
    if args.fail_on_alarm and any(s["alarm"] for s in summaries):
        return 1
    return 0
