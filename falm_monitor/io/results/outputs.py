"""Result files of a replay, written so that nothing partial ever looks complete.

* :class:`RunOutput`: a run's folder is written as a set, in a fresh temporary
  sibling (so nothing planted in the old folder is followed), then swapped in
  with two renames; a run that fails leaves only a ``summary.json`` saying
  ``"status": "failed"`` and why, never an older run's results. A non-empty
  folder is replaced only with ``overwrite``.
* :class:`CsvSink`: ``indicators.csv``; on long bags a second process formats
  the rows (formatting costs about as much as reading the message), fed through a
  pipe the replay alone writes; it dies with the replay however the replay ends
  (:mod:`.procs`: the parent-death signal set before it imports anything, and end
  of file on its pipe), and a write error in it (a full disk) stops the replay at
  the next block.
* :class:`OutputBag`: an mcap bag of the node's output topics.
* :func:`write_text_atomic`: any other file (JUnit, fleet tables).
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import tempfile
import time
from contextlib import suppress
from pathlib import Path
from types import TracebackType

import numpy as np

from ...core.status import INDICATOR_LABELS
from ...errors import OutputError, check_terminated
from ...estimator.records import INDICATORS
from ..procs import spawn_child
from .csvwriter import END, HEADER, frame, os_problem, rows_text

#: indicators.csv's columns: the labels of the node's falm/indicators topic
CSV_COLUMNS = INDICATOR_LABELS


def write_text_atomic(path: Path, text: str) -> None:
    """Write a file by a temporary name and a rename, so it is whole or absent.

    Raises:
        OutputError: the path is a folder, or the OS refuses (one line).
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path} is a folder; give a file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        # a file name that is not UTF-8 (its bytes kept as surrogates) is written
        # escaped ('\\udcff'), never a UnicodeEncodeError that loses every result
        with os.fdopen(fd, "w", encoding="utf-8", errors="backslashreplace") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as err:
        with suppress(OSError, UnboundLocalError):
            os.unlink(tmp)
        raise OutputError(f"cannot write {path}: {os_problem(err)}") from None


RUN_MARK = ".falm-run"  # in every run folder: --overwrite replaces only folders that have it
_MARK_TEXT = "results of `falm replay`; --overwrite may replace this folder\n"


def _remove(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)


def _manifest(folder: Path) -> set[str] | None:
    """Return the names a falm run wrote into ``folder`` (None: its mark lists none)."""
    try:
        text = (folder / RUN_MARK).read_text(encoding="utf-8")
    except OSError:
        return None
    names = [ln[2:] for ln in text.splitlines() if ln.startswith("- ")]
    return set(names) if names else None


def _identity(path: Path) -> tuple[int, int] | None:
    """Return what ``path`` is now (device, inode; None when absent), to see a change."""
    try:
        st = os.lstat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


#: a run's temporary siblings: .NAME.part-PID-xxxx (results being written) and
#: .NAME.old-PID-xxxx (the folder it replaces, while it is removed)
_TEMP_KINDS = ("part", "old")


def sweep_stale(folder: Path, name: str | None = None) -> int:
    """Remove the temporary siblings a run killed part-way left in ``folder``.

    Only those whose process is gone (the PID in the name), and with ``name`` only
    those of that result folder (a run looks at its own: a fleet's thousands of
    per-log folders are not listed once per log); returns how many.
    """
    n = 0
    try:
        entries = ([q for k in _TEMP_KINDS
                    for q in Path(folder).glob(f".{glob.escape(name)}.{k}-*")]
                   if name is not None else list(Path(folder).iterdir()))
    except OSError:
        return 0
    for p in entries:
        name = p.name
        if not name.startswith("."):
            continue
        for kind in _TEMP_KINDS:
            tag = f".{kind}-"
            if tag not in name:
                continue
            pid = name.rsplit(tag, 1)[1].split("-", 1)[0]
            if not pid.isdigit() or int(pid) == os.getpid():
                continue
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                with suppress(OSError):
                    _remove(p)
                    n += 1
            except OSError:  # alive under another user: not ours
                pass
    return n


def _temp_dir(final: Path, kind: str) -> Path:
    return Path(tempfile.mkdtemp(prefix=f".{final.name}.{kind}-{os.getpid()}-",
                                 dir=final.parent))


def _only_a_failure(folder: Path) -> bool:
    """Whether ``folder`` holds just a failed run's marker (no results to protect)."""
    names = {p.name for p in folder.iterdir()}
    if names != {RUN_MARK, "summary.json"}:
        return False
    try:
        return json.loads((folder / "summary.json").read_text(encoding="utf-8")).get(
            "status") == "failed"
    except (OSError, ValueError, AttributeError):
        return False


