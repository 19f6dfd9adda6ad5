"""The ``falm`` command: one entry point, one subcommand per job.

Exit codes: 0 success, 1 an alarm was raised and the user asked to gate on it,
2 bad usage or bad input (one line on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from . import __version__
from .errors import FalmError

EXIT_OK = 0
EXIT_ALARM = 1
EXIT_USAGE = 2

_SUBCOMMANDS: list[tuple[str, str, str]] = [
    # (name, module, help); each module has add_arguments(parser) and run(args) -> int
    ("replay", "falm_monitor.replay", "replay recorded ROS 2 bags through the monitor"),
    ("validate-mc", "falm_monitor.validation", "reproduce the paper's Monte Carlo table"),
    ("report", "falm_monitor.report", "telemetry figures and an HTML page of replay outputs"),
    ("demo", "falm_monitor.demo", "run the whole pipeline on the embedded default"),
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse exits 2 already; keep one line
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    import importlib

    parser = _Parser(
        prog="falm",
        description="Finite-amplitude logarithmic-measure transient-stability monitor.",
    )
    parser.add_argument("--version", action="version", version=f"falm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module, help_text in _SUBCOMMANDS:
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or "").split("\n")[0])
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    run: Callable[[argparse.Namespace], int] | None = getattr(args, "_run", None)
    if run is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(run(args))
    except FalmError as err:
        print(f"falm: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("falm: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `falm ... | head`
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
