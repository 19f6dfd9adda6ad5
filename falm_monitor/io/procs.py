"""Worker processes that never outlive the command that started them.

The one rule every command's workers follow (the replay's CSV writer, the fleet's
pools, the campaign's, validate-mc's): a worker asks Linux for SIGKILL when its parent
dies (``PR_SET_PDEATHSIG``) and *then* checks that its parent is still the one that
started it. The order closes the race a late guard leaves open: a parent killed
before the request is seen by the check (the worker was re-parented), one killed
after it is signalled by the kernel. Asking early is not enough on its own: a
spawned worker imports numpy and unpickles its arguments before it runs a line of
ours, and a ``kill -9`` in that half second left it orphaned, asleep on a pipe
whose other end it held itself.

:func:`guard` is that rule; :func:`pool` gives a ``ProcessPoolExecutor`` whose
workers run it first; :func:`spawn_child` starts a plain subprocess whose first
statements are the same rule, before it imports anything (the CSV writer). Workers
started this way hold no semaphore of their own, and once they are gone
multiprocessing's resource tracker and forkserver, which live only while some
process holds their pipes, end too. :func:`cap_jobs` bounds ``--jobs`` by the
processors this process may run on.

No child imports from the working folder. ``python -c`` puts the working folder first
on ``sys.path``, so a ``ctypes.py``, ``numpy.py`` or ``multiprocessing.py`` in the
folder a user runs ``falm`` from would run in the child: :func:`spawn_child`'s first
statement takes that entry out before any import, and :func:`spawn_context` (every
pool's context) makes multiprocessing start its workers, resource tracker and a Dask
LocalCluster's processes without it (:func:`safe_children`).
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

PR_SET_PDEATHSIG = 1
_SIGKILL = 9

#: the child's first statements (see :func:`spawn_child`): the working folder ('', which
#: ``-c`` puts first on sys.path) goes before any import; sys is built in and os already
#: loaded by site, so neither is looked up on the path
_BOOT = (
    "import sys\n"
    "while '' in sys.path:sys.path.remove('')\n"
    "import os\n"
    "try:\n"
    " import ctypes;ctypes.CDLL(None).prctl(1,9)\n"
    "except Exception:\n"
    " pass\n"
    "if os.getppid()!=int(sys.argv[1]):os._exit(70)\n"
    "sys.path.insert(0,sys.argv[2]);import importlib\n"
    "sys.exit(importlib.import_module(sys.argv[3]).main(sys.argv[4:]))\n"
)
#: the exit status of a worker whose parent was gone before it could guard itself
ORPHANED = 70


def guard(parent: int) -> None:
    """Die with ``parent``: SIGKILL when it dies, or exit now if it already has.

    Call it first in a worker, with the pid of the process that started it. Where
    Linux's parent-death signal is missing (another OS) only the check is made.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, _SIGKILL)
        except (OSError, AttributeError):  # no libc prctl here: the check still holds
            pass
    if os.getppid() != parent:
        os._exit(ORPHANED)


def cap_jobs(jobs: int) -> int:
    """``jobs`` bounded by the processors this process may use (at least 1)."""
    try:
        have = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        have = os.cpu_count() or 1
    return max(1, min(int(jobs), have))


def _init(parent: int, then, args: tuple) -> None:
    guard(parent)
    if then is not None:
        then(*args)


class GuardedPool(ProcessPoolExecutor):
    """A process pool that kills its workers when left by an exception.

    Ctrl-C, SIGTERM or a failure ends the workers at once instead of waiting for
    their tasks to finish.
    """

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            return super().__exit__(exc_type, exc, tb)
        for proc in list((getattr(self, "_processes", None) or {}).values()):
            try:
                proc.kill()
            except (OSError, AttributeError):
                pass
        self.shutdown(wait=True, cancel_futures=True)
        return False


def pool(jobs: int, context, initializer=None, initargs: tuple = ()) -> ProcessPoolExecutor:
    """Return a pool of ``jobs`` workers (capped) that each run :func:`guard` first.

    ``context`` is a multiprocessing context; with the forkserver a worker's parent
    is the server, which lives only while the command or a worker holds its pipe,
    so the guard is against the server and ``initializer`` may add a watch on the
    command itself (the fleet does).
    """
    if context.get_start_method() == "forkserver":
        # the server starts on first use; its pid is the workers' parent
        from multiprocessing import forkserver

        forkserver.ensure_running()
        parent = forkserver._forkserver._forkserver_pid  # no public accessor
    else:
        parent = os.getpid()
    return GuardedPool(max_workers=cap_jobs(jobs), mp_context=context,
                       initializer=_init, initargs=(parent, initializer, initargs))


def safe_children() -> None:
    """Make every Python child multiprocessing starts from here skip the working folder.

    A spawned worker (and the resource tracker) runs ``python -c ...`` with the flags
    of this interpreter: the working folder comes first on its ``sys.path`` while it
    imports multiprocessing, before the parent's ``sys.path`` is restored in it. From
    Python 3.11 ``PYTHONSAFEPATH`` (inherited by every child) leaves it out; on 3.10,
    which has no such setting, the children get ``-I`` (isolated: no working folder,
    no ``PYTHON*`` variables), and multiprocessing then gives each worker this
    process's ``sys.path``, so what it imports resolves as here.
    """
    os.environ["PYTHONSAFEPATH"] = "1"
    if sys.version_info >= (3, 11):
        return
    from multiprocessing import util

    flags = util._args_from_interpreter_flags  # what spawn and the tracker call
    if getattr(flags, "falm_isolated", False):
        return

    def isolated() -> list[str]:
        args = flags()
        return args if "-I" in args else ["-I", *args]

    isolated.falm_isolated = True  # type: ignore[attr-defined]
    util._args_from_interpreter_flags = isolated


def spawn_context():
    """Return the spawn context every pool of the package uses.

    Its children are kept from the working folder (:func:`safe_children`).
    """
    import multiprocessing

    safe_children()
    return multiprocessing.get_context("spawn")


def package_root() -> str:
    """Return the folder that holds the ``falm_monitor`` package (a child's import path)."""
    return str(Path(__file__).resolve().parents[2])


def spawn_child(module: str, args: list[str], **popen) -> subprocess.Popen:
    """Start ``python -c BOOT`` running ``module.main(args)``, guarded from its first line.

    The child sets the parent-death signal and checks its parent before it imports
    anything of ours; ``popen`` goes to :class:`subprocess.Popen` (pipes, cwd).
    Its exit status is ``main``'s return value, :data:`ORPHANED` if its parent was
    gone before the guard.
    """
    cmd = [sys.executable, "-c", _BOOT, str(os.getpid()), package_root(), module, *args]
    return subprocess.Popen(cmd, **popen)  # our own interpreter and module


def private_tmp(prefix: str) -> Path:
    """Return a new folder ``$TMPDIR/<prefix><pid>-*`` for this process's scratch files.

    The folders such a prefix left by processes that are gone (killed before their
    cleanup) are removed first (:func:`sweep_tmp`).
    """
    import tempfile

    sweep_tmp(prefix)
    return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-"))


def sweep_tmp(prefix: str) -> None:
    """Remove ``$TMPDIR/<prefix><pid>-*`` entries whose process is gone."""
    import shutil
    import tempfile

    for d in Path(tempfile.gettempdir()).glob(f"{prefix}*-*"):
        pid = d.name[len(prefix):].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            if d.is_dir():
                shutil.rmtree(d, ignore_errors=True)
            else:
                d.unlink(missing_ok=True)
        except OSError:  # alive, another user's: not ours to remove
            continue