class RunOutput:
    """One run's result folder (module docstring); use as a context manager.

    Args:
        final: where the results end up.
        overwrite: replace a non-empty ``final``.

    Raises:
        OutputError: ``final`` is a file, is not empty without ``overwrite``, or
            cannot be created (one line, naming it).
    """

    def __init__(self, final: Path, overwrite: bool = False) -> None:
        self.given = Path(final)
        self.final = Path(os.path.abspath(final))  # '.', 'a/..': a name to swap
        self.overwrite = overwrite
        self.path: Path | None = None
        self.done = False
        self._seen: tuple[int, int] | None = None

    def __enter__(self) -> RunOutput:
        f = self.final
        here = Path(os.getcwd())
        if f == here or f in here.parents:
            raise OutputError(f"output folder {self.given} is the folder you are in (or holds "
                              "it): give a new folder, e.g. --out results")
        if f.is_symlink() or (f.exists() and not f.is_dir()):
            raise OutputError(f"output {f} exists and is not a folder; give a folder")
        if f.is_dir() and any(f.iterdir()):
            if not self.overwrite and not _only_a_failure(f):
                raise OutputError(f"output folder {f} is not empty: give --overwrite to "
                                  "replace its results, or another --out")
            if not (f / RUN_MARK).is_file():
                raise OutputError(f"output folder {f} holds files that are not the results "
                                  "of a falm run: refusing to replace it; give another --out")
            wrote = _manifest(f)
            foreign = sorted({p.name for p in f.iterdir()} - (wrote or set()) - {RUN_MARK}
                             ) if wrote is not None else []
            if foreign:
                raise OutputError(f"output folder {f} holds files no falm run wrote there "
                                  f"({', '.join(foreign[:3])}): move them, or give another "
                                  "--out")
        try:
            f.parent.mkdir(parents=True, exist_ok=True)
            sweep_stale(f.parent, f.name)
            self.path = _temp_dir(f, "part")
            (self.path / RUN_MARK).write_text(_MARK_TEXT, encoding="utf-8")
            # until this run commits, ``final`` says it failed: a run killed with SIGKILL
            # (no handler runs) leaves that, never an older run's results looking current
            self._write_marker({"status": "failed", "complete": False, "error": (
                f"the run started at {time.strftime('%Y-%m-%d %H:%M:%S')} (pid "
                f"{os.getpid()}) did not finish: it was killed, or it is still running")})
            self._seen = _identity(f)
        except OSError as err:
            if self.path is not None:
                with suppress(OSError):
                    _remove(self.path)
            raise OutputError(f"cannot create output folder {f}: {os_problem(err)}") from None
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if not self.done:
            self.fail(str(exc) if exc is not None else "the run stopped before its results "
                      "were complete", getattr(exc, "details", None))

    def commit(self) -> None:
        """Swap the finished folder in place of ``final``.

        Refused when ``final`` changed since this run began (another run wrote it
        meanwhile) and ``overwrite`` was not given: never one run's results
        silently replaced by another's.
        """
        # a SIGTERM whose exception a finaliser dropped still ends the run here: the
        # results of a terminated run are never committed
        check_terminated()
        if self._taken():
            raise OutputError(f"output folder {self.final} was written by another run while "
                              "this one ran; give each run its own --out (or --overwrite)")
        try:
            names = sorted(p.name for p in self.path.iterdir() if p.name != RUN_MARK)
            (self.path / RUN_MARK).write_text(
                _MARK_TEXT + "".join(f"- {n}\n" for n in names), encoding="utf-8")
            self._swap(self.path)
        except OSError as err:
            raise OutputError(f"cannot move the results into {self.final}: "
                              f"{os_problem(err)}") from None
        self.done = True

    def _taken(self) -> bool:
        """Whether another run wrote ``final`` since this one began (without overwrite)."""
        return not self.overwrite and _identity(self.final) != self._seen and not (
            self.final.is_dir() and _only_a_failure(self.final))

    def _swap(self, new: Path) -> None:
        f = self.final
        old = None
        if f.exists() or f.is_symlink():
            old = _temp_dir(f, "old")
            os.rmdir(old)
            os.rename(f, old)
        os.rename(new, f)
        if old is not None:
            _remove(old)

    def fail(self, message: str, details: dict | None = None) -> None:
        """Leave ``final`` holding only a summary.json that says the run failed, and why.

        ``details`` (what was counted before the failure: messages, rejections by
        reason) is kept in it. A folder that is not a falm run's (refused in
        ``__enter__``) is never touched.
        """
        self.done = True
        if self.path is None:
            return
        with suppress(OSError):
            _remove(self.path)
        if self._taken():  # another run's results are there now: not ours to mark
            return
        marker = {**(details or {}), "status": "failed", "complete": False, "error": message}
        try:
            self._write_marker(marker)
        except OSError:
            # cannot even write the marker (a full disk): at least leave no old result
            with suppress(OSError):
                if self.final.exists() or self.final.is_symlink():
                    _remove(self.final)

    def _write_marker(self, marker: dict) -> None:
        """Swap a folder holding only ``marker`` as summary.json in place of ``final``."""
        tmp = _temp_dir(self.final, "part")
        try:
            (tmp / RUN_MARK).write_text(_MARK_TEXT, encoding="utf-8")
            (tmp / "summary.json").write_text(json.dumps(marker, indent=2, default=str) + "\n",
                                              encoding="utf-8")
            self._swap(tmp)
        except OSError:
            with suppress(OSError):
                _remove(tmp)
            raise


