"""``falm fleet``: replay many logs in parallel (local processes or Dask), one fleet report.

Writes into ``--out``: ``logs/<name>/`` per log exactly as ``falm replay``
writes it (``name``: the log's path below the common folder, ``/`` as
``__``), ``fleet.csv`` (and ``fleet.parquet`` with pyarrow), ``fleet.json``
and ``fleet.html``. The folder is swapped in whole at the end: a stopped fleet
leaves the previous results as they were.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
from pathlib import Path

from ..errors import ExitCode, InputError, escaped
from ..io import procs
from ..io.results.outputs import RunOutput, sweep_stale
from ..io.results.summary import write_junit, write_set_summary
from ..options import HelpFormatter, add_config_arguments, add_output_arguments, config_of
from . import report
from .engine import Outcome, Task, dask_client, run_dask, run_local
from .sources import discover, out_names


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = HelpFormatter
    p.epilog = ("exit codes: 0 every log replayed, complete; 1 an alarm and --fail-on-alarm; "
                "2 a log failed twice (the others are replayed and reported) or bad usage; "
                "3 a log was damaged part-way. Dask workers need falm_monitor installed and "
                "the logs and --out on a filesystem they share.")
    p.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="logs (bag folders, .mcap, .db3, .bag, .ulg files), folders to search, "
                        "or glob patterns ('**' recursive)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="local worker processes")
    p.add_argument("--dask", metavar="ADDRESS",
                   help="run on a dask.distributed scheduler (tcp://host:8786), or 'local' for "
                        "a LocalCluster of --jobs worker processes, instead of the local pool")
    add_config_arguments(p)
    p.add_argument("--out", type=Path, default=Path("falm-fleet"), help="output folder")
    add_output_arguments(p)


def run_fleet(sources: list, config, explicit: frozenset, out: Path, *, jobs: int = 1,
              dask=None, overwrite: bool = False, write_bag: bool = False,
              progress: bool = False) -> tuple[list[Outcome], dict[int, str]]:
    """Replay the logs of ``sources`` into ``out``; return the outcomes and folder names.

    ``dask``: None (local pool of ``jobs``), a ``distributed.Client``, or an
    address (connected here, before ``out`` is touched, and closed after).
    Writes the per-log folders and the fleet files (module docstring).

    Raises:
        InputError: no log in the sources, or a Dask scheduler that cannot be reached.
        OutputError: ``out`` cannot be used.
    """
    skipped: list = []
    logs = discover(sources, skipped)
    if skipped:
        what = ", ".join(f"{p.name} ({why})" for p, why in skipped[:4])
        print(f"falm fleet: skipped {len(skipped)} folder(s): {what}"
              + (" ..." if len(skipped) > 4 else "") + "; name one as a source to replay it",
              file=sys.stderr)
    names = out_names(logs)
    client = dask_client(dask) if isinstance(dask, str) else dask
    try:
        with RunOutput(out, overwrite) as run:
            outcomes = _replay_all(run.path, logs, names, client, config, explicit, jobs,
                                   write_bag, progress)
            run.commit()
    finally:
        if isinstance(dask, str):
            with contextlib.suppress(Exception):  # a lost scheduler: the logs already say so
                client.close()
    return outcomes, dict(enumerate(names))


def _replay_all(path: Path, logs: list[Path], names: list[str], client, config,
                explicit: frozenset, jobs: int, write_bag: bool, progress: bool
                ) -> list[Outcome]:
    """Run every task into ``path`` (the run's folder) and write the fleet files."""
    work = path / ".falm-fleet"
    work.mkdir()
    tasks = [Task(i, str(log), str(path / "logs" / name))
             for i, (log, name) in enumerate(zip(logs, names))]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), unit="log", file=sys.stderr, desc="fleet")

    def done(_o: Outcome) -> None:
        if bar is not None:
            bar.update(1)

    args = (config, explicit, write_bag, str(work))
    try:
        if client is None:
            outcomes = run_local(tasks, jobs, args, done)
        else:
            outcomes = run_dask(tasks, client, args, done)
    finally:
        if bar is not None:
            bar.close()
    shutil.rmtree(work)
    sweep_stale(path / "logs")  # what workers killed part-way left (their PIDs are gone)
    horizon = config.estimator.horizon_s
    idx = dict(enumerate(names))
    head, body = report.rows(outcomes, idx, horizon)
    report.write_table(path, head, body)
    report.write_json(path, outcomes, idx, horizon)
    report.write_html(path, outcomes, idx, horizon)
    write_set_summary(path / "summary.json", "fleet", [
        (o.task.log, f"logs/{idx[o.task.index]}", o.summary, o.error) for o in outcomes])
    return outcomes


def _attempts(n: int) -> str:
    # a refusal of the input is tried once: the same log gives the same answer
    return "not retried" if n == 1 else f"{n} attempts"


def _local_cluster(jobs: int):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--dask local needs dask.distributed: pip install "
                         "'falm_monitor[fleet]'") from None
    # the workers' scratch space in a folder of this run, removed with it (dask's default,
    # $TMPDIR/dask-scratch-space, is left behind by every run)
    scratch = procs.private_tmp("falm-dask-")
    procs.safe_children()  # the nannies and workers it spawns skip the working folder
    cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                           dashboard_address=None, local_directory=str(scratch))
    return cluster, Client(cluster), scratch


def run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise InputError("--jobs must be at least 1")
    config, explicit = config_of(args)
    cluster = client = scratch = None
    dask = args.dask
    if dask == "local":
        cluster, client, scratch = _local_cluster(args.jobs)
        dask = client
    try:
        outcomes, names = run_fleet(args.sources, config, explicit, args.out, jobs=args.jobs,
                                    dask=dask, overwrite=args.overwrite,
                                    write_bag=args.write_bag,
                                    progress=not args.quiet and sys.stderr.isatty())
    finally:
        if client is not None:
            with contextlib.suppress(Exception):  # a lost cluster: the logs already say so
                client.close()
                cluster.close()
            shutil.rmtree(scratch, ignore_errors=True)
    results = [(o.task.log, o.summary, o.error) for o in outcomes]
    if args.junit:
        write_junit(args.junit, results)
    failed = [o for o in outcomes if o.summary is None]
    partial = [o for o in outcomes if o.summary is not None and not o.summary.complete]
    for o in failed:
        print(escaped(f"falm: error: {o.task.log}: {o.error} ({_attempts(o.attempts)})"),
              file=sys.stderr)
    for o in partial:
        print(f"falm: warning: {o.task.log}: incomplete: {o.summary.incomplete_reason}",
              file=sys.stderr)
    alarmed = [o for o in outcomes if o.summary is not None and o.summary.alarm]
    if not args.quiet:
        print(f"{len(outcomes)} logs: {len(outcomes) - len(failed) - len(partial)} replayed, "
              f"{len(partial)} incomplete, {len(failed)} failed; {len(alarmed)} alarmed")
    print(f"fleet: {args.out}/fleet.html, fleet.csv, fleet.json, logs/")
    if failed:
        return ExitCode.ERROR
    if partial:
        return ExitCode.INCOMPLETE
    if args.fail_on_alarm and alarmed:
        return ExitCode.ALARM
    return ExitCode.OK
