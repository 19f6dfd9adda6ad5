"""``falm replay``: the command line of :mod:`falm_monitor.replay`.

Its options (the shared ones: :mod:`falm_monitor.options`), one run folder per log,
what the terminal shows (:mod:`falm_monitor.io.results.terminal`), JUnit, exit codes.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .core.result import RunResult
from .errors import ExitCode, FalmError, escaped
from .io.logs.reading import list_topics, open_source
from .io.results.outputs import out_names
from .io.results.summary import write_junit
from .io.results.terminal import format_summary, rank_runs
from .options import HelpFormatter, add_config_arguments, add_output_arguments, config_of
from .replay import replay_log

EXIT_CODES = ("exit codes: 0 every log replayed, results complete; 1 an alarm was raised and "
              "--fail-on-alarm was given; 2 bad usage, bad input, nothing computed, or an I/O "
              "error (one line on stderr); 3 a log was damaged part-way: its readable prefix "
              "was replayed and marked incomplete")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = HelpFormatter
    p.epilog = EXIT_CODES
    p.add_argument("logs", nargs="+", metavar="LOG", type=Path,
                   help="rosbag2 folders (sqlite3 or mcap), folders of .mcap files, single "
                        ".db3/.mcap files, ROS 1 .bag files, PX4 .ulg files")
    p.add_argument("--list", action="store_true",
                   help="print each log's topics (type, count, rate, stamps, frames, which can "
                        "be used) and exit")
    add_config_arguments(p)
    p.add_argument("--out", type=Path, default=Path("falm-replay"),
                   help="output folder; one sub-folder per log when several")
    add_output_arguments(p)


def _out_dirs(logs: Sequence[Path], out: Path) -> list[Path]:
    """One folder per log, distinct, always inside ``out`` (:func:`~.outputs.out_names`)."""
    if len(logs) == 1:
        return [out]
    return [out / name for name in out_names([Path(b) for b in logs])]


def run(args: argparse.Namespace) -> int:
    config, explicit = config_of(args)
    if args.list:
        for log in args.logs:
            with open_source(log) as src:
                print(list_topics(src))
        return ExitCode.OK
    progress = not args.quiet and sys.stderr.isatty()
    if len(args.logs) > 1 and args.out.is_dir() and any(args.out.iterdir()) \
            and not args.overwrite:
        raise FalmError(f"output folder {args.out} is not empty: give --overwrite to replace "
                        "its results, or another --out")
    results: list[tuple[str, RunResult | None, str | None]] = []
    summaries: list[RunResult] = []
    code = ExitCode.OK
    for log, out in zip(args.logs, _out_dirs(args.logs, args.out)):
        try:
            s = replay_log(log, config, out, explicit=explicit, write_bag=args.write_bag,
                           progress=progress, overwrite=args.overwrite or len(args.logs) > 1)
        except FalmError as err:
            print(f"falm: error: {escaped(str(err))}", file=sys.stderr)
            results.append((str(log), None, str(err)))
            code = ExitCode.ERROR
            continue
        results.append((str(log), s, None))
        summaries.append(s)
        if not s.complete:
            print(escaped(f"falm: warning: {log}: incomplete: {s.incomplete_reason}"),
                  file=sys.stderr)
            code = max(code, ExitCode.INCOMPLETE) if code != ExitCode.ERROR else code
        if not args.quiet:
            print(format_summary(s))
            print(f"  outputs: {out}/")
    if args.junit:
        write_junit(args.junit, results)
    if not args.quiet and len(summaries) > 1:
        print(rank_runs(summaries, config.estimator.horizon_s))
    if code != ExitCode.OK:
        return code
    if args.fail_on_alarm and any(s.alarm for s in summaries):
        return ExitCode.ALARM
    return ExitCode.OK


__all__ = ["EXIT_CODES", "add_arguments", "run"]
