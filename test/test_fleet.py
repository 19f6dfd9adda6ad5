"""Fleet replay: discovery, outputs identical for any engine, fault isolation, lost workers."""

from __future__ import annotations

import contextlib
import csv
import glob
import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from proctools import alive, descendants

from falm_monitor.cli import main
from falm_monitor.config import EstimatorConfig, MonitorConfig
from falm_monitor.errors import InputError
from falm_monitor.fleet.cli import run_fleet
from falm_monitor.fleet.sources import discover, out_names
from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag

# the bags are 8 s long: a 2 s window
ARGS = ["--state-topic", "/s", "--reference-topic", "/r", "--components", "position", "--set",
        "window_s=2"]
CFG = MonitorConfig(state_topic="/s", reference_topic="/r", components=["position"],
                    estimator=EstimatorConfig(window_s=2.0))
EXPLICIT = frozenset({"state_topic", "reference_topic", "components", "window_s"})


def small_bag(path: Path, seed: int, n: int = 400, diverge: bool = False) -> Path:
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.arange(n) / 50.0
    tau = t - t[0]
    pos = np.stack([10 * tau, np.zeros(n), np.full(n, 5.0)], axis=1)
    vel = np.tile([10.0, 0.0, 0.0], (n, 1))
    st = pos + 0.05 * rng.standard_normal((n, 3))
    if diverge:
        st[:, 0] += np.where(tau > 3, 0.5 * np.exp(0.9 * np.maximum(tau - 3, 0)), 0)
    return write_odometry_bag(path, {"/s": OdometrySeries(t, st, vel),
                                     "/r": OdometrySeries(t, pos, vel)})


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory):
    """26 small bags in two sites, one of them corrupt (an mcap cut to a third)."""
    root = tmp_path_factory.mktemp("fleet") / "logs"
    for i in range(25):
        small_bag(root / f"site{i % 2}" / f"run{i:02d}", i, diverge=i % 4 == 0)
    bad = root / "site0" / "zz_broken"
    shutil.copytree(root / "site0" / "run00", bad)
    f = next(bad.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[:12])  # cut inside its header: nothing can be read
    return root


def tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def sequential(fleet_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "out"
    outcomes, _ = run_fleet([fleet_dir], CFG, EXPLICIT, out, jobs=1)
    return out, outcomes


def test_discovery_rules(fleet_dir, tmp_path):
    logs = discover([fleet_dir])
    assert len(logs) == 26 and logs == sorted(logs, key=lambda p: str(p.resolve()))
    assert all((p / "metadata.yaml").is_file() for p in logs)
    # a bag folder is one log; globs; the same log twice is one
    one = discover([fleet_dir / "site1" / "run01", str(fleet_dir / "site1" / "run0*"),
                    fleet_dir / "site1" / "run01"])
    assert [p.name for p in one] == ["run01", "run03", "run05", "run07", "run09"]
    # the README's pattern matches each bag's folder and its storage files: each bag once
    everything = discover([str(fleet_dir / "**")])
    assert [p.resolve() for p in everything] == [p.resolve() for p in logs]
    split = tmp_path / "split"  # a bag of several storage files is one log, not one each
    shutil.copytree(fleet_dir / "site1" / "run01", split)
    first = next(split.glob("*.mcap"))
    for k in range(2, 5):
        shutil.copy(first, split / f"{first.stem}_{k}.mcap")
    assert discover([str(split / "*.mcap")]) == [split]
    assert discover([str(tmp_path / "split" / "**")]) == [split]
    # single files: an mcap, and a folder of them (each file a log)
    loose = tmp_path / "loose"
    loose.mkdir()
    for k in (1, 2):
        shutil.copy(next((fleet_dir / "site1" / f"run0{2 * k - 1}").glob("*.mcap")),
                    loose / f"f{k}.mcap")
    (loose / "notes.txt").write_text("not a log")
    assert [p.name for p in discover([loose])] == ["f1.mcap", "f2.mcap"]
    with pytest.raises(InputError, match="no such file"):
        discover([tmp_path / "missing"])
    with pytest.raises(InputError, match="matches nothing"):
        discover([str(tmp_path / "nope*")])
    with pytest.raises(InputError, match="not a log"):
        discover([loose / "notes.txt"])
    names = out_names(logs)
    assert len(set(names)) == 26 and "site0__run00" in names and "site0__zz_broken" in names


def test_a_corrupt_log_is_reported_and_the_rest_complete(sequential):
    out, outcomes = sequential
    bad = [o for o in outcomes if o.summary is None]
    assert [Path(o.task.log).name for o in bad] == ["zz_broken"]
    # refused for what it is: the same answer every time, so tried once
    assert bad[0].attempts == 1 and "mcap" in bad[0].error and "\n" not in bad[0].error
    assert sum(o.summary is not None for o in outcomes) == 25
    doc = json.loads((out / "fleet.json").read_text())
    assert doc["n_error"] == 1 and doc["complete"] is False and doc["n_ok"] == 25
    failed_marker = json.loads((out / "logs" / "site0__zz_broken" / "summary.json").read_text())
    assert failed_marker["status"] == "failed"  # never a stale or partial-looking result
    with open(out / "fleet.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 26 and {r["status"] for r in rows} == {"ok", "error"}
    by = {r["name"]: r for r in rows}
    assert by["site0__zz_broken"]["rank"] == "" and by["site0__run00"]["alarm"] == "true"
    # every summary field is a column; the ranking puts alarmed logs last
    s = json.loads((out / "logs" / "site1__run01" / "summary.json").read_text())
    assert {"alpha_max", "topics.state", "config.window_s"} <= set(rows[0])
    assert float(by["site1__run01"]["alpha_max"]) == s["alpha_max"]
    ranks = sorted((int(r["rank"]), r["alarm"]) for r in rows if r["rank"])
    assert [a for _, a in ranks] == sorted(a for _, a in ranks)  # false before true
    import pyarrow.parquet as pq  # the fleet extra, and make test's

    table = pq.read_table(out / "fleet.parquet")
    assert table.column_names == list(rows[0]) and table.num_rows == 26
    assert table.column("name").to_pylist() == [r["name"] for r in rows]
    page = (out / "fleet.html").read_text()
    assert "not complete" in page and page.count("data:image/png;base64,") == 3
    assert 'href="logs/site0__run00/summary.json"' in page


def test_the_local_pool_gives_identical_outputs(fleet_dir, sequential, tmp_path):
    out, _ = sequential
    par = tmp_path / "par"
    run_fleet([fleet_dir], CFG, EXPLICIT, par, jobs=2)
    assert tree(par) == tree(out)


@pytest.mark.slow
def test_a_dask_local_cluster_gives_identical_outputs(fleet_dir, sequential, tmp_path):
    from distributed import Client, LocalCluster

    out, _ = sequential
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        run_fleet([fleet_dir], CFG, EXPLICIT, tmp_path / "dask", dask=client)
    assert tree(tmp_path / "dask") == tree(out)


def _kill_when_started(out: Path, index: int, stop: threading.Event) -> list[int]:
    """Kill the worker that starts task ``index`` (its pid is in the start record)."""
    killed = []
    while not stop.is_set():
        for rec in glob.glob(str(out.parent / f".{out.name}.part-*" / ".falm-fleet" /
                                 f"{index}.start")):
            pids = Path(rec).read_text().split()
            if not pids:  # created, its line not yet written: look again
                continue
            pid = int(pids[0])
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return killed
        time.sleep(0.005)
    return killed


def _slow_fleet(root: Path) -> Path:
    for i in range(3):
        small_bag(root / f"a{i}", i)
    small_bag(root / "big", 9, n=120_000)  # long enough to be killed mid-replay
    return root


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["pool", "dask"])
def test_a_worker_killed_mid_task_is_retried_elsewhere(tmp_path, engine):
    root = _slow_fleet(tmp_path / "logs")
    index = [p.name for p in discover([root])].index("big")
    out = tmp_path / "out"
    stop = threading.Event()
    killer: list[int] = []
    th = threading.Thread(target=lambda: killer.extend(_kill_when_started(out, index, stop)))
    th.start()
    try:
        if engine == "pool":
            outcomes, _ = run_fleet([root], CFG, EXPLICIT, out, jobs=2)
        else:
            from distributed import Client, LocalCluster

            with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                outcomes, _ = run_fleet([root], CFG, EXPLICIT, out, dask=client)
    finally:
        stop.set()
        th.join()
    assert killer, "the big log's worker was never seen"
    big = outcomes[index]
    assert big.summary is not None and big.summary.complete, big.error
    assert big.attempts == 2  # the killed attempt, and the one that finished
    assert all(o.summary is not None for o in outcomes)
    assert big.summary.n_samples > 100_000
    # the killed attempt's temporary folder is swept, not left beside the results
    assert not [p.name for p in (out / "logs").iterdir() if p.name.startswith(".")]


def test_fleet_command_exit_codes_and_junit(fleet_dir, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["fleet", str(fleet_dir / "site1"), *ARGS, "--out", str(out), "--jobs", "2",
               "--junit", str(tmp_path / "j.xml"), "--quiet"])
    assert rc == 0
    xml = (tmp_path / "j.xml").read_text()
    assert xml.count("<testcase") == 12
    rc = main(["fleet", str(fleet_dir), *ARGS, "--out", str(out), "--overwrite", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "zz_broken" in err and "(not retried)" in err
    # an unreachable scheduler: one line, nothing written over the last results
    before = tree(out)
    rc = main(["fleet", str(fleet_dir / "site1"), *ARGS, "--out", str(out), "--overwrite",
               "--dask", "tcp://127.0.0.1:9", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "cannot reach the scheduler" in err
    assert tree(out) == before


@pytest.mark.slow
def test_dask_local_from_the_command_line(fleet_dir, tmp_path, capsys):
    site = str(fleet_dir / "site1")
    assert main(["fleet", site, *ARGS, "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert main(["fleet", site, *ARGS, "--out", str(tmp_path / "b"), "--quiet",
                 "--dask", "local", "--jobs", "2"]) == 0
    assert tree(tmp_path / "a") == tree(tmp_path / "b")
    capsys.readouterr()




@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_kill_9_of_the_fleet_leaves_no_process(tmp_path):
    """Workers, the forkserver and the resource tracker go with the fleet they served."""
    import subprocess
    import sys

    for i in range(4):
        small_bag(tmp_path / "logs" / f"run{i}", i, n=60_000)
    p = subprocess.Popen([sys.executable, "-m", "falm_monitor", "fleet", str(tmp_path / "logs"),
                          *ARGS, "--jobs", "2", "--quiet", "--out", str(tmp_path / "o")],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    family: set[int] = set()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(family) < 3:  # forkserver + 2 workers
        family |= descendants(p.pid)
        time.sleep(0.05)
    assert len(family) >= 3, family
    time.sleep(0.5)
    family |= descendants(p.pid)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(alive(q) for q in family):
        time.sleep(0.1)
    left = {q: Path(f"/proc/{q}/cmdline").read_bytes()[:120] for q in family if alive(q)}
    for q in left:
        os.kill(q, signal.SIGKILL)
    assert not left, left


def test_hidden_folders_and_falm_results_are_skipped_and_listed(tmp_path, capsys):
    """A fleet whose --out is inside its sources never replays its own output bags."""
    small_bag(tmp_path / "logs" / "run0", 0)
    small_bag(tmp_path / "logs" / ".cache" / "old", 1)
    out = tmp_path / "logs" / "falm-out"
    for _ in range(2):
        rc = main(["fleet", str(tmp_path / "logs"), *ARGS, "--jobs", "1", "--quiet",
                   "--write-bag", "--out", str(out), "--overwrite"])
        err = capsys.readouterr().err
        assert rc == 0, err
        doc = json.loads((out / "fleet.json").read_text())
        assert [r["name"] for r in doc["logs"]] == ["run0"], doc["logs"]
    assert "skipped 2 folder(s): .cache (hidden), falm-out (a falm result folder)" in err
    skipped: list = []
    assert discover([tmp_path / "logs" / ".cache"], skipped)  # named: replayed
    assert not skipped


def test_a_malformed_dask_address_is_one_line(tmp_path, capsys):
    pytest.importorskip("distributed")
    small_bag(tmp_path / "logs" / "run0", 0)
    rc = main(["fleet", str(tmp_path / "logs"), *ARGS, "--dask", "nonsense",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "not a scheduler address" in err and "Traceback" not in err
    assert err.count("\n") == 1 and len(err) <= 201, err


def test_a_file_name_that_is_not_utf8_is_reported_escaped(tmp_path, capsys):
    """A log whose name is not UTF-8 (bytes 0xff): every fleet output is written, the
    name escaped, never a traceback that loses every result (it was exit 1)."""
    import os

    root = tmp_path / "logs"
    small_bag(root / "ok", 1)
    bad = os.fsdecode(os.fsencode(str(root)) + b"/bag\xff")
    shutil.copytree(root / "ok", bad)
    rc = main(["fleet", str(root), *ARGS, "--jobs", "1", "--quiet", "--out",
               str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 0 and "Traceback" not in err, err
    csv = (tmp_path / "out" / "fleet.csv").read_text()
    assert "bag\\udcff" in csv and len(json.loads(
        (tmp_path / "out" / "fleet.json").read_text())["logs"]) == 2


def test_a_dask_cluster_without_workers_fails_its_logs_in_bounded_time(fleet_dir, tmp_path,
                                                                      monkeypatch, capsys):
    """All workers lost: each pending log fails with one line, in about DASK_IDLE_S."""
    from distributed import Client, LocalCluster

    from falm_monitor.fleet import engine

    monkeypatch.setattr(engine, "DASK_IDLE_S", 2.0)
    t0 = time.monotonic()
    with LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        outcomes, _ = run_fleet([fleet_dir / "site1"], CFG, EXPLICIT, tmp_path / "o",
                                dask=client)
    assert time.monotonic() - t0 < 30
    assert outcomes and all(o.summary is None and "no worker for 2 s" in o.error
                            for o in outcomes)
    assert "Traceback" not in capsys.readouterr().err


def test_a_lost_dask_scheduler_fails_its_logs_in_one_line_each(fleet_dir, tmp_path, capsys):
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=0, processes=False, dashboard_address=None)
    client = Client(cluster)
    threading.Timer(1.0, cluster.close).start()  # the scheduler goes while logs wait
    t0 = time.monotonic()
    try:
        outcomes, _ = run_fleet([fleet_dir / "site1"], CFG, EXPLICIT, tmp_path / "o",
                                dask=client)
    finally:
        with contextlib.suppress(Exception):
            client.close()
    assert time.monotonic() - t0 < 60
    assert outcomes and all(o.summary is None and "scheduler was lost" in o.error
                            for o in outcomes), {o.error for o in outcomes}
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
