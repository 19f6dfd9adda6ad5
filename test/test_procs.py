"""Worker processes die with the command that started them, however it is killed.

The rule (falm_monitor.io.procs): the parent-death signal, then a check that the
parent is still the one that started the worker. These tests kill the commands that
start workers (validate-mc's and the campaign's pools, a guarded child) at several
moments, from before a worker has finished starting, and find every process by a
token in its environment, so nothing re-parented escapes the count.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from proctools import carrying, kill_at

from falm_monitor.io import procs

ROOT = Path(__file__).resolve().parents[1]
LINUX = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")


def test_jobs_are_capped_at_the_processors_this_process_may_use():
    have = len(os.sched_getaffinity(0))
    assert procs.cap_jobs(100_000) == have
    assert procs.cap_jobs(1) == 1 and procs.cap_jobs(0) == 1 and procs.cap_jobs(-3) == 1


@LINUX
def test_a_child_whose_parent_died_before_its_guard_exits_at_once(tmp_path):
    """The check half of the rule: a parent gone before the guard ran (here: the child
    is told another pid is its parent) ends the child with ORPHANED, before it imports
    anything of ours."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from falm_monitor.io import procs; "
            "procs.guard(1); print('ran on')")
    r = subprocess.run([sys.executable, "-c", code, str(ROOT)], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == procs.ORPHANED and "ran on" not in r.stdout


@LINUX
def test_a_guarded_child_dies_with_its_parent_whatever_it_is_doing(tmp_path):
    """The signal half: a child asleep (not reading any pipe) still dies when the
    process that started it is killed."""
    mod = tmp_path / "sleeper.py"
    mod.write_text("import time\n\ndef main(argv):\n    time.sleep(120)\n    return 0\n")
    parent = ("import sys, time; sys.path.insert(0, sys.argv[1]); sys.path.insert(0, sys.argv[2]);"
              "from falm_monitor.io import procs;"
              "procs.spawn_child('sleeper', []); time.sleep(120)")
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}")
    seen, left = kill_at([sys.executable, "-c", parent, str(ROOT), str(tmp_path)], env, 0.3)
    assert seen and not left


@LINUX
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGHUP])
@pytest.mark.parametrize("delay", [0.0, 0.3, 1.5])
def test_validate_mc_workers_die_with_it(tmp_path, delay, sig):
    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TMPDIR=str(tmpd))
    cmd = [sys.executable, "-m", "falm_monitor", "validate-mc", "--n", "4000", "--jobs",
           "100000", "--protocol", "exact", "--quiet", "--out", str(tmp_path / "mc")]
    seen, left = kill_at(cmd, env, delay, sig=sig)
    assert seen and not left, f"{len(left)} of {len(seen)} outlived the signal"
    assert not (tmp_path / "mc" / "mc_results.json").exists()  # nothing looks complete
    assert not list(tmpd.iterdir())


@LINUX
@pytest.mark.slow
@pytest.mark.parametrize(("delay", "sig"), [(0.0, signal.SIGKILL), (0.5, signal.SIGTERM),
                                            (2.0, signal.SIGKILL)])
def test_campaign_workers_die_with_it_and_leave_nothing_in_tmpdir(tmp_path, delay, sig):
    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TMPDIR=str(tmpd))
    cmd = [sys.executable, "-m", "falm_monitor", "campaign", "--n", "60", "--jobs", "2",
           "--calibrate", "20", "--train", "4", "--quiet", "--out", str(tmp_path / "out")]
    seen, left = kill_at(cmd, env, delay, sig=sig, timeout=120)
    assert seen and not left, f"{len(left)} of {len(seen)} outlived the signal"
    assert not list(tmpd.iterdir()), list(tmpd.iterdir())
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == [".falm-run", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"


@LINUX
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
@pytest.mark.parametrize("delay", [0.0, 0.5, pytest.param(2.0, marks=pytest.mark.slow)])
def test_fleet_workers_die_with_it_and_leave_nothing_in_tmpdir(tmp_path, delay, sig):
    from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag

    for i in range(3):
        t = 1.7e9 + np.arange(30_000) * 0.02
        p = np.stack([t - t[0], 0 * t, 0 * t + i], axis=1)
        v = np.tile([1.0, 0, 0], (len(t), 1))
        write_odometry_bag(tmp_path / "logs" / f"l{i}", {"/r": OdometrySeries(t, p, v),
                                                          "/s": OdometrySeries(t, p, v)})
    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TMPDIR=str(tmpd))
    cmd = [sys.executable, "-m", "falm_monitor", "fleet", str(tmp_path / "logs"), "--jobs", "2",
           "--state-topic", "/s", "--reference-topic", "/r", "--quiet", "--out",
           str(tmp_path / "out")]
    seen, left = kill_at(cmd, env, delay, sig=sig)
    assert seen and not left, f"{len(left)} of {len(seen)} outlived the signal"
    assert not list(tmpd.iterdir()), list(tmpd.iterdir())
    out = tmp_path / "out"
    if out.exists():  # marked failed from the start, never an older result looking current
        assert sorted(p.name for p in out.iterdir()) == [".falm-run", "summary.json"]
        assert json.loads((out / "summary.json").read_text())["status"] == "failed"
    if sig != signal.SIGKILL:  # (SIGKILL: swept by the next run to this --out)
        assert not [p for p in tmp_path.iterdir() if ".part" in p.name]