# -- indicators.csv --------------------------------------------------------------------
#: each column's format, from the indicator table: t with 17 digits (it round-trips),
#: floats with 12, flags as 0/1
CSV_FORMATS: tuple[str, ...] = ("%.17g", *("%d" if s.flag else "%.12g" for s in INDICATORS))


def csv_text(block: np.ndarray) -> str:
    """CSV rows of a block of :data:`CSV_COLUMNS` (formats: :data:`CSV_FORMATS`)."""
    return rows_text(block, CSV_FORMATS)


class CsvSink:
    """``indicators.csv`` (header, then a row per sample); a context manager.

    Args:
        path: the file.
        parallel: format rows in a second process (long bags): :mod:`.csvwriter`,
            fed through its standard input, started by
            :func:`~falm_monitor.io.procs.spawn_child` so it dies with the replay.

    Raises:
        OutputError: a write fails (a full disk says so); when the writer process
            writes, at the next block after it stopped.
    """

    def __init__(self, path: Path, parallel: bool) -> None:
        self.path = Path(path)
        self._proc: subprocess.Popen | None = None
        self._fh = None
        self._parallel = parallel

    def __enter__(self) -> CsvSink:
        try:
            self.path.write_text(",".join(CSV_COLUMNS) + "\n", encoding="ascii")
            if not self._parallel:
                self._fh = open(self.path, "a", encoding="ascii", newline="")
                return self
            self._proc = spawn_child("falm_monitor.io.results.csvwriter",
                                     [str(self.path), ",".join(CSV_FORMATS)],
                                     stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        except OSError as err:
            raise OutputError(f"cannot write {self.path}: {os_problem(err)}") from None
        return self

    def _end_worker(self) -> str | None:
        """Close the writer's pipe and wait for it; None if it finished, else its line."""
        proc, self._proc = self._proc, None
        with suppress(OSError):
            proc.stdin.close()
        try:
            why = proc.stderr.read().decode("ascii", "replace").strip()
            proc.wait()
        finally:
            proc.stderr.close()
        if proc.returncode == 0:
            return None
        return why.splitlines()[-1] if why else f"the writer process exited with {proc.returncode}"

    def write(self, block: np.ndarray) -> None:
        if not len(block):
            return
        if self._proc is None:
            try:
                self._fh.write(csv_text(block))
            except OSError as err:
                raise OutputError(f"cannot write {self.path}: {os_problem(err)}") from None
            return
        if block.ndim != 2 or block.shape[1] != len(CSV_FORMATS):  # the child: too late
            raise ValueError(f"{block.shape[-1]} columns, the indicator table has "
                             f"{len(CSV_FORMATS)}")
        try:
            self._proc.stdin.write(frame(block))
        except OSError:  # a broken pipe: the writer stopped, its stderr says why
            why = self._end_worker() or "the writer process stopped"
            raise OutputError(f"cannot write {self.path}: {why}") from None

    def close(self) -> None:
        """Finish the file; raises OutputError if any write failed."""
        if self._proc is not None:
            try:
                self._proc.stdin.write(HEADER.pack(END, 0))
                self._proc.stdin.flush()
            except OSError:
                pass
            why = self._end_worker()
            if why is not None:
                raise OutputError(f"cannot write {self.path}: {why}")
        if self._fh is not None:
            fh, self._fh = self._fh, None
            try:
                fh.close()
            except OSError as err:
                raise OutputError(f"cannot write {self.path}: {os_problem(err)}") from None

    def abort(self) -> None:
        """Stop without finishing (the run failed): no process is left behind."""
        if self._proc is not None:
            proc, self._proc = self._proc, None
            proc.kill()
            proc.wait()
            for pipe in (proc.stdin, proc.stderr):
                with suppress(OSError):
                    pipe.close()
        if self._fh is not None:
            with suppress(OSError):
                self._fh.close()
            self._fh = None

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def out_names(logs: list[Path]) -> list[str]:
    """One folder name per log: its path below the logs' common folder, '/' as '__'.

    The rule of every command that writes several logs' results (``falm replay A B``,
    ``falm fleet``): distinct names, never '.', '..' or hidden; a name already taken
    (a log named like another's numbered name) takes the next free number.
    """
    if not logs:
        return []
    full = [p.resolve() for p in logs]
    parents = [q.parent for q in full]
    common = Path(*Path(parents[0]).parts)
    for q in parents[1:]:
        while common not in (q, *q.parents):
            common = common.parent
    names, seen = [], set()
    for q in full:
        rel = q.relative_to(common)
        name = "__".join(rel.parts) or q.name
        name = name.lstrip(".") or "log"
        base, k = name, 1
        while name in seen:
            k += 1
            name = f"{base}-{k}"
        seen.add(name)
        names.append(name)
    return names
