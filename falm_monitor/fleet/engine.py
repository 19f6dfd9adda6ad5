"""Running one replay task per log: a local process pool, or a Dask cluster.

The task (:func:`replay_task`) is exactly :func:`falm_monitor.replay.replay_log`
on one log, writing that log's folder; it raises on failure. Both engines give
each log at most two attempts:

* **Local pool** (:func:`run_local`, ``--jobs``): a ``ProcessPoolExecutor``.
  A task that raises is retried once. A worker that dies (killed, out of
  memory, a crash in native code) breaks the pool: the tasks it was running
  are the ones that had started (each task records its start in the fleet's
  work folder) and are retried once, each alone in a fresh process so a log
  that kills its worker cannot take others with it; the tasks that had not
  started go back to a new pool, uncounted.
* **Dask** (:func:`run_dask`, ``--dask ADDRESS``): ``client.submit(...,
  retries=1)``: a task that raises is retried once by Dask; a lost worker's
  tasks are rescheduled on the others by the scheduler (up to its
  ``allowed-failures``, then ``KilledWorker``, reported).

Either way a log's outcome is its summary, or its one-line error after the
second failure; attempts are counted from the start records. A log refused for what
it is (an :class:`~falm_monitor.errors.InputError` or a ``ConfigError``: the log, its
topics, the configuration) gets the same answer every time: the task returns the
refusal (:class:`Refused`) instead of raising, and no engine tries it again.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path

from ..core.result import RunResult
from ..io import procs

LOST = ("the worker running it was lost twice (killed, out of memory, or a crash); "
        "replay it alone with falm replay to see why")


@dataclass(frozen=True)
class Task:
    """One log to replay: its position, path and results folder."""

    index: int
    log: str
    out: str


@dataclass
class Outcome:
    """What became of a task: a summary, or the error of its last attempt."""

    task: Task
    summary: RunResult | None = None
    error: str | None = None
    attempts: int = 0


def _mark(work: str, index: int) -> None:
    """Record an attempt's start (one line per attempt, shared by every engine)."""
    with open(Path(work) / f"{index}.start", "a", encoding="utf-8") as fh:
        fh.write(f"{os.getpid()}\n")


def attempts_of(work: str, index: int) -> int:
    """How many attempts of task ``index`` started."""
    try:
        return len((Path(work) / f"{index}.start").read_text().splitlines())
    except FileNotFoundError:
        return 0


@dataclass(frozen=True)
class Refused:
    """A log refused for what it is: the same input gives the same line, never retried."""

    error: str


