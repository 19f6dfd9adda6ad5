"""Which logs a fleet run replays, and where each one's results go.

Rules (stated once, tested in ``test/test_fleet.py``):

* A source that is a file is one log (.bag, .mcap, .db3, .ulg, or any file the
  replay recognises by its first bytes).
* A folder with a ``metadata.yaml`` is one rosbag2 bag.
* Any other folder is searched: each log file in it and each bag folder below
  it is one log. (A split mcap bag without metadata is several files here;
  ``falm replay FOLDER`` reads such a folder as one bag.)
* A source with ``*``, ``?`` or ``[`` that is not an existing path is a glob
  (``**`` recursive), expanded by the same rules; a file it matches inside a
  rosbag2 folder is that bag (``'DIR/**'`` matches a bag's folder and its storage
  files: one log, and a split bag is one log, not one per file).
* A source that is none of these is an error naming it; a log found twice is
  replayed once. Logs are replayed and reported in sorted path order.
* A search skips hidden entries (a name starting with '.') and the result folders
  of falm runs (they hold ``.falm-run``: a fleet's --out inside its sources, with
  ``--write-bag``, must not replay its own output bags); every folder skipped is
  listed (``skipped``), and a source named explicitly is never skipped.
"""

from __future__ import annotations

import glob
from pathlib import Path

from ..errors import InputError
from ..io.logs.formats import sniff
from ..io.results.outputs import (  # out_names: the one naming rule, shared with replay
    RUN_MARK,
    out_names,
)

__all__ = ["LOG_SUFFIXES", "discover", "out_names"]

LOG_SUFFIXES = (".bag", ".mcap", ".db3", ".ulg")


def _is_log_file(p: Path) -> bool:
    return p.is_file() and (p.suffix.lower() in LOG_SUFFIXES or sniff(p) is not None)


def _search(folder: Path, skipped: list[tuple[Path, str]]) -> list[Path]:
    if (folder / "metadata.yaml").is_file():
        return [folder]
    found = []
    for child in sorted(folder.iterdir()):
        if child.name.startswith("."):
            if child.is_dir() or _is_log_file(child):
                skipped.append((child, "hidden"))
            continue
        if child.is_dir() and (child / RUN_MARK).exists():
            skipped.append((child, "a falm result folder"))
            continue
        if child.is_dir():
            found += _search(child, skipped)
        elif child.suffix.lower() in LOG_SUFFIXES and _is_log_file(child):
            found.append(child)
    return found


def discover(sources: list[str | Path], skipped: list[tuple[Path, str]] | None = None
             ) -> list[Path]:
    """Return the logs the sources name (module docstring), sorted, each once.

    ``skipped`` (if given) receives (path, why) of each folder a search passed over.

    Raises:
        InputError: a source that does not exist (and matches nothing as a glob),
            or sources that hold no log at all.
    """
    logs: set[Path] = set()
    skipped = skipped if skipped is not None else []
    for src in sources:
        p = Path(src)
        if p.is_dir():
            logs.update(_search(p, skipped))
        elif p.exists():
            if not _is_log_file(p):
                raise InputError(f"{p}: not a log (rosbag2, ROS 1 bag, mcap, db3 or ULog)")
            logs.add(p)
        elif any(c in str(src) for c in "*?["):
            hits = [Path(h) for h in sorted(glob.glob(str(src), recursive=True))]
            for h in hits:
                if h.is_dir():
                    logs.update(_search(h, skipped))
                elif (h.parent / "metadata.yaml").is_file():
                    logs.add(h.parent)  # a storage file of a bag: the bag, once
                elif _is_log_file(h):
                    logs.add(h)
            if not hits:
                raise InputError(f"{src}: the pattern matches nothing")
        else:
            raise InputError(f"{src}: no such file or folder")
    if not logs:
        raise InputError("no log found in " + ", ".join(str(s) for s in sources))
    return sorted({p.resolve(): p for p in logs}.values(), key=lambda q: str(q.resolve()))
