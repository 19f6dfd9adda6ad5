"""Reading recorded logs: rosbag2 folders and files, split mcap, ROS 1 bags.

:func:`open_log` recognises a log by its content (magic bytes, not its name) and
returns a :class:`BagSource` (a context manager) whose :meth:`BagSource.messages`
yields every message of the requested topics as CDR bytes, in the order they
were recorded:

* a rosbag2 folder (``metadata.yaml``, metadata versions 4-9, sqlite3 or mcap,
  zstd file or message compression);
* a folder of ``.mcap`` (or ``.db3``) files without ``metadata.yaml`` (split
  rosbag2 files, a Foxglove export): its files in name order, as one bag;
* a single ``.mcap`` or ``.db3`` file;
* ROS 1 bags (one ``.bag`` file, or a folder of them): each message is
  converted to CDR exactly as ``rosbags-convert`` does, so a ROS 1 bag replays
  as its conversion would.

Only the topics asked for are read; a topic whose definition or serialization
cannot be read stops nothing unless it is asked for, and then the error names
it. rosbags' storage readers do the file formats (rosbags' ``rosbag2/reader.py``
is the model of this module); its directory reader refuses a whole bag for one
topic's serialization format, so the metadata is read here.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Generator, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from ...adapters.cdr import ROS1_MD5, ros1_to_cdr
from ...config import ConfigError
from ...errors import InputError
from ..procs import sweep_tmp
from . import bagread
from .formats import one_line, sniff
from .recover import TMP_PREFIX, copy_bounded, sqlite_prefix
from .source import CHUNK, BagReadError, ListRow, Plan, RawChunk, RawMessages, RawTf


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: its type, message count, serialization and connections."""

    name: str
    msgtype: str
    count: int
    serialization: str  # 'cdr', 'ros1', or what the bag says
    connections: tuple


def _zstd():
    if sys.version_info >= (3, 14):
        from compression import zstd
    else:  # rosbags depends on the backport
        from backports import zstd
    return zstd


