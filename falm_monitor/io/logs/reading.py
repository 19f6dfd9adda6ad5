"""From a path to the pipeline's chunks, whatever the log's format.

* :func:`open_source` opens any supported log as a :class:`~.source.LogSource`
  (rosbag2 folders and files, ROS 1 bags, PX4 ULog), by its content;
* :class:`ChunkTape` reads a log once for two passes (an alignment fit, then the
  replay);
* :func:`read_chunks`: a source's raw chunks through the adapter stage
  (:mod:`.extract`), as the pipeline takes them;
* :func:`list_topics` is ``falm replay LOG --list``.

What a format does differently sits behind the protocol (:mod:`.source`): a bag's
side in :mod:`.bagread`, a ULog's in :mod:`.ulog`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

from ...errors import escaped
from .bags import open_log
from .extract import Extraction
from .formats import sniff
from .source import BagReadError, Chunk, LogSource, Plan
from .ulog import open_ulog

#: a file's format (:func:`.formats.sniff`) -> the backend that opens it; anything
#: else (a rosbag2 folder, its storage files, a ROS 1 bag) is a bag (:func:`.bags.open_log`)
OPENERS: dict[str, Callable[[Path], LogSource]] = {"ulog": open_ulog}


def open_source(path: Path) -> LogSource:
    """Open any supported log (a context manager): bags, mcap, db3, ROS 1 or ULog."""
    path = Path(path)
    return OPENERS.get(sniff(path) or "", open_log)(path)


#: messages a :class:`ChunkTape` keeps for its second pass (about 160 bytes each)
KEEP_MESSAGES = 1_000_000


class ChunkTape:
    """A log read once for two passes: an alignment fit, then the replay.

    :meth:`first` yields the chunks and keeps them; :meth:`second` yields the kept
    chunks, then reads on from where the first pass stopped (a fit over the first
    ``align_s`` seconds stops early). Past :data:`KEEP_MESSAGES` the kept chunks
    are dropped and the second pass reads the log again, so memory stays bounded.
    A damaged storage met in the first pass ends it there; the second pass raises
    the same :class:`~.bags.BagReadError` after the chunks before the damage.
    """

    def __init__(self, read: Callable[[], Iterator[Chunk]], keep: int | None = None) -> None:
        self._read = read  # a new pass over the log (:func:`read_chunks`)
        self._it = read()
        self._kept: list[Chunk] | None = []
        self._held = 0
        self._keep = KEEP_MESSAGES if keep is None else keep
        self._error: BagReadError | None = None
        self.rereads = 0  # whether the second pass had to read the log again (0 or 1)

    def first(self) -> Iterator[Chunk]:
        try:
            for ch in self._it:
                if self._kept is not None:
                    self._kept.append(ch)
                    self._held += ch.n_read
                    if self._held > self._keep:
                        self._kept = None
                yield ch
        except BagReadError as err:
            self._error = err

    def second(self) -> Iterator[Chunk]:
        if self._kept is None:
            self._it.close()
            self.rereads = 1
            yield from self._read()
            return
        kept, self._kept = self._kept, []
        kept.reverse()
        while kept:  # each chunk let go as it is handed on
            yield kept.pop()
        if self._error is not None:
            raise self._error
        yield from self._it


def read_chunks(src: LogSource, plan: Plan, extraction: Extraction) -> Iterator[Chunk]:
    """Yield the plan's topics of ``src`` as the pipeline's chunks, in arrival order.

    Raises:
        BagReadError: the storage is damaged part-way (after the chunks before it).
    """
    return extraction.chunks(src.chunks(plan))


def list_topics(src: LogSource) -> str:
    """Return a table of the log's topics: type, count, rate, stamps, frames, use."""
    rows = [[escaped(c) if isinstance(c, str) else c for c in r] for r in src.rows()]
    head = ("topic", "type", "count", "rate [Hz]", "header stamps [s]", "frame ids", "usable as")
    widths = [max(len(str(r[i])) if i != 3 else 9 for r in [head, *rows]) for i in range(7)]
    lines = ["  ".join(str(h).ljust(w) for h, w in zip(head, widths))]
    for r in rows:
        cells = [r[0], r[1], str(r[2]), f"{r[3]:.3g}", r[4], r[5], r[6]]
        lines.append("  ".join(c.ljust(w) for c, w in zip(cells, widths)))
    lines.append(f"({src.kind}: {escaped(str(src.path))})")
    return "\n".join(lines)


__all__ = ["OPENERS", "ChunkTape", "list_topics", "open_source", "read_chunks"]
