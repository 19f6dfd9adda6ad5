"""Exceptions and exit codes of falm_monitor: each error carries a one-line message.

The command line prints ``falm: error: <message>`` and exits with the error's
:class:`ExitCode`; never a traceback for an expected failure.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from enum import IntEnum


class ExitCode(IntEnum):
    """Exit codes of the ``falm`` command (README and ``--help`` list them)."""

    OK = 0  # done, every result complete
    ALARM = 1  # an alarm was raised and --fail-on-alarm was given
    ERROR = 2  # bad usage, bad input, nothing computed, or an I/O failure
    INCOMPLETE = 3  # a log was damaged part-way: results cover its readable prefix


def escaped(text: str) -> str:
    r"""Return text with its control characters written out (``\\x1b``, ``\\n``).

    Names come from logs (topics, frame ids, types): an ESC, an OSC sequence, a
    carriage return or a newline in one must reach a terminal as text, never as a
    command to it, and a message stays one line.
    """
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() or c == " " else
                   c.encode("unicode_escape").decode("ascii") for c in text)


@contextmanager
def warnings_as_notes(what: str) -> Iterator[None]:
    """Say a library's warnings while drawing ``what`` as one escaped note each.

    matplotlib warns with its own source path and line (``.../axes/_base.py:123:
    UserWarning: ...``) on stderr; a command's user gets ``falm: note: <what>: <the
    message>``, once per distinct message, and nothing is lost. Also a decorator.
    """
    import sys
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    for text in dict.fromkeys(" ".join(str(w.message).split()) for w in caught):
        print(f"falm: note: {what}: {escaped(text)[:160]}", file=sys.stderr)


def short(name: str, limit: int = 40) -> str:
    """Return a name (a topic, a frame) cut in the middle to ``limit`` characters.

    A message echoing what it was given must stay one short line; both ends of a
    name are what tells it apart.
    """
    if len(name) <= limit:
        return name
    head = (limit - 3) // 2
    return name[:head] + "..." + name[len(name) - (limit - 3 - head):]


class FalmError(Exception):
    """Base of the project's expected errors (bad input, bad usage).

    ``details``: what was counted before the failure (a replay's message and
    rejection counts), kept in the failed run's summary.json.
    """

    exit_code = ExitCode.ERROR

    def __init__(self, message: str = "", details: dict | None = None) -> None:
        super().__init__(message)
        self.details = details or {}


class InputError(FalmError):
    """A log, a topic or a file cannot be used as given (the message says why)."""


class OutputError(FalmError):
    """Results cannot be written (the message names the path and the OS error)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, taken as Ctrl-C is.

    The run's --out is marked failed, its temporaries removed, its workers ended;
    the exit status is the signal's (128 + its number).
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


#: the termination signals received by this process, in order
_RECEIVED: list[int] = []


def terminate(signum: int, _frame) -> None:
    """Signal handler of SIGTERM and SIGHUP: note the signal, then raise :class:`Terminated`.

    The note outlives the exception: raised while the interpreter runs a finaliser
    or a ``__del__`` (a pool's process being cleaned up), an exception is printed
    and dropped, and the run would go on; :func:`check_terminated` then stops it
    before it commits a result.
    """
    _RECEIVED.append(signum)
    raise Terminated(signum)


def check_terminated() -> None:
    """Raise :class:`Terminated` if a termination signal was received (even one dropped)."""
    if _RECEIVED:
        raise Terminated(_RECEIVED[0])