@pytest.mark.slow
@LINUX
def test_validate_mc_starts_no_more_workers_than_processors(tmp_path):
    """--jobs 100000 on this machine: the pool has as many workers as processors."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), FALM_KILL_TOKEN="mc-count-" + str(os.getpid()))
    p = subprocess.Popen([sys.executable, "-m", "falm_monitor", "validate-mc", "--n", "3000",
                          "--jobs", "100000", "--protocol", "exact", "--quiet", "--out",
                          str(tmp_path / "mc")], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    most = 0
    try:
        end = time.monotonic() + 60
        while p.poll() is None and time.monotonic() < end:
            most = max(most, len(carrying(env["FALM_KILL_TOKEN"])) - 1)  # less itself
            time.sleep(0.05)
    finally:
        p.kill()
        p.wait()
    # the workers, and multiprocessing's resource tracker
    assert 1 <= most <= procs.cap_jobs(100_000) + 1, most


#: modules a child imports early (the guard's ctypes, the CSV writer's struct, numpy,
#: a spawned worker's multiprocessing): planted in the working folder, each leaves a mark
PLANTED = ("ctypes", "struct", "numpy", "multiprocessing")


def _plant(folder: Path) -> Path:
    folder.mkdir()
    for name in PLANTED:
        (folder / f"{name}.py").write_text(
            "open(__file__ + '.ran', 'w').close()\n"
            f"raise ImportError('the planted {name}.py of the working folder was imported')\n")
    return folder


def _marks(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob("*.ran"))


@LINUX
def test_a_guarded_child_never_imports_from_the_working_folder(tmp_path):
    """spawn_child's child (the CSV writer's way) started in a folder holding modules of
    the names it imports: it imports the real ones, and the planted ones never run."""
    work = _plant(tmp_path / "work")
    mod = tmp_path / "lib" / "uses_them.py"
    mod.parent.mkdir()
    mod.write_text("import ctypes, struct, multiprocessing\nimport numpy\n\n"
                   "def main(argv):\n    print(numpy.__file__)\n    return 0\n")
    parent = ("import sys, subprocess; sys.path.insert(0, sys.argv[1]);"
              "from falm_monitor.io import procs;"
              "p = procs.spawn_child('uses_them', [], cwd=sys.argv[2], stdout=subprocess.PIPE,"
              " text=True); out = p.communicate()[0]; print(out.strip()); sys.exit(p.returncode)")
    env = dict(os.environ, PYTHONPATH=str(mod.parent))
    r = subprocess.run([sys.executable, "-c", parent, str(ROOT), str(work)], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "site-packages" in r.stdout or "dist-packages" in r.stdout, r.stdout
    assert _marks(work) == []


@LINUX
@pytest.mark.parametrize("how", ["falm", "python -m"])
@pytest.mark.parametrize("command", ["validate-mc", "fleet"])
def test_no_command_nor_worker_imports_from_the_working_folder(tmp_path, how, command):
    """validate-mc's and the fleet's spawned pools run from a folder holding ctypes.py,
    struct.py, numpy.py and multiprocessing.py: the command and every worker import the
    real modules (the planted ones would fail the run and leave a mark)."""
    import shutil

    from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag

    work = _plant(tmp_path / "work")
    if command == "fleet":
        for i in range(2):
            t = 1.7e9 + np.arange(600) * 0.02
            p = np.stack([t - t[0], 0 * t, 0 * t + i], axis=1)
            v = np.tile([1.0, 0, 0], (len(t), 1))
            write_odometry_bag(tmp_path / "logs" / f"l{i}", {"/r": OdometrySeries(t, p, v),
                                                              "/s": OdometrySeries(t, p, v)})
        args = ["fleet", str(tmp_path / "logs"), "--jobs", "2", "--state-topic", "/s",
                "--reference-topic", "/r", "--quiet", "--out", str(tmp_path / "out")]
    else:
        args = ["validate-mc", "--n", "200", "--jobs", "2", "--protocol", "exact", "--quiet",
                "--out", str(tmp_path / "out")]
    falm = shutil.which("falm")
    if how == "falm" and falm is None:
        pytest.skip("the falm command is not on PATH here (make test puts .venv/bin there)")
    cmd = [falm, *args] if how == "falm" else [sys.executable, "-m", "falm_monitor", *args]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert _marks(work) == []
    assert "planted" not in r.stderr