class BagSource:
    """An open log (see :func:`open_log`); use it as a context manager.

    Attributes:
        path: what the user gave.
        kind: 'rosbag2', 'rosbag2 files', 'rosbag1'.
        topics: name -> :class:`TopicInfo`.
        claimed: the message count the metadata claims per topic.
        notes: remarks worth a line in the log (a split folder read as one bag).
    """

    topics: dict[str, TopicInfo]

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.kind = ""
        self.topics: dict[str, TopicInfo] = {}
        self.claimed: dict[str, int] = {}
        self.notes: list[str] = []
        self.start_ns = 0
        self.end_ns = 0
        self._storages: list = []
        self._compressed_messages = False
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._converters: dict[str, object] = {}
        self.damaged = ""  # why only a prefix of the log could be read ('' if whole)

    # -- context manager ------------------------------------------------------------
    def __enter__(self) -> BagSource:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        for st in self._storages:
            try:
                st.close()
            except Exception:  # closing a damaged file must not hide the real error
                pass
        self._storages = []
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    # -- the LogSource protocol (the bag's side: bagread.py) --------------------------
    receive_lags = True  # receive times: the recorder's clock

    def chunks(self, plan: Plan, chunk: int = CHUNK) -> Iterator[RawChunk]:
        return bagread.bag_chunks(self, plan, chunk)

    def stretch(self, plan: Plan, start_ns: int | None, limit: int
                ) -> dict[str, RawMessages]:
        return bagread.bag_stretch(self, plan, start_ns, limit)

    def tf_start(self, plan: Plan) -> RawTf:
        return bagread.bag_tf_start(self, plan)

    def claimed_on(self, topics: Sequence[str]) -> int:
        return sum(self.claimed.get(t, 0) for t in dict.fromkeys(topics))

    def rows(self) -> list[ListRow]:
        return bagread.bag_rows(self)

    # -- reading ----------------------------------------------------------------------
    def topic(self, name: str) -> TopicInfo:
        return self.topics[name]

    def messages(self, topics: Sequence[str], start_ns: int | None = None, *,
                 native: bool = False) -> Generator[tuple[object, int, bytes], None, None]:
        """Read the messages of ``topics`` in recorded order.

        Args:
            topics: topic names of :attr:`topics`.
            start_ns: only messages received at or after this time.
            native: yield a ROS 1 bag's messages as they are stored (ROS 1
                serialization, not converted: what ``--list`` needs of a header).

        Yields:
            (connection, receive time in ns, CDR bytes, or ROS 1 bytes when
            ``native``); ``connection.topic`` is the topic's name.

        Raises:
            BagReadError: the storage is damaged (the consumer knows how many
                messages came before).
            InputError: a requested ROS 1 topic's definition cannot be converted.
        """
        wanted = set(topics)
        zstd = self._compressed_messages or None
        if zstd:
            from .salvage import MAX_RATIO, RATIO_FLOOR_BYTES, decode
        for st in self._storages:
            conns = [c for c in st.connections if c.topic in wanted]
            if not conns:
                continue
            convert = {c.id: self._converter(c) for c in conns} \
                if self.kind == "rosbag1" and not native else None
            it = st.messages(conns, start_ns) if start_ns is not None else st.messages(conns)
            try:
                if zstd is None and convert is None:
                    # the usual case: no Python of ours per message (the replay's floor)
                    yield from it
                    continue
                for conn, ts, data in it:
                    if zstd is not None:  # bounded: one message may not cost gigabytes
                        data = decode(data, "zstd", max(RATIO_FLOOR_BYTES,
                                                        MAX_RATIO * len(data)))
                    if convert is not None:
                        data = bytes(convert[conn.id](data))
                    yield conn, ts, data
            except (InputError, GeneratorExit):
                raise
            except Exception as err:  # storage errors: truncated, corrupted, CRC
                raise BagReadError(f"{self.path}: damaged ({describe_damage(err)})") from None

    def _converter(self, conn):
        """Return the ROS 1 -> CDR conversion of a connection, as rosbags-convert does it.

        A fixed-layout type with the standard definition (Noetic's MD5) is converted
        by :func:`~..adapters.cdr.ros1_to_cdr`, the same bytes at a fraction of the
        cost; any other definition, or bytes that do not fit the layout, by rosbags
        from the definition the bag carries (built when first needed: a type store
        costs 0.1 s to load).
        """
        key = (conn.msgtype, getattr(conn, "digest", ""))
        if key in self._converters:
            return self._converters[key]
        if ROS1_MD5.get(conn.msgtype) != key[1]:
            self._converters[key] = self._general_converter(conn)
            return self._converters[key]
        general: list = []

        def convert_fixed(raw, _conn=conn, _t=conn.msgtype):
            out = ros1_to_cdr(raw, _t)
            if out is not None:
                return out
            if not general:  # bytes off the layout: rosbags says what is wrong
                general.append(self._general_converter(_conn))
            return general[0](raw)

        self._converters[key] = convert_fixed
        return convert_fixed

    def _general_converter(self, conn):
        """Return rosbags' conversion from the definition the bag carries for ``conn``."""
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        header = get_typestore(Stores.ROS2_FOXY).fielddefs["std_msgs/msg/Header"]
        ts = get_typestore(Stores.EMPTY)
        try:
            types = get_types_from_msg(conn.msgdef.data, conn.msgtype)
        except Exception as err:
            raise InputError(f"{self.path}: topic '{conn.topic}': its ROS 1 definition of "
                             f"{conn.msgtype} does not parse ({one_line(err, 80)})") from None
        types.pop("std_msgs/msg/Header", None)
        ts.register({**types, "std_msgs/msg/Header": header})
        return lambda raw, _ts=ts, _t=conn.msgtype: _ts.ros1_to_cdr(raw, _t)


def describe_damage(err: BaseException, path: Path | None = None) -> str:
    """Name a storage error for a user: a checksum failure says so.

    ``path``: the file the line already names; the reader's own repeat of it is cut.
    """
    text = " ".join(str(err).split())
    if path is not None:
        text = text.replace(str(path), Path(path).name)
    text = one_line(text) if text else type(err).__name__
    if "checksum" in text.lower() or "crc" in text.lower():
        return f"CRC check failed: {text}"
    return f"{type(err).__name__}: {text}"


