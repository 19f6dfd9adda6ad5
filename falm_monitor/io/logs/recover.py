"""Recovering what a damaged or compressed storage file holds, within bounds.

* :func:`sqlite_prefix`: a sqlite3 rosbag2 file cut short (a recorder killed)
  is refused by SQLite as malformed; its readable rows are copied to a new file
  in ``$TMPDIR`` (``falm-bag-<pid>-*``, unlinked once open) and read from there.
* :func:`copy_bounded`: a file-compressed storage file is decompressed into
  ``$TMPDIR`` at most :data:`~.salvage.MAX_RATIO` times its size (once over
  :data:`~.salvage.RATIO_FLOOR_BYTES`) and never into the last 10 % of the free
  space: a few kilobytes must not fill the disk.
"""

from __future__ import annotations

import os
import shutil
import struct
import tempfile
from pathlib import Path

from ...errors import InputError, short
from ..procs import sweep_tmp
from .salvage import MAX_RATIO, RATIO_FLOOR_BYTES

#: decompressed and recovered copies live in $TMPDIR/falm-bag-<pid>-*
TMP_PREFIX = "falm-bag-"


def copy_bounded(zin, fo, f: Path, tmp: str) -> None:
    """Decompress a file-compressed storage file into ``fo``, within the caps.

    At most :data:`~.salvage.MAX_RATIO` times the file's size (once over
    :data:`~.salvage.RATIO_FLOOR_BYTES`) and never the last 10 % of the free space
    where the copy is written: a few kilobytes must not fill $TMPDIR.
    """
    size = f.stat().st_size
    free = shutil.disk_usage(tmp).free
    cap = min(max(RATIO_FLOOR_BYTES, MAX_RATIO * size), int(0.9 * free))
    done = 0
    while block := zin.read(2**20):
        done += len(block)
        if done > cap:
            why = (f"over {MAX_RATIO}x its {size} bytes: a decompression bomb?"
                   if cap < 0.9 * free else f"more than the {free // 2**20} MiB free in {tmp}")
            raise InputError(f"{f}: decompresses to {why} Decompress it yourself "
                             "(zstd -d) and replay the result")
        fo.write(block)


def sqlite_cut(path) -> tuple[int, int] | None:
    """Return (file size, size its header states) of a sqlite3 file cut short, else None."""
    with open(path, "rb") as fh:
        head = fh.read(100)
        size = fh.seek(0, 2)
    if len(head) < 100:
        return None
    (page,) = struct.unpack_from(">H", head, 16)
    (pages,) = struct.unpack_from(">I", head, 28)
    stated = (65536 if page == 1 else page) * pages
    return (size, stated) if size < stated else None


def recover_sqlite(path, out) -> int:
    """Copy the readable rows of a sqlite3 rosbag2 file cut short into ``out``.

    SQLite refuses a file shorter than its header states. Read through a VFS
    that gives the missing pages as zeros, its early pages (the schema and the
    topics tables) are whole, and the messages are read in row order until the
    first missing page; a row of NULLs (a cell of a zeroed page) is not a message and
    is left out. Returns the number of message rows copied.
    """
    import os
    import sqlite3

    import apsw

    size, stated = sqlite_cut(path) or (0, 0)
    name = f"falm-pad-{os.getpid()}-{id(out)}"

    class PadFile(apsw.VFSFile):
        def __init__(self, fname, flags) -> None:
            super().__init__("", fname, flags)
            self._fd = os.open(str(path), os.O_RDONLY)

        def xRead(self, amount: int, offset: int) -> bytes:  # apsw's name
            got = os.pread(self._fd, amount, offset)
            return got + b"\0" * (amount - len(got))

        def xFileSize(self) -> int:
            return stated

        def xClose(self) -> None:
            os.close(self._fd)
            super().xClose()

    class PadVFS(apsw.VFS):
        def __init__(self) -> None:
            super().__init__(name, "")

        def xOpen(self, fname, flags):
            return PadFile(fname, flags)

    vfs = PadVFS()
    src = apsw.Connection(f"file:{path}?immutable=1", vfs=name,
                          flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
    dst = sqlite3.connect(out)
    n = 0
    try:
        tables = list(src.execute("SELECT name, sql FROM sqlite_master WHERE type='table'"))
        for table, sql in tables:
            dst.execute(sql)
            if table == "messages":
                continue
            try:
                rows = list(src.execute(f'SELECT * FROM "{table}"'))
            except apsw.Error:
                if table == "topics":  # without it no message can be read
                    raise
                continue  # a table of extras (definitions, metadata) beyond the cut
            if rows:
                dst.executemany(f'INSERT INTO "{table}" VALUES '
                                f'({",".join("?" * len(rows[0]))})', rows)
        batch: list = []
        try:  # (the first step runs in execute: a page it needs may be beyond the cut)
            for row in src.execute("SELECT * FROM messages ORDER BY rowid"):
                # a page beyond the cut reads as zeros: cells of it decode as rows of NULLs
                # (rowid 0), which no recorder wrote; the whole rows around them are kept
                if None in row:
                    continue
                batch.append(row)
                if len(batch) >= 10_000:
                    dst.executemany(f"INSERT INTO messages VALUES ({','.join('?' * len(row))})",
                                    batch)
                    n += len(batch)
                    batch = []
        except apsw.Error:
            pass  # the first missing page: the rows before it are the prefix
        if batch:
            dst.executemany(f"INSERT INTO messages VALUES ({','.join('?' * len(batch[0]))})",
                            batch)
            n += len(batch)
        dst.execute("CREATE INDEX IF NOT EXISTS timestamp_idx ON messages (timestamp ASC)")
        dst.commit()
    finally:
        dst.close()
        src.close()
        vfs.unregister()
    return n


def sqlite_prefix(f: Path) -> tuple[Path, int, int, int] | None:
    """Return the readable rows of a sqlite3 file cut short, copied (``salvage``).

    Returns (the copy, the file's size, the size its header states, rows copied), or
    None for a whole file. Raises InputError when no message is before the cut.
    """
    cut = sqlite_cut(f)
    if cut is None:
        return None
    sweep_tmp(TMP_PREFIX)
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-"))
    out = tmp / f.name
    try:
        rows = recover_sqlite(f, out)
    except Exception as err:
        shutil.rmtree(tmp, ignore_errors=True)
        why = short(" ".join(str(err).split()), 60)
        raise InputError(f"{f}: cannot open sqlite3 storage (truncated at byte {cut[0]} of "
                         f"{cut[1]}; {type(err).__name__}: {why})") from None
    if not rows:
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(f"{f}: cannot open sqlite3 storage (truncated at byte {cut[0]} of "
                         f"{cut[1]}, before its first whole message: nothing to read)")
    moved = tmp.with_name(tmp.name + ".db3")  # the folder goes now, the open file stays
    out.rename(moved)
    tmp.rmdir()
    return moved, cut[0], cut[1], rows


__all__ = ["TMP_PREFIX", "copy_bounded", "recover_sqlite", "sqlite_cut", "sqlite_prefix"]
