"""Reading the readable prefix of a recording cut short (a recorder killed, a copy cut off).

rosbags' readers refuse a truncated file: an mcap without its footer ("File end
magic is invalid"). The messages before the cut are still there, and a replay
promises them (exit 3, ``complete: false``). Here rosbags' own mcap reader is
given the records that are whole: the data section is walked record by record
(opcode, length) up to the first record that runs past the end of the file,
and rosbags' summary-less scan (``meta_scan`` / ``messages_scan``, what it
does for an mcap written without a summary) reads them. ``cut_at`` says where
the file was cut; None for a whole file, which is read exactly as before.

A chunk cut in the middle is dropped whole (its messages cannot be checked
against its CRC), so the prefix ends at the last whole chunk.
"""

from __future__ import annotations

import struct

from rosbags.rosbag2.storage_mcap import McapReader, ReaderError

MAGIC = b"\x89MCAP0\r\n"
_DATA_END, _FOOTER = 0x0F, 0x02


class SalvageMcapReader(McapReader):
    """rosbags' McapReader that reads the whole records of a truncated file."""

    cut_at: int | None = None  # the byte offset where the whole records end (truncated)
    size: int = 0

    def _open(self) -> None:
        try:
            super()._open()
        except ReaderError as err:
            text = str(err)
            if "end magic" not in text and "footer" not in text.lower():
                raise
            self._open_prefix()

    def _open_prefix(self) -> None:
        bio = self.bio
        assert bio is not None
        self.size = bio.seek(0, 2)
        bio.seek(0)
        if bio.read(8) != MAGIC:
            raise ReaderError("File magic is invalid.")
        pos = 8
        while pos + 9 <= self.size:  # the header record first, then data records
            bio.seek(pos)
            op, length = struct.unpack("<BQ", bio.read(9))
            end = pos + 9 + length
            if op in (_DATA_END, _FOOTER) or end > self.size:
                break
            if pos == 8:
                if op != 0x01:
                    raise ReaderError("Unexpected record.")
                self.data_start = end
            pos = end
        if pos == 8:
            raise ReaderError("File ends inside its header record.")
        self.data_end = pos
        self.cut_at = pos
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


__all__ = ["SalvageMcapReader"]
