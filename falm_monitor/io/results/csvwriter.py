"""Formatting indicator rows as CSV, in the replay's process or in a writer process.

On long logs formatting the rows costs about as much as reading the messages, so
:class:`~falm_monitor.io.results.outputs.CsvSink` hands blocks to a second process that
runs :func:`main`. The two talk over the child's standard input and nothing else:
a frame is a header of two little-endian int64 (rows, columns) and the rows as
float64; a header with rows = -1 ends the file. The replay is the only writer of
that pipe, so when it dies, by any signal, the child reads end of file and stops
(and it was started by :func:`~falm_monitor.io.procs.spawn_child`, so the kernel
kills it too). No queue, lock or semaphore is shared, so multiprocessing's
resource tracker is never started. A write error is one line on the child's
standard error and exit status 1, which the replay reports.

This module imports only numpy: the child starts fast.
"""

from __future__ import annotations

import errno
import struct
import sys

import numpy as np

#: a frame's header: rows, columns (rows = END: the end of the file)
HEADER = struct.Struct("<qq")
END = -1


def os_problem(err: OSError) -> str:
    """Return an OS error in words a user acts on (a full disk says so)."""
    if err.errno == errno.ENOSPC:
        return "disk full (ENOSPC)"
    if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "permission denied (read-only?)"
    return err.strerror or type(err).__name__


def rows_text(block: np.ndarray, formats: tuple[str, ...] | list[str]) -> str:
    """CSV rows of ``block``, one ``%``-format per column.

    Raises:
        ValueError: the block has another number of columns than formats.
    """
    if block.ndim != 2 or block.shape[1] != len(formats):
        raise ValueError(f"{block.shape[-1]} columns, the indicator table has "
                         f"{len(formats)}")
    fmt = ",".join(formats)
    return "".join(fmt % r + "\n" for r in map(tuple, block.tolist()))


def frame(block: np.ndarray) -> bytes:
    """Return the bytes that carry ``block`` to the writer process."""
    data = np.ascontiguousarray(block, dtype=np.float64)
    return HEADER.pack(*data.shape) + data.tobytes()


def _read(src, n: int) -> bytes | None:
    """Exactly ``n`` bytes, or None at end of file (the replay is gone)."""
    parts, got = [], 0
    while got < n:
        b = src.read(n - got)
        if not b:
            return None
        parts.append(b)
        got += len(b)
    return b"".join(parts)


def main(argv: list[str]) -> int:
    """Run the writer process: ``argv`` = [path, formats joined by ","] (module docstring)."""
    path, formats = argv[0], argv[1].split(",")
    src = sys.stdin.buffer
    try:
        with open(path, "a", encoding="ascii", newline="") as fh:
            while True:
                head = _read(src, HEADER.size)
                if head is None:
                    return 1  # the replay died mid-file: nothing to finish
                rows, cols = HEADER.unpack(head)
                if rows == END:
                    return 0
                data = _read(src, rows * cols * 8)
                if data is None:
                    return 1
                block = np.frombuffer(data, dtype=np.float64).reshape(rows, cols)
                fh.write(rows_text(block, formats))
    except OSError as err:
        sys.stderr.write(os_problem(err) + "\n")
        return 1