# -- opening ---------------------------------------------------------------------------
def open_log(path: Path) -> BagSource:
    """Open a recorded log for reading.

    Args:
        path: a rosbag2 folder, a folder of .mcap/.db3/.bag files, or one such file.

    Returns:
        The open :class:`BagSource`.

    Raises:
        InputError: a missing path, something that is not a log, unreadable
            metadata or storage (one line, naming the file).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if not path.is_dir() and not path.is_file():
        raise InputError(f"{path}: not a regular file nor a folder (a pipe or a device?)")
    src = BagSource(path)
    try:
        if path.is_dir():
            _open_folder(src, path)
        else:
            kind = sniff(path)
            if kind in ("mcap", "sqlite3"):
                src.kind = "rosbag2 file"
                _open_storages(src, [path], kind)
            elif kind == "ros1":
                src.kind = "rosbag1"
                _open_ros1(src, [path])
            elif kind == "ulog":
                raise InputError(f"{path}: a PX4 ULog file; open it with "
                                 "falm_monitor.io.logs.ulog")
            else:
                raise InputError(f"{path}: not a recorded log (expected a rosbag2 folder, or "
                                 ".mcap, .db3, .bag or .ulg file)")
    except BaseException:
        src.close()
        raise
    return src


def _open_folder(src: BagSource, path: Path) -> None:
    meta = path / "metadata.yaml"
    if meta.exists():
        src.kind = "rosbag2"
        _open_rosbag2(src, path, meta)
        return
    files = sorted(p for p in path.iterdir() if p.is_file())
    kinds = {p: sniff(p) for p in files}
    for kind, label in (("mcap", ".mcap"), ("sqlite3", ".db3"), ("ros1", ".bag")):
        found = [p for p in files if kinds[p] == kind]
        if found:
            if kind == "ros1":
                src.kind = "rosbag1"
                _open_ros1(src, found)
            else:
                src.kind = "rosbag2 files"
                _open_storages(src, found, kind)
            if len(found) > 1:
                src.notes.append(f"{path}: no metadata.yaml; read its {len(found)} {label} "
                                 "files in name order as one bag")
            return
    raise InputError(f"{path}: not a ROS 2 bag (no metadata.yaml) nor a folder of .mcap, .db3 "
                     "or ROS 1 .bag files")


def _open_rosbag2(src: BagSource, path: Path, meta: Path) -> None:
    from ...config.files import load_yaml

    sweep_tmp(TMP_PREFIX)  # the copies a replay killed while decompressing left behind
    if not meta.is_file():
        raise InputError(f"{meta}: not a regular file (a pipe or a device?)")
    try:
        info = load_yaml(meta, "rosbag2 metadata")["rosbag2_bagfile_information"]
        version = int(info["version"])
        files = [path / Path(f).name for f in info["relative_file_paths"]]
        storage = str(info["storage_identifier"])
        topics = info.get("topics_with_message_count") or []
        mode = str(info.get("compression_mode", "") or "").lower()
        fmt = str(info.get("compression_format", "") or "")
    except (OSError, UnicodeDecodeError, ConfigError, KeyError, TypeError,
            ValueError) as err:
        raise InputError(f"{meta}: not valid rosbag2 metadata ({one_line(err, 80)})") from None
    if version > 9:
        raise InputError(f"{meta}: rosbag2 metadata version {version} is newer than this "
                         "reader knows (4-9)")
    unique = list(dict.fromkeys(files))
    if len(unique) < len(files):  # read once: a file listed twice would replay its messages twice
        twice = sorted({f.name for f in files if files.count(f) > 1})
        src.notes.append(f"{meta}: lists {', '.join(twice[:3])} more than once; read once")
        files = unique
    odd = [f.name for f in files if f.exists() and not f.is_file()]
    if odd:
        raise InputError(f"{path}: storage file {odd[0]} is not a regular file (a pipe or a "
                         "device?)")
    missing = [str(f.name) for f in files if not f.exists()]
    if missing:
        raise InputError(f"{path}: storage files listed in metadata.yaml are missing: "
                         f"{', '.join(missing[:4])}")
    if storage not in ("sqlite3", "mcap"):
        raise InputError(f"{path}: storage '{storage}' is not supported (sqlite3, mcap)")
    if mode not in ("", "none", "file", "message"):
        raise InputError(f"{path}: compression mode '{mode}' is not supported")
    if mode in ("file", "message") and fmt != "zstd":
        raise InputError(f"{path}: compression format '{fmt}' is not supported (zstd)")
    for t in topics:
        try:
            name, count = t["topic_metadata"]["name"], int(t["message_count"])
        except (KeyError, TypeError, ValueError):
            continue
        if count < 0:
            src.notes.append(f"{meta}: message_count {count} on {name} is negative; ignored")
            continue
        src.claimed[name] = count
    if mode == "file":
        zstd = _zstd()
        src._tmp = tempfile.TemporaryDirectory(prefix=f"{TMP_PREFIX}{os.getpid()}-")
        plain = []
        for f in files:
            out = Path(src._tmp.name) / f.stem
            try:
                with open(f, "rb") as bio, zstd.open(bio, "rb") as zin, open(out, "wb") as fo:
                    copy_bounded(zin, fo, f, src._tmp.name)
            except InputError:
                raise
            except Exception as err:
                raise InputError(f"{f}: cannot decompress ({one_line(err, 80)})") from None
            plain.append(out)
        files = plain
    src._compressed_messages = mode == "message"
    _open_storages(src, files, storage)
    if src._tmp is not None:
        # the storages hold the files open: unlinked now, their space is freed when this
        # process ends however it ends (kill -9 included), not left in $TMPDIR
        src._tmp.cleanup()
        src._tmp = None


def _open_storages(src: BagSource, files: list[Path], kind: str) -> None:
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

    from .salvage import SalvageMcapReader

    plugin = SalvageMcapReader if kind == "mcap" else Sqlite3Reader
    for k, f in enumerate(files):
        cut = sqlite_prefix(f) if kind == "sqlite3" else None
        st = plugin(cut[0] if cut else f)
        try:
            st.open()
        except Exception as err:
            raise InputError(f"{f}: cannot open {kind} storage ({describe_damage(err, f)})") \
                from None
        finally:
            if cut:  # open, so unlinked now: its space is freed when the process ends
                cut[0].unlink()
        src._storages.append(st)
        if cut and not src.damaged:
            later = len(files) - k - 1
            listed = sum(src.claimed.values())
            src.damaged = (f"{f.name} truncated at byte {cut[1]} of {cut[2]}: {cut[3]} "
                           + (f"of {listed} listed " if listed else "")
                           + "messages read"
                           + (f"; {later} later file(s) read after it" if later else ""))
        src.notes += [f"{f}: {n}" for n in getattr(st, "notes", ())]
        if getattr(st, "cut_at", None) is None:
            continue
        what = st.why or "truncated"
        if not st.metadata.message_count:
            raise InputError(f"{f}: cannot open {kind} storage ({what} at byte {st.cut_at} of "
                             f"{st.size}, before its first whole message: nothing to read)")
        if not src.damaged:
            later = len(files) - k - 1
            whole = (f"cut at byte {st.size} inside the chunk at byte {st.cut_at}: its "
                     f"{st.salvaged} whole messages before the cut read, unchecked by CRC"
                     if st.salvaged else f"its records end at byte {st.cut_at} of {st.size}")
            src.damaged = ((f"{f.name} is truncated ({whole}; no summary)" if not st.why else
                            f"{f.name} is damaged ({st.why}; read up to byte {st.cut_at})")
                           + (f" and {later} later file(s) are read after it" if later else ""))
    _collect_topics(src, lambda c: getattr(c.ext, "serialization_format", "cdr") or "cdr")


def _open_ros1(src: BagSource, files: list[Path]) -> None:
    from .ros1bag import CachedReader

    for f in files:
        st = CachedReader(f)
        try:
            st.open()
        except Exception as err:
            raise InputError(f"{f}: cannot open ROS 1 bag ({describe_damage(err)})") from None
        src._storages.append(st)
        if st.cut_at is not None:
            if not st.indexes:
                raise InputError(f"{f}: cannot open ROS 1 bag (truncated at byte {st.cut_at} "
                                 f"of {st.size}, before its first whole chunk: nothing to read)")
            src.damaged = src.damaged or (
                f"{f.name} is truncated (its records end at byte {st.cut_at} of {st.size}, "
                "no index)")
    _collect_topics(src, lambda c: "ros1")
    src.claimed = {n: t.count for n, t in src.topics.items()}


def _collect_topics(src: BagSource, fmt_of) -> None:
    topics: dict[str, list] = {}
    for st in src._storages:
        for c in st.connections:
            topics.setdefault(c.topic, []).append(c)
    for name, conns in topics.items():
        types = {c.msgtype for c in conns}
        fmts = {fmt_of(c) for c in conns}
        src.topics[name] = TopicInfo(name, types.pop() if len(types) == 1 else
                                     " | ".join(sorted(types)), sum(c.msgcount for c in conns),
                                     fmts.pop() if len(fmts) == 1 else " | ".join(sorted(fmts)),
                                     tuple(conns))
    starts, ends = [], []
    for st in src._storages:
        try:
            if hasattr(st, "metadata"):
                starts.append(st.metadata.start_time)
                ends.append(st.metadata.end_time)
            else:
                starts.append(st.start_time)
                ends.append(st.end_time)
        except Exception:  # a storage without times (empty): nothing to add
            continue
    src.start_ns = min(starts, default=0)
    src.end_ns = max(ends, default=0)
    for name, t in src.topics.items():
        src.claimed.setdefault(name, t.count)
