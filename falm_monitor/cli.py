"""The ``falm`` command: one entry point, one subcommand per job.

Exit codes (:class:`~falm_monitor.errors.ExitCode`): 0 success, 1 an alarm was
raised and the user asked to gate on it, 2 bad usage, bad input, nothing
computed or an I/O error (one line on stderr, no traceback), 3 a log was
damaged part-way and only its readable prefix was replayed.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from . import __version__
from .errors import ExitCode, FalmError, Terminated, escaped, terminate

_SUBCOMMANDS: list[tuple[str, str, str]] = [
    # (name, module, help); each module has add_arguments(parser) and run(args) -> int
    ("replay", "falm_monitor.replay_cli",
     "replay recorded logs (ROS 2 and ROS 1 bags, PX4 ULog) through the monitor"),
    ("validate-mc", "falm_monitor.validation", "reproduce the paper's Monte Carlo table"),
    ("report", "falm_monitor.report", "telemetry figures and an HTML page of replay outputs"),
    ("demo", "falm_monitor.demo", "run the whole pipeline on the embedded default"),
    ("fleet", "falm_monitor.fleet.cli",
     "replay many logs in parallel (local processes or a Dask cluster), one fleet report"),
    ("campaign", "falm_monitor.campaign.cli",
     "detection campaign: many seeded faulty descents, FALM against baselines"),
    ("calibrate", "falm_monitor.calibrate",
     "measure the monitor's settings (weights, floors, window, warning_sigma) on nominal logs"),
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse exits 2 already; keep one line
        self.print_usage(sys.stderr)
        self.exit(ExitCode.ERROR, f"{self.prog}: error: {message}\n")


def _chosen(argv: Sequence[str]) -> str | None:
    """Return the subcommand ``argv`` names (its first word that is not an option)."""
    names = {name for name, _, _ in _SUBCOMMANDS}
    for word in argv:
        if not word.startswith("-"):
            return word if word in names else None
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """Return the ``falm`` parser; with ``argv``, only the subcommand it names gets options.

    A subcommand's module is imported only when it runs (or ``argv`` is None: all of
    them, for the tests and the documentation): ``falm replay`` must not pay for the
    campaign's scipy.stats or the fleet's Dask at every start.
    """
    import importlib

    parser = _Parser(
        prog="falm",
        description="Finite-amplitude logarithmic-measure transient-stability monitor.",
    )
    parser.add_argument("--version", action="version", version=f"falm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    chosen = None if argv is None else _chosen(argv)
    for name, module, help_text in _SUBCOMMANDS:
        if argv is not None and name != chosen:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        mod = importlib.import_module(module)
        # the module's first docstring line, without its reST markup
        desc = (mod.__doc__ or "").split("\n")[0].replace("``", "")
        p = sub.add_parser(name, help=help_text, description=desc)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    import signal
    import threading

    argv = list(sys.argv[1:] if argv is None else argv)
    # the handlers first: a SIGTERM while the subcommand's modules load (numpy, scipy:
    # the first second) ends the command as one later does, with its line and 128 + N
    before = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            before[sig] = signal.signal(sig, terminate)
    try:
        try:  # Ctrl-C while the modules load: no traceback
            parser = build_parser(argv)
            args = parser.parse_args(argv)
        except Terminated as sig:  # (a KeyboardInterrupt: before it)
            print(f"falm: terminated by {signal.Signals(sig.signum).name}", file=sys.stderr)
            return 128 + sig.signum
        except KeyboardInterrupt:
            print("falm: interrupted", file=sys.stderr)
            return 130
        run: Callable[[argparse.Namespace], int] | None = getattr(args, "_run", None)
        if run is None:
            parser.print_help(sys.stderr)
            return ExitCode.ERROR
        return _run(run, args)
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def _run(run: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a subcommand: each expected failure one line and its exit code."""
    import signal

    try:
        return int(run(args))
    except FalmError as err:  # control characters from a log's names written out
        print(f"falm: error: {escaped(str(err))}", file=sys.stderr)
        return int(err.exit_code)
    except BrokenPipeError:  # `falm ... | head`: the reader has what it wanted
        import io
        import os

        # what is left in stdout's buffer must not fail again at exit
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, io.UnsupportedOperation, AttributeError):  # not a real file
            pass
        return ExitCode.OK
    except RuntimeError as err:  # a pool's worker killed (out of memory, kill -9)
        from concurrent.futures.process import BrokenProcessPool

        if not isinstance(err, BrokenProcessPool):
            raise
        print("falm: error: a worker process was lost (killed, or out of memory): the run "
              "failed; rerun with fewer --jobs (or a smaller --batch)", file=sys.stderr)
        return ExitCode.ERROR
    except OSError as err:  # an I/O failure the command did not name itself
        from .io.results.outputs import os_problem

        name = f"{err.filename}: " if err.filename else ""
        print(escaped(f"falm: error: {name}{os_problem(err)}"), file=sys.stderr)
        return ExitCode.ERROR
    except Terminated as sig:
        print(f"falm: terminated by {signal.Signals(sig.signum).name}", file=sys.stderr)
        return 128 + sig.signum
    except KeyboardInterrupt:
        print("falm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