def replay_task(task: Task, config, explicit: frozenset, write_bag: bool, work: str
                ) -> RunResult | Refused:
    """Replay one log into its folder (the worker's whole job); return its result.

    A refusal of the input (bad log, topics, configuration) is returned as
    :class:`Refused`, so neither engine retries it.

    Raises:
        Exception: any other failure of :func:`~falm_monitor.replay.replay_log` (an
            output error, a crash): retried once.
    """
    import resource

    from ..config import ConfigError
    from ..errors import InputError
    from ..replay import replay_log

    _mark(work, task.index)
    try:
        s = replay_log(Path(task.log), config, Path(task.out), explicit=explicit,
                       write_bag=write_bag, overwrite=True)
    except (InputError, ConfigError) as err:
        return Refused(one_line(err))
    # for the caller only (summary.json is already written): the worker's peak memory
    return replace(s, worker_peak_rss_kb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _outcome(t: Task, result: RunResult | Refused | None, error: str | None,
             attempts: int) -> Outcome:
    """Return a task's outcome from what it returned (a result, a refusal) or its error."""
    if isinstance(result, Refused):
        return Outcome(t, None, result.error, attempts)
    return Outcome(t, result, error, attempts)


def one_line(err: BaseException) -> str:
    """Return an exception as one line: a FalmError's message, else type and message."""
    from ..errors import FalmError

    text = str(err) if isinstance(err, FalmError) else f"{type(err).__name__}: {err}"
    return " ".join(text.split()) or type(err).__name__


def _context():
    """Return the spawn context.

    Not the forkserver, though its workers start faster: its listening socket lives in
    a ``$TMPDIR/pymp-*`` folder that only the command removes, so a fleet killed with
    SIGKILL left it behind; a spawned pool talks over pipes and leaves nothing there.
    """
    return procs.spawn_context()


def _watch_fleet() -> None:
    """Make a pool worker end with the fleet that started it, even by kill -9.

    Every worker already dies with its own parent (:func:`~falm_monitor.io.procs.guard`,
    run first by :func:`~falm_monitor.io.procs.pool`). With the forkserver that parent
    is the server, which exits only once no process holds its "alive" pipe, and every
    worker holds it: so a worker also watches the fleet process itself
    (multiprocessing's parent sentinel, ready when it is gone, already ready if it died
    before this ran) and ends then; the forkserver and the resource tracker follow.
    """
    import threading
    from multiprocessing.connection import wait as wait_ready

    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:
        return

    def watch() -> None:
        wait_ready([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="falm-fleet-parent", daemon=True).start()


def run_local(tasks: list[Task], jobs: int, args: tuple, done: Callable[[Outcome], None]
              ) -> list[Outcome]:
    """Run the tasks on a local pool of ``jobs`` processes (module docstring).

    ``args`` = (config, explicit, write_bag, work); ``done`` is called with each
    final outcome.
    """
    work = args[-1]
    ctx = _context()
    outcomes: dict[int, Outcome] = {}
    todo = list(tasks)
    retry: list[Task] = []
    barren = 0  # pools in a row that broke before any task started
    while todo:
        started_before = sum(attempts_of(work, t.index) for t in todo)
        made_before, retry_before = len(outcomes), len(retry)
        with procs.pool(min(jobs, len(todo)), ctx, _watch_fleet) as pool:
            futs = {}
            for t in todo:
                try:
                    futs[pool.submit(replay_task, t, *args)] = t
                except BrokenProcessPool:  # broke while submitting: the rest waits
                    break
            left = [t for t in todo if t not in futs.values()]
            todo = []
            pending = set(futs)
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    t = futs[fut]
                    err = fut.exception()
                    if err is None:
                        outcomes[t.index] = _outcome(t, fut.result(), None,
                                                     attempts_of(work, t.index))
                        done(outcomes[t.index])
                    elif isinstance(err, BrokenProcessPool):
                        if attempts_of(work, t.index):  # it was running: lost with the worker
                            retry.append(t)
                        else:  # never started: a new pool takes it
                            todo.append(t)
                    else:
                        retry.append(t)
            todo += left
        progress = (sum(attempts_of(work, t.index) for t in todo) > started_before
                    or len(outcomes) > made_before or len(retry) > retry_before)
        barren = 0 if progress else barren + 1
        if todo and barren >= 2:
            from ..errors import FalmError

            raise FalmError("the local worker processes die before they start a task "
                            "(twice); run with --jobs 1 to see why")
    for t in retry:  # each alone: a log that kills its worker hurts no other
        with procs.pool(1, ctx, _watch_fleet) as pool:  # guarded like the first pools
            fut = pool.submit(replay_task, t, *args)
            err = fut.exception()
        n = attempts_of(work, t.index)
        if err is None:
            outcomes[t.index] = _outcome(t, fut.result(), None, n)
        else:
            msg = LOST if isinstance(err, BrokenProcessPool) else one_line(err)
            outcomes[t.index] = Outcome(t, None, msg, n)
        done(outcomes[t.index])
    return [outcomes[t.index] for t in tasks]


#: a Dask cluster with no worker for this long fails the logs still pending (s)
DASK_IDLE_S = 60.0
NO_WORKERS = ("not run: the Dask cluster had no worker for {:.0f} s (all lost?); start "
              "workers, or replay on this machine with --jobs")
NO_SCHEDULER = "not run: the Dask scheduler was lost ({}); restart it and run the fleet again"


def run_dask(tasks: list[Task], client, args: tuple, done: Callable[[Outcome], None],
             idle_s: float | None = None) -> list[Outcome]:
    """Run the tasks on a Dask cluster through ``client`` (module docstring).

    The cluster is watched while tasks are pending: with no worker for ``idle_s``
    (:data:`DASK_IDLE_S`), or once the scheduler cannot be reached, every pending
    log fails with one line (the scheduler would hold its tasks forever), and
    distributed's own logging of the lost connections is kept off the terminal.
    """
    import logging
    import time

    from distributed import wait as dask_wait

    idle_s = DASK_IDLE_S if idle_s is None else idle_s
    work = args[-1]
    loggers = [logging.getLogger(n) for n in ("distributed", "tornado")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:  # a lost worker or scheduler is our one line, not 58 of theirs
        lg.setLevel(logging.CRITICAL)
    outcomes: dict[int, Outcome] = {}

    def record(t: Task, summary, error) -> None:
        outcomes[t.index] = _outcome(t, summary, error, attempts_of(work, t.index))
        done(outcomes[t.index])

    try:
        futs = {client.submit(replay_task, t, *args, pure=False, retries=1): t for t in tasks}
        pending, idle_from = set(futs), None
        while pending:
            why = ""
            try:
                finished, left = dask_wait(list(pending), timeout=min(5.0, idle_s / 2),
                                           return_when="FIRST_COMPLETED")
            except TimeoutError:
                finished, left = set(), pending
            except Exception as err:  # the connection to the scheduler
                finished, left, why = set(), pending, NO_SCHEDULER.format(one_line(err))
            pending = set(left)
            for fut in finished:
                try:
                    record(futs[fut], fut.result(), None)
                except Exception as err:  # every failure is that log's outcome
                    record(futs[fut], None, LOST if type(err).__name__ == "KilledWorker"
                           else one_line(err))
            if pending and not finished and not why:
                try:
                    workers = len(client.scheduler_info().get("workers", {}))
                except Exception as err:
                    why = NO_SCHEDULER.format(one_line(err))
                else:
                    idle_from = None if workers else (idle_from or time.monotonic())
                    if idle_from is not None and time.monotonic() - idle_from >= idle_s:
                        why = NO_WORKERS.format(idle_s)
            if why:
                for fut in sorted(pending, key=lambda f: futs[f].index):
                    record(futs[fut], None, why)
                try:
                    client.cancel(list(pending))
                except Exception:  # the scheduler may be gone
                    pass
                pending = set()
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
    return [outcomes[t.index] for t in tasks]


def dask_client(address: str):
    """Connect to a Dask scheduler; a missing install is a one-line error with the fix.

    Raises:
        InputError: distributed is not installed, or the scheduler cannot be reached.
    """
    from ..errors import InputError

    try:
        from distributed import Client
    except ImportError:
        raise InputError("--dask needs dask.distributed: pip install 'falm_monitor[fleet]' "
                         "(or apt install python3-distributed), on the workers too") from None
    try:
        return Client(address, timeout="5s")
    except (OSError, TimeoutError) as err:
        raise InputError(f"--dask {address}: cannot reach the scheduler ({one_line(err)})"
                         ) from None
    except (ValueError, TypeError) as err:  # distributed's parse of the address
        raise InputError(f"--dask {address}: not a scheduler address ({one_line(err)}); "
                         "give tcp://HOST:PORT or 'local'") from None
