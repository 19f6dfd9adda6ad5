"""Reading an mcap file we cannot trust whole: cut short, lying, or a decompression bomb.

rosbags' reader refuses a truncated file (an mcap without its footer: "File end
magic is invalid"), trusts the chunk index it finds in the summary, and
decompresses whatever size a chunk claims. A replay promises the messages
before a cut (exit 3, ``complete: false``), reads every record a file holds, and
never lets a few kilobytes cost gigabytes. So before rosbags reads a file, its
data section is walked record by record (opcode, length: a few bytes per
record, the chunks are not decompressed):

* the walk stops at the first record that runs past the end of the file, at an
  opcode the format does not have (a zero-filled tail), or at a chunk beyond
  the decompression caps (:data:`MAX_CHUNK_BYTES`, or more than
  :data:`MAX_RATIO` times its compressed size once over
  :data:`RATIO_FLOOR_BYTES`). Where it stops the file is damaged: the records
  before are read (``cut_at`` says where, ``why`` what was found);
* a chunk cut in the middle is decoded as far as its compressed stream goes
  (zstd and lz4 decode incrementally), and its whole records are read after the
  whole chunks; its CRC cannot be checked (``salvaged`` counts its messages);
* in a whole file, the summary's chunk index is checked against the chunks the
  walk found (offsets, times, sizes, per-channel counts); an index that
  disagrees, or one without message indexes (valid, but rosbags then skips the
  chunks), is not used: the records are read in file order (``notes`` says so).

Every chunk is decompressed by a bounded decoder (at most the size its record
states, plus one byte), so a chunk whose stream expands beyond what it claims
fails as damage at that chunk, with what came before kept.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field

import rosbags.rosbag2.storage_mcap as _mcap
from rosbags.rosbag2.storage_mcap import McapReader, ReaderError

MAGIC = b"\x89MCAP0\r\n"
_HEADER, _FOOTER, _CHUNK, _MESSAGE_INDEX, _DATA_END = 0x01, 0x02, 0x06, 0x07, 0x0F
_SCHEMA, _CHANNEL, _MESSAGE = 0x03, 0x04, 0x05

#: no chunk may claim more than this once decompressed (rosbag2 writes 768 KiB - 4 MiB)
MAX_CHUNK_BYTES = 512 * 2**20
#: a chunk over RATIO_FLOOR_BYTES may expand at most MAX_RATIO times its compressed size
MAX_RATIO = 1000
RATIO_FLOOR_BYTES = 64 * 2**20


def _zstd():
    if hasattr(_mcap, "zstd"):
        return _mcap.zstd
    from backports import zstd  # pragma: no cover - rosbags imports one of the two
    return zstd


def _decoders(kind: str):
    """Return a fresh streaming decoder for one frame of ``kind`` (zstd, lz4)."""
    if kind == "zstd":
        return _zstd().ZstdDecompressor()
    if kind == "lz4":
        import lz4.frame
        return lz4.frame.LZ4FrameDecompressor()
    raise ReaderError(f"Unsupported chunk compression {kind!r}.")


def decode(data: bytes, kind: str, size: int, *, prefix: bool = False) -> bytes:
    """Decompress a chunk's data to at most ``size`` bytes (frames one after the other).

    Args:
        data: the compressed bytes.
        kind: 'zstd', 'lz4' or '' (stored).
        size: the uncompressed size the chunk states (for a message: the cap).
        prefix: the data is cut short: return what its frames decode to (whole
            blocks), instead of failing.

    Raises:
        ReaderError: the stream expands beyond ``size``, or (not ``prefix``) ends early.
    """
    if not kind:
        return bytes(data[:size])
    out: list[bytes] = []
    got, rest = 0, bytes(data)
    while rest:
        dec = _decoders(kind)
        try:
            part = dec.decompress(rest, max_length=size + 1 - got)
        except Exception as err:  # a corrupt frame: what came before is the prefix
            if prefix:
                break
            raise ReaderError(f"Chunk does not decompress ({type(err).__name__}).") from None
        out.append(part)
        got += len(part)
        if got > size:
            raise ReaderError(f"Chunk decompresses beyond the {size} bytes it states "
                              "(a decompression bomb?).")
        if not dec.eof:
            if getattr(dec, "needs_input", True):  # the stream is cut short
                if prefix:
                    break
                raise ReaderError("Compressed stream ends early.")
            raise ReaderError(f"Chunk decompresses beyond the {size} bytes it states "
                              "(a decompression bomb?).")
        rest = dec.unused_data or b""
    return b"".join(out)


def _bounded(kind: str):
    return lambda data, size: decode(data, kind, size)


# rosbags decompresses a chunk whole (zstd.decompress: whatever the stream expands to) and
# compares sizes after; its table of decoders takes the stated size, so the bounded decoder
# is put in its place: the same bytes for every valid chunk, a refusal past the stated size.
_mcap.DECOMPRESSORS.update({"zstd": _bounded("zstd"), "lz4": _bounded("lz4")})


def over_caps(usize: int, csize: int) -> str:
    """Return why a chunk's stated sizes are refused ('' if within the caps)."""
    if usize > MAX_CHUNK_BYTES:
        return f"a chunk claims {usize / 2**20:.0f} MiB decompressed (limit " \
               f"{MAX_CHUNK_BYTES // 2**20} MiB)"
    if usize > RATIO_FLOOR_BYTES and usize > MAX_RATIO * max(csize, 1):
        return f"a chunk claims {usize / 2**20:.0f} MiB from {csize} bytes (over " \
               f"{MAX_RATIO}x: a decompression bomb?)"
    return ""


