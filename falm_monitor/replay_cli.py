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
from .io.results.outputs import RunOutput, out_names
from .io.results.summary import result_status, worst_status, write_junit, write_set_summary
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


def _folder_names(logs: Sequence[Path]) -> list[str]:
    """One sub-folder name per log, distinct (:func:`~.outputs.out_names`)."""
    return out_names([Path(b) for b in logs])


def run(args: argparse.Namespace) -> int:
    config, explicit = config_of(args)
    if args.list:
        for log in args.logs:
            with open_source(log) as src:
                print(list_topics(src))
        return ExitCode.OK
    progress = not args.quiet and sys.stderr.isatty()
    if len(args.logs) == 1:
        results = [_replay_one(args.logs[0], config, args.out, explicit, args, progress,
                               args.overwrite)]
    else:
        results = _replay_many(args, config, explicit, progress)
    summaries = [s for _, s, _ in results if s is not None]
    if args.junit:
        write_junit(args.junit, results)
    if not args.quiet and len(summaries) > 1:
        print(rank_runs(summaries, config.estimator.horizon_s))
    code = _exit_code(results)
    if code != ExitCode.OK:
        return code
    if args.fail_on_alarm and any(s.alarm for s in summaries):
        return ExitCode.ALARM
    return ExitCode.OK


#: what the replay of one log gives: the log, its result (None: it failed), the error
Outcome = tuple[str, RunResult | None, str | None]


def _replay_one(log: Path, config, out: Path, explicit, args, progress: bool,
                overwrite: bool, shown: Path | None = None) -> Outcome:
    """Replay ``log`` into ``out`` (``shown``: the folder the user will find it in)."""
    try:
        s = replay_log(log, config, out, explicit=explicit, write_bag=args.write_bag,
                       progress=progress, overwrite=overwrite)
    except FalmError as err:
        print(f"falm: error: {escaped(str(err))}", file=sys.stderr)
        return str(log), None, str(err)
    if not s.complete:
        print(escaped(f"falm: warning: {log}: incomplete: {s.incomplete_reason}"),
              file=sys.stderr)
    if not args.quiet:
        print(format_summary(s))
        print(f"  outputs: {shown or out}/")
    return str(log), s, None


def _replay_many(args, config, explicit, progress: bool) -> list[Outcome]:
    """Several logs: one run folder holding a sub-folder per log, committed as one set.

    Until it commits, ``--out`` holds only a marker saying the run failed (or is still
    running): whatever it held before, a single log's results, another set's or a
    fleet's, never survives looking current. The top summary.json lists each log's
    status; a log that failed has its folder's failed marker, the others their results.
    """
    results: list[Outcome] = []
    names = _folder_names(args.logs)
    with RunOutput(args.out, args.overwrite) as run:
        for log, name in zip(args.logs, names):
            results.append(_replay_one(log, config, run.path / name, explicit, args,
                                       progress, True, shown=args.out / name))
        write_set_summary(run.path / "summary.json", "replay", [
            (log, name, s, err) for (log, s, err), name in zip(results, names)])
        run.commit()
    return results


#: the exit code of each status a set of logs can end in (summary.worst_status)
_EXIT_OF = {"failed": ExitCode.ERROR, "incomplete": ExitCode.INCOMPLETE, "ok": ExitCode.OK}


def _exit_code(results: list[Outcome]) -> ExitCode:
    return _EXIT_OF[worst_status([result_status(s) for _, s, _ in results])]


__all__ = ["EXIT_CODES", "add_arguments", "run"]
