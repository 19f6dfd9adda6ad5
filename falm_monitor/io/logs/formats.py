"""The log formats by their content: the magic-byte table, and a file's format.

Below every backend (:mod:`.bags`, :mod:`.ulog`) and the opener table of
:mod:`.reading`, so that no backend knows another's signature and adding a format
is a row here and an opener there (rosbags' ``STORAGE_PLUGINS`` is the model).
"""

from __future__ import annotations

from pathlib import Path

#: a file's first bytes -> its format
MAGIC = {b"\x89MCAP0\r\n": "mcap", b"SQLite format 3\x00": "sqlite3", b"#ROSBAG V2.0": "ros1",
         b"ULog\x01\x12\x35": "ulog"}


def sniff(path: Path) -> str | None:
    """Return the storage format of a file by its first bytes (mcap, sqlite3, ros1, ulog).

    Only a regular file is opened: a FIFO or a device would block the read.
    """
    if not Path(path).is_file():
        return None
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError:
        return None
    return next((kind for magic, kind in MAGIC.items() if head.startswith(magic)), None)


def one_line(err: BaseException, limit: int = 160) -> str:
    """Return an exception as one short line (parser dumps are cut)."""
    text = " ".join((str(err) or type(err).__name__).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


__all__ = ["MAGIC", "one_line", "sniff"]