@dataclass
class _Chunk:
    offset: int
    start: int
    end: int
    usize: int
    csize: int
    compression: str
    counts: dict[int, int] = field(default_factory=dict)  # from its message index records


@dataclass
class Walk:
    """What the records of a data section are, found without decompressing a chunk."""

    data_start: int = 0
    end: int = 0          # where the readable records end
    whole: bool = False   # the walk reached the data end (or the footer)
    why: str = ""         # what stopped the walk short ('' when whole, or simply cut)
    chunks: list[_Chunk] = field(default_factory=list)
    partial: tuple[int, bytes, str, int] | None = None  # (offset, compressed, kind, usize)


def walk(bio, size: int) -> Walk:
    """Walk a file's records from its magic to where they end (see the module)."""
    bio.seek(0)
    if bio.read(8) != MAGIC:
        raise ReaderError("File magic is invalid.")
    w = Walk()
    pos = 8
    while True:
        if pos + 9 > size:
            break
        bio.seek(pos)
        op, length = struct.unpack("<BQ", bio.read(9))
        end = pos + 9 + length
        if pos == 8:
            if op != _HEADER:
                raise ReaderError("Unexpected record.")
            if end > size:
                raise ReaderError("File ends inside its header record.")
            w.data_start = end
        elif op in (_DATA_END, _FOOTER):
            w.whole = True
            break
        elif op == 0 or 0x0F < op < 0x80:
            w.why = f"no mcap record at byte {pos} (opcode 0x{op:02x})"
            break
        elif op == _CHUNK:
            head = bio.read(min(length, 4096))
            if len(head) < 32:
                break
            start, stop, usize, _crc, clen = struct.unpack_from("<QQQII", head)
            if len(head) < 32 + clen + 8:
                break
            kind = head[32:32 + clen].decode("utf-8", "replace")
            (csize,) = struct.unpack_from("<Q", head, 32 + clen)
            if 40 + clen + csize > length:
                w.why = f"the chunk at byte {pos} holds more data than its record"
                break
            if over_caps(usize, csize):
                w.why = over_caps(usize, csize)
                break
            if end > size:  # cut inside this chunk: its stream's prefix
                at = pos + 9 + 40 + clen
                bio.seek(at)
                w.partial = (pos, bio.read(max(0, min(csize, size - at))), kind, usize)
                break
            w.chunks.append(_Chunk(pos, start, stop, usize, csize, kind))
        elif op == _MESSAGE_INDEX and w.chunks and end <= size and length >= 6:
            cid, n = struct.unpack("<HI", bio.read(6))
            if n:
                w.chunks[-1].counts[cid] = n // 16
        if end > size:
            break
        pos = end
    w.end = pos
    return w


def whole_records(raw: bytes) -> tuple[list[bytes], list[bytes], int]:
    """Split decoded chunk bytes into whole records: (definitions, messages, messages' count).

    Messages are sorted by log time (what a chunk reader does); the last record
    cut by the end of ``raw`` is left out.
    """
    defs, msgs = [], []
    pos = 0
    while pos + 9 <= len(raw):
        op, length = struct.unpack_from("<BQ", raw, pos)
        end = pos + 9 + length
        if end > len(raw):
            break
        if op in (_SCHEMA, _CHANNEL):
            defs.append(raw[pos:end])
        elif op == _MESSAGE and length >= 22:
            msgs.append(raw[pos:end])
        pos = end
    msgs.sort(key=lambda r: struct.unpack_from("<Q", r, 9 + 6)[0])
    return defs, msgs, len(msgs)


