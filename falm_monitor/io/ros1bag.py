"""ROS 1 bags read at the speed of the other formats: rosbags' reader, two costs removed.

rosbags' :class:`rosbags.rosbag1.Reader` reads a bag's index well, and its
``messages()`` yields what we need, but two of its costs dominate a replay:

* **Chunks read again.** It keeps one decompressed chunk. A bag whose chunks
  overlap in time (topics merged offline, one topic's chunks after another's, as
  ``rosbag`` scripts write them) makes a reader in time order jump between
  chunks, and each jump reads and decompresses a whole chunk again: thousands of
  large ``read()`` calls, mostly system time. Here chunks are kept in a small
  least-recently-used cache (:data:`CHUNK_CACHE_BYTES`), so each is read once on
  such a bag too.
* **Per-message Python.** A heap merge of rich index objects and a general
  record-header parser per message. Here the order is one stable sort of the
  index times (the order rosbags' merge gives: by time, ties in the order of the
  connections), and a message record's header is only checked for its opcode.

:class:`CachedReader` is rosbags' reader with ``messages()`` replaced; if a
rosbags version lacks the index attributes this relies on, the original is used.
"""

from __future__ import annotations

import struct
from collections import OrderedDict
from collections.abc import Collection, Generator

import numpy as np
from rosbags.rosbag1 import Reader, ReaderError

#: decompressed chunks kept at most (a recorder's chunks are 768 KiB)
CHUNK_CACHE_BYTES = 256 * 1024 * 1024
_U32 = struct.Struct("<I")
_MSGDATA, _CONNECTION = 2, 7


def record_op(header: bytes) -> int:
    """Return a ROS 1 record header's ``op`` field (-1 when it has none)."""
    i, n = 0, len(header)
    while i + 4 <= n:
        (size,) = _U32.unpack_from(header, i)
        if header[i + 4:i + 7] == b"op=" and size == 4:
            return header[i + 7]
        i += 4 + size
    return -1


class CachedReader(Reader):
    """The ROS 1 reader of rosbags with a chunk cache and a lean message loop (the module)."""

    def messages(self, connections: Collection = (), start: int | None = None,
                 stop: int | None = None) -> Generator[tuple[object, int, bytes], None, None]:
        """Yield (connection, time ns, raw ROS 1 bytes) in rosbags' order."""
        if not all(hasattr(self, a) for a in ("indexes", "chunks", "bio")):
            yield from super().messages(connections, start, stop)  # an unknown rosbags
            return
        self._check_open()
        conns = list(connections) or list(self.connections)
        lists = [self.indexes[c.id] for c in conns]
        n = sum(map(len, lists))
        if n == 0:
            return
        times = np.fromiter((e.time for ix in lists for e in ix), np.int64, n)
        owner = np.repeat(np.arange(len(conns)), [len(ix) for ix in lists]).tolist()
        flat = [e for ix in lists for e in ix]
        order = np.argsort(times, kind="stable")  # each index is sorted: the merge's order
        if start is not None or stop is not None:
            t = times[order]
            keep = np.ones(n, bool)
            if start is not None:
                keep &= t >= start
            if stop is not None:
                keep &= t < stop
            order = order[keep]
        cache: OrderedDict[int, bytes] = OrderedDict()
        held = 0
        cur_pos, buf = -1, b""
        for k, i in zip(order.tolist(), times[order].tolist()):
            entry = flat[k]
            if entry.chunk_pos != cur_pos:
                cur_pos = entry.chunk_pos
                got = cache.get(cur_pos)
                if got is None:
                    ch = self.chunks[cur_pos]
                    self.bio.seek(ch.datapos)
                    raw = self.bio.read(ch.datasize)
                    if len(raw) != ch.datasize:
                        raise ReaderError("chunk runs past the end of the file")
                    got = ch.decompressor(raw)
                    cache[cur_pos] = got
                    held += len(got)
                    while held > CHUNK_CACHE_BYTES and len(cache) > 1:
                        held -= len(cache.popitem(last=False)[1])
                else:
                    cache.move_to_end(cur_pos)
                buf = got
            yield conns[owner[k]], i, _message_at(buf, entry.offset)


def _message_at(buf: bytes, off: int) -> bytes:
    """Return the data of the message record at ``off`` of a chunk (connections skipped)."""
    while True:
        (hlen,) = _U32.unpack_from(buf, off)
        op = record_op(buf[off + 4:off + 4 + hlen])
        off += 4 + hlen
        (dlen,) = _U32.unpack_from(buf, off)
        if op == _MSGDATA:
            if off + 4 + dlen > len(buf):
                raise ReaderError("message record runs past the end of its chunk")
            return buf[off + 4:off + 4 + dlen]
        if op != _CONNECTION:
            raise ReaderError("Expected to find message data.")
        off += 4 + dlen
