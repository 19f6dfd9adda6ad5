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
    """The ROS 1 reader of rosbags with a chunk cache and a lean message loop (the module).

    A bag cut short (a recorder killed: its index, written last, is missing or
    points past the end) is read by its records instead (:meth:`_scan`): every
    whole chunk, and the whole records of an uncompressed chunk the cut runs
    through. ``cut_at`` says where the readable records end (None: whole).
    """

    cut_at: int | None = None
    size: int = 0

    def open(self) -> None:
        try:
            super().open()
        except ReaderError as err:
            text = str(err)
            if not any(w in text for w in ("damaged", "not indexed", "past", "Could not read",
                                           "unpack", "buffer")):
                raise
            self._scan()

    def _scan(self) -> None:
        """Index the records from the bag header on, up to the first one cut short."""
        from io import BytesIO

        from rosbags.rosbag1.reader import (
            Chunk,
            ChunkInfo,
            Header,
            IndexData,
            RecordType,
            decompressors,
        )

        self.bio = self.path.open("rb")
        bio = self.bio
        self.size = size = bio.seek(0, 2)
        bio.seek(0)
        bio.readline()
        Header.read(bio, RecordType.BAGHEADER)
        pos = bio.tell() + 4
        bio.seek(pos - 4)
        (n,) = _U32.unpack(bio.read(4))
        pos += n  # the bag header's padding
        conns: dict[int, object] = {}
        indexes: dict[int, list] = {}
        self.chunks, self.chunk_infos = {}, []
        while pos < size:
            bio.seek(pos)
            try:
                head = Header.read(bio)
                (dlen,) = _U32.unpack(bio.read(4))
            except (ReaderError, struct.error):
                break
            datapos = bio.tell()
            if datapos + dlen > size:
                if head.get_uint8("op") != RecordType.CHUNK or \
                        head.get_string("compression") != "none":
                    break
                dlen = size - datapos  # an uncompressed chunk cut short: its whole records
            op = head.get_uint8("op")
            if op == RecordType.CHUNK:
                unpack = decompressors.get(head.get_string("compression"))
                try:
                    plain = unpack(bio.read(dlen))
                except Exception:  # a compressed chunk cut or damaged: the prefix ends
                    break
                counts: dict[int, int] = {}
                times = []
                sub = BytesIO(plain)
                while sub.tell() < len(plain):
                    at = sub.tell()
                    try:
                        h = Header.read(sub)
                        (m,) = _U32.unpack(sub.read(4))
                    except (ReaderError, struct.error):
                        break
                    if sub.tell() + m > len(plain):
                        break
                    body = sub.read(m)
                    if h.get_uint8("op") == RecordType.CONNECTION:
                        self._add_connection(conns, h, body)
                    elif h.get_uint8("op") == RecordType.MSGDATA:
                        cid, t = h.get_uint32("conn"), h.get_time("time")
                        indexes.setdefault(cid, []).append(IndexData(t, pos, at))
                        counts[cid] = counts.get(cid, 0) + 1
                        times.append(t)
                self.chunks[pos] = Chunk(dlen, datapos, unpack)  # decoded again when read
                if times:
                    self.chunk_infos.append(ChunkInfo(pos, min(times), max(times) + 1, counts))
            elif op == RecordType.CONNECTION:
                self._add_connection(conns, head, bio.read(dlen))
            pos = datapos + dlen
        self.cut_at = pos
        self.connections = [c for c in conns.values() if c.id in indexes]
        self.indexes = {c.id: sorted(indexes[c.id]) for c in self.connections}
        self.connections = [c._replace(msgcount=len(self.indexes[c.id]))
                            for c in self.connections]

    def _add_connection(self, conns: dict, head, body: bytes) -> None:
        from io import BytesIO

        from rosbags.interfaces import (
            Connection,
            ConnectionExtRosbag1,
            MessageDefinition,
            MessageDefinitionFormat,
        )
        from rosbags.rosbag1.reader import Header, normalize
        from rosbags.typesys.msg import normalize_msgtype

        cid = head.get_uint32("conn")
        if cid in conns:
            return
        data = BytesIO(_U32.pack(len(body)) + body)
        h = Header.read(data)
        latching = h.get_string("latching") if "latching" in h else None
        conns[cid] = Connection(
            cid, normalize(head.get_string("topic")), normalize_msgtype(h.get_string("type")),
            MessageDefinition(MessageDefinitionFormat.MSG, h.get_string("message_definition")),
            h.get_string("md5sum"), 0,
            ConnectionExtRosbag1(h.get_string("callerid") if "callerid" in h else None,
                                 int(latching) if latching not in (None, "") else None), self)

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