class _Spliced(io.RawIOBase):
    """A file's first ``cut`` bytes, then ``tail`` (the records salvaged from a cut chunk)."""

    def __init__(self, fh, cut: int, tail: bytes) -> None:
        super().__init__()
        self._fh, self._cut, self._tail = fh, cut, tail
        self._size = cut + len(tail)
        self._pos = 0

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = 0) -> int:
        base = (0, self._pos, self._size)[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def read(self, n: int = -1) -> bytes:
        n = self._size - self._pos if n is None or n < 0 else min(n, self._size - self._pos)
        out = b""
        if n > 0 and self._pos < self._cut:
            self._fh.seek(self._pos)
            out = self._fh.read(min(n, self._cut - self._pos))
        if len(out) < n:
            at = self._pos + len(out) - self._cut
            out += self._tail[at:at + n - len(out)]
        self._pos += len(out)
        return out

    def close(self) -> None:
        self._fh.close()
        super().close()


class SalvageMcapReader(McapReader):
    """rosbags' McapReader over the records a file really holds (see the module)."""

    cut_at: int | None = None  # where the readable records end (None: the file is whole)
    size: int = 0
    why: str = ""              # what ended the records there ('' for a plain cut)
    salvaged: int = 0          # messages read from a chunk cut in the middle

    def __init__(self, path) -> None:
        super().__init__(path)
        self.notes: list[str] = []

    def _open(self) -> None:
        bio = self.bio
        assert bio is not None
        self.size = bio.seek(0, 2)
        if not self.size:
            raise ReaderError(f"File {str(self.path)!r} seems to be empty.")
        w = walk(bio, self.size)
        bio.seek(0)
        if w.whole and not w.why:
            try:
                super()._open()
            except ReaderError as err:
                text = str(err)
                if "end magic" not in text and "footer" not in text.lower():
                    raise
            else:
                self._check_index(w)
                return
        self._open_prefix(w)

    # -- a whole file: is its index the records'? ------------------------------------------
    def _check_index(self, w: Walk) -> None:
        st = self.statistics
        if st is not None and st.message_count and not any(st.channel_message_counts.values()):
            # valid, but every channel would look empty: count them by the records
            self.notes.append("its statistics count no message per channel: read by its "
                              "records in file order")
            self.chunks = []
            self._rescan(self.data_end)
            return
        if not self.chunks:
            return  # rosbags already reads this file by its records
        mine = {c.offset: c for c in w.chunks}
        theirs = {c.chunk_start_offset: c for c in self.chunks}
        wrong = sorted(set(mine) ^ set(theirs))
        for off in set(mine) & set(theirs):
            a, b = mine[off], theirs[off]
            if (a.start, a.end, a.usize, a.csize) != (b.message_start_time, b.message_end_time,
                                                      b.uncompressed_size, b.compressed_size) \
                    or (a.counts and a.counts != {k: v for k, v in b.channel_count.items() if v}):
                wrong.append(off)
        if wrong:
            why = (f"its chunk index disagrees with the records ({len(self.chunks)} chunks "
                   f"indexed, {len(w.chunks)} in the file)")
        elif any(not c.channel_count for c in self.chunks):
            why = "its chunks have no message index"
        else:
            return
        self.notes.append(f"{why}: read by its records in file order")
        self.chunks = []
        self._rescan(self.data_end)

    # -- a damaged file: the records before the damage ---------------------------------------
    def _open_prefix(self, w: Walk) -> None:
        bio = self.bio
        assert bio is not None
        # whole chunks are decoded once here, so a chunk that fails ends the prefix before it
        # instead of refusing the file (rosbags' scan decodes them all at open)
        end = w.end
        for c in w.chunks:
            bio.seek(c.offset + 9 + 40 + len(c.compression.encode()))
            try:
                got = decode(bio.read(c.csize), c.compression, c.usize)
                if len(got) != c.usize:
                    raise ReaderError("Chunk size mismatch.")
            except ReaderError as err:
                end, w.partial = c.offset, None
                w.why = w.why or f"the chunk at byte {c.offset}: {err}".rstrip(".")
                break
        tail = b""
        if w.partial is not None:
            _, data, kind, usize = w.partial
            defs, msgs, self.salvaged = whole_records(decode(data, kind, usize, prefix=True))
            tail = b"".join(defs + msgs)
        self.cut_at, self.why = end, w.why
        self.data_start = w.data_start
        self.bio = _Spliced(bio, end, tail)
        self._rescan(end + len(tail))

    def _rescan(self, data_end: int) -> None:
        self.data_end = data_end
        self.schemas.clear()
        self.channels.clear()
        self.chunks = []  # no chunk index: messages() scans the records in file order
        self.connections = []
        self.meta_scan()
        st = self.statistics
        assert st is not None
        self.connections = [c._replace(msgcount=st.channel_message_counts.get(c.id, 0))
                            for c in self.connections]
        n = st.message_count
        self.metadata = self.metadata._replace(
            duration=st.end_time - st.start_time + 1 if n else 0,
            start_time=st.start_time if n else 2**63 - 1,
            end_time=st.end_time + 1 if n else 0, message_count=n)


__all__ = ["MAX_CHUNK_BYTES", "MAX_RATIO", "SalvageMcapReader", "decode", "over_caps"]
