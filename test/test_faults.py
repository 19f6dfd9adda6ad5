"""Output integrity under faults (issue 13): kill -9, full disk, reruns, odd paths, damage.

A replay's result folder is complete (summary.json status ok) or says it is not
(status failed / incomplete); never an old summary beside new results, never an
I/O failure read as an alarm.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from proctools import carrying, kill_at

from falm_monitor.cli import main
from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag

ROOT = Path(__file__).resolve().parents[1]


def flight_bag(path, n=2000, storage="mcap", diverge_at=None):
    rng = np.random.default_rng(0)
    t = 1.7e9 + np.arange(n) * 0.02
    tau = t - t[0]
    pos = np.stack([3 * tau, np.zeros(n), 100 - 0.1 * tau], axis=1)
    vel = np.tile([3.0, 0.0, -0.1], (n, 1))
    st = pos + 0.2 * rng.standard_normal((n, 3))
    if diverge_at is not None:
        st[:, 0] += np.where(tau > diverge_at, 2 * np.exp(0.7 * np.maximum(tau - diverge_at, 0)),
                             0.0)
    return write_odometry_bag(path, {"/lander/reference": OdometrySeries(t, pos, vel),
                                     "/lander/state": OdometrySeries(t, st, vel)},
                              storage=storage, receive_delay_s=0.002)


CFG_ARGS = ["--state-topic", "/lander/state", "--reference-topic", "/lander/reference",
            "--tolerance", "position=1.0,velocity=1.0", "--quiet", "--set", "window_s=2"]


def cli(args, capsys):
    rc = main(["replay", *args])
    cap = capsys.readouterr()
    return rc, cap.err


def status(folder):
    f = Path(folder) / "summary.json"
    return json.loads(f.read_text()).get("status") if f.exists() else None


# -- kill -9 -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory):
    """Long enough for the CSV writer process (more than 400k messages)."""
    return flight_bag(tmp_path_factory.mktemp("long") / "big", n=230_000)


def _kill_replay(bag, out, delay):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "falm_monitor", "replay", str(bag), "--out", str(out),
           *CFG_ARGS]
    return kill_at(cmd, env, delay)


#: kill moments after the writer process appears: before it has started (0: it is
#: still importing), while it starts, and mid-run
KILL_DELAYS = (0.0, 0.0, 0.01, 0.05, 0.1, 0.2, 0.5, 1.0)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigkill_leaves_no_orphan_and_nothing_that_claims_to_be_complete(tmp_path, long_bag):
    for k, delay in enumerate(KILL_DELAYS):
        out = tmp_path / f"out{k}"
        seen, left = _kill_replay(long_bag, out, delay)
        assert seen, "the replay started no writer process"
        assert not left, f"killed {delay} s after its writer appeared, {len(left)} outlived it"
        assert status(out) != "ok"  # nothing claims to be complete
        assert not (out / "indicators.csv").exists()


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_a_writer_still_starting_when_the_replay_is_killed_ends_too(tmp_path, long_bag):
    """The race of a loaded machine, made certain: the writer is stopped as it appears
    (before its first instruction), the replay reads on and is killed, then the
    writer goes on. It must end, not sleep on the pipe it was fed through."""
    token = f"stopped-writer-{os.getpid()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), FALM_KILL_TOKEN=token)
    proc = subprocess.Popen([sys.executable, "-m", "falm_monitor", "replay", str(long_bag),
                             "--out", str(tmp_path / "o"), *CFG_ARGS], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stopped: set[int] = set()

    def stop_new() -> None:
        for pid in carrying(token) - {proc.pid} - stopped:
            os.kill(pid, signal.SIGSTOP)
            stopped.add(pid)

    try:
        end = time.monotonic() + 60
        while not stopped and proc.poll() is None and time.monotonic() < end:
            stop_new()
            time.sleep(0.001)
        assert stopped, "the replay started no writer process"
        end = time.monotonic() + 2.0  # the replay reads on and feeds the pipe
        while time.monotonic() < end:
            stop_new()  # every process it starts (a helper, then the writer) is held
            time.sleep(0.001)
        proc.kill()
        proc.wait(timeout=10)
        for pid in stopped:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGCONT)
        end = time.monotonic() + 5
        while carrying(token) and time.monotonic() < end:
            time.sleep(0.05)
        left = carrying(token)
        assert not left, f"{len(left)} process(es) outlived the replay"
    finally:
        proc.kill()
        for pid in carrying(token):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    assert status(tmp_path / "o") != "ok"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigkill_at_random_moments_leaves_no_process(tmp_path, long_bag):
    """A race that happens one time in two or less often shows in this many kills
    (FALM_KILLS: the count; 200 for the record in the closing note)."""
    rng = np.random.default_rng(int(os.environ.get("FALM_KILL_SEED", "0")))
    n = int(os.environ.get("FALM_KILLS", "40"))
    survivors = []
    for k in range(n):
        delay = float(rng.choice([0.0, rng.uniform(0, 0.15), rng.uniform(0, 1.5)]))
        _, left = _kill_replay(long_bag, tmp_path / f"o{k}", delay)
        survivors += [(round(delay, 3), len(left))] if left else []
    assert not survivors, f"{len(survivors)} of {n} kills left processes: {survivors}"


# -- a full disk ----------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                       capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


# main-process writer; worker process (the long one slow)
@pytest.mark.parametrize("n", [20_000, pytest.param(210_000, marks=pytest.mark.slow)])
def test_full_disk_is_exit_2_within_seconds_with_a_marker(tmp_path, small_disk, n):
    bag = flight_bag(tmp_path / "bag", n=n)
    out = small_disk / "out"
    t0 = time.monotonic()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "falm_monitor", "replay", str(bag), "--out",
                        str(out), *CFG_ARGS], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert "disk full (ENOSPC)" in r.stderr and r.stderr.count("\n") == 1
    assert "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 60
    assert status(out) in ("failed", None)  # a marker, or nothing at all
    assert not (out / "indicators.csv").exists()


# -- no silent clobbering ---------------------------------------------------------------------
def test_rerun_refuses_without_overwrite_and_replaces_atomically_with_it(tmp_path, capsys):
    bag = flight_bag(tmp_path / "bag")
    out = tmp_path / "o"
    assert cli([str(bag), "--out", str(out), *CFG_ARGS], capsys)[0] == 0
    before = (out / "summary.json").read_bytes()
    rc, err = cli([str(bag), "--out", str(out), *CFG_ARGS], capsys)
    assert rc == 2 and "not empty" in err and "--overwrite" in err
    assert (out / "summary.json").read_bytes() == before
    assert cli([str(bag), "--out", str(out), "--overwrite", *CFG_ARGS], capsys)[0] == 0
    # a failing rerun with --overwrite leaves no stale results beside its marker
    bad = tmp_path / "bad"
    bad.mkdir()
    rc, err = cli([str(bad), "--out", str(out), "--overwrite", *CFG_ARGS], capsys)
    assert rc == 2 and status(out) == "failed"
    assert sorted(p.name for p in out.iterdir()) == [".falm-run", "summary.json"]
    assert "not a ROS 2 bag" in json.loads((out / "summary.json").read_text())["error"]


def test_overwrite_never_replaces_a_folder_that_is_not_a_falm_run(tmp_path, capsys):
    bag = flight_bag(tmp_path / "bag")
    home = tmp_path / "home"
    (home / "falm_mcap").mkdir(parents=True)
    (home / "falm_mcap" / "precious.txt").write_text("mine")
    (home / "notes.txt").write_text("mine too")
    rc, err = cli([str(bag), "--out", str(home), "--overwrite", "--write-bag", *CFG_ARGS],
                  capsys)
    assert rc == 2 and "not the results of a falm run" in err
    assert (home / "falm_mcap" / "precious.txt").read_text() == "mine"
    assert (home / "notes.txt").read_text() == "mine too"


def test_colliding_names_and_dot_paths_stay_inside_out(tmp_path, capsys, monkeypatch):
    a = flight_bag(tmp_path / "a" / "bag")
    b = flight_bag(tmp_path / "b" / "bag", diverge_at=20.0)
    out = tmp_path / "out"
    rc, err = cli([str(a), str(b), "--out", str(out), *CFG_ARGS], capsys)
    assert rc == 0, err
    # named by their paths below the common folder, as the fleet names them
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["a__bag", "b__bag"]
    assert status(out / "a__bag") == status(out / "b__bag") == "ok"
    # '.' and '..' as logs: folders inside --out, never the cwd or its parent
    monkeypatch.chdir(tmp_path / "a" / "bag")
    out2 = tmp_path / "out2"
    rc, err = cli([".", str(b), "--out", str(out2), *CFG_ARGS], capsys)
    assert rc == 0, err
    assert {p.parent for p in out2.iterdir()} == {out2}
    assert sorted(p.name for p in out2.iterdir() if p.is_dir()) == ["a__bag", "b__bag"]
    monkeypatch.chdir(tmp_path / "a" / "bag")
    rc, err = cli(["..", str(b), "--out", str(tmp_path / "out3"), *CFG_ARGS], capsys)
    assert rc == 2  # '..' is not a bag, said; and its folder is inside out3
    assert {p.parent for p in (tmp_path / "out3").iterdir()} == {tmp_path / "out3"}


def test_logs_named_alike_and_like_a_numbered_name_never_share_a_folder(tmp_path, capsys):
    """p/a, q/a and r/a-1: three folders, three results (no numbered name reused)."""
    logs = [flight_bag(tmp_path / d / n, n=300) for d, n in (("p", "a"), ("q", "a"),
                                                             ("r", "a-1"))]
    out = tmp_path / "out"
    rc, err = cli([*map(str, logs), "--out", str(out), *CFG_ARGS], capsys)
    assert rc == 0, err
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert len(folders) == 3 and all(status(out / f) == "ok" for f in folders), folders
    assert sorted(json.loads((out / f / "summary.json").read_text())["log"]
                  for f in folders) == sorted(str(p) for p in logs)
    from falm_monitor.io.results.outputs import out_names
    assert out_names([Path("/x/a"), Path("/y/a"), Path("/x/a-2"), Path("/z/a")]) == [
        "x__a", "y__a", "x__a-2", "z__a"]
    assert len(set(out_names([Path("/x/a"), Path("/x/a")]))) == 2  # asked twice: two names


def test_out_dot_and_concurrent_runs_and_foreign_files_are_refused(tmp_path, capsys,
                                                                   monkeypatch):
    bag = flight_bag(tmp_path / "bag", n=300)
    res = tmp_path / "res"
    res.mkdir()
    monkeypatch.chdir(res)
    rc, err = cli([str(bag), "--out", ".", *CFG_ARGS], capsys)
    assert rc == 2 and "the folder you are in" in err and err.count("\n") == 1
    monkeypatch.chdir(tmp_path)
    assert cli([str(bag), "--out", str(res), *CFG_ARGS], capsys)[0] == 0
    (res / "notes.txt").write_text("mine")  # a user's file in an old result folder
    rc, err = cli([str(bag), "--out", str(res), "--overwrite", *CFG_ARGS], capsys)
    assert rc == 2 and "notes.txt" in err and (res / "notes.txt").read_text() == "mine"
    # another run fills the folder while this one runs: refused at the swap, not replaced
    from falm_monitor.errors import OutputError
    from falm_monitor.io.results.outputs import RunOutput

    late = tmp_path / "late"
    with pytest.raises(OutputError, match="another run"), RunOutput(late) as run:
        (run.path / "summary.json").write_text("{}")
        assert cli([str(bag), "--out", str(late), *CFG_ARGS], capsys)[0] == 0
        run.commit()
    assert status(late) == "ok"  # the other run's results stand


def test_temporary_folders_of_a_killed_run_are_swept(tmp_path, capsys):
    bag = flight_bag(tmp_path / "bag", n=300)
    dead = 4194305  # beyond Linux's pid_max: a process long gone
    for kind in ("part", "old"):
        d = tmp_path / f".o.{kind}-{dead}-abc"
        d.mkdir()
        (d / "indicators.csv").write_text("1,2\n")
    alive = tmp_path / f".o.part-{os.getpid()}-abc"  # this process: not swept
    alive.mkdir()
    assert cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)[0] == 0
    left = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("."))
    assert left == [alive.name]


def test_a_symlink_planted_in_out_is_not_followed(tmp_path, capsys):
    bag = flight_bag(tmp_path / "bag")
    out = tmp_path / "o"
    assert cli([str(bag), "--out", str(out), *CFG_ARGS], capsys)[0] == 0
    victim = tmp_path / "victim.txt"
    victim.write_text("do not touch")
    (out / "indicators.csv").unlink()
    (out / "indicators.csv").symlink_to(victim)
    (out / "summary.json").unlink()
    (out / "summary.json").symlink_to(victim)
    assert cli([str(bag), "--out", str(out), "--overwrite", *CFG_ARGS], capsys)[0] == 0
    assert victim.read_text() == "do not touch"
    assert not (out / "indicators.csv").is_symlink() and status(out) == "ok"


# -- damage part-way ---------------------------------------------------------------------------
def _mcap_with_crcs(path: Path) -> list[tuple[int, int]]:
    """Give every chunk of an uncompressed mcap its CRC; return (data start, size) of each."""
    data = bytearray(path.read_bytes())
    pos, chunks = 8, []
    while pos < len(data) - 8:
        op = data[pos]
        (ln,) = struct.unpack_from("<Q", data, pos + 1)
        body = pos + 9
        if op == 0x06:
            (usize,) = struct.unpack_from("<Q", data, body + 16)
            (slen,) = struct.unpack_from("<I", data, body + 28)
            comp = bytes(data[body + 32:body + 32 + slen])
            assert comp == b""  # uncompressed: the records are the data
            d0 = body + 32 + slen + 8
            struct.pack_into("<I", data, body + 24, zlib.crc32(data[d0:d0 + usize]))
            chunks.append((d0, usize))
        if op == 0x02:  # footer
            break
        pos = body + ln
    path.write_bytes(bytes(data))
    return chunks


def test_damage_at_60_percent_keeps_the_prefix_marked_incomplete(tmp_path, capsys):
    bag = flight_bag(tmp_path / "bag", n=30_000)
    f = next(bag.glob("*.mcap"))
    chunks = _mcap_with_crcs(f)
    assert len(chunks) >= 5
    d0, size = chunks[int(0.6 * len(chunks))]
    raw = bytearray(f.read_bytes())
    raw[d0 + size // 2] ^= 0xFF  # one flipped byte in a chunk at 60 %
    f.write_bytes(bytes(raw))
    junit = tmp_path / "j.xml"
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS, "--junit", str(junit)],
                  capsys)
    assert rc == 3, err
    assert "incomplete" in err and "CRC check failed" in err and err.count("\n") == 1
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["status"] == "incomplete" and s["complete"] is False
    assert "CRC" in s["incomplete_reason"]
    assert 0.5 * 30_000 < s["n_state"] < 0.7 * 30_000  # the prefix, not nothing
    assert "<error" in junit.read_text()


def test_a_corrupted_sqlite3_page_keeps_the_prefix(tmp_path, capsys):
    bag = flight_bag(tmp_path / "bag", n=20_000, storage="sqlite3")
    f = next(bag.glob("*.db3"))
    raw = bytearray(f.read_bytes())
    k = int(0.6 * len(raw)) // 4096 * 4096
    raw[k:k + 4096] = b"\xa5" * 4096  # one page of garbage at 60 %
    f.write_bytes(bytes(raw))
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)
    assert rc in (2, 3), err
    assert "Traceback" not in err and err.count("\n") == 1
    if rc == 3:
        s = json.loads((tmp_path / "o" / "summary.json").read_text())
        assert not s["complete"] and s["n_state"] > 0


# -- exit codes: I/O failures are 2, never the alarm's 1 ------------------------------------------
def test_io_failures_are_exit_2_with_one_line(tmp_path, capsys):
    bag = flight_bag(tmp_path / "bag", diverge_at=10.0)
    afile = tmp_path / "file.txt"
    afile.write_text("x")
    rc, err = cli([str(bag), "--out", str(afile), "--fail-on-alarm", *CFG_ARGS], capsys)
    assert rc == 2 and "is not a folder" in err and err.count("\n") == 1
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), "--junit", str(tmp_path),
                   "--fail-on-alarm", *CFG_ARGS], capsys)
    assert rc == 2 and "is a folder" in err and "Traceback" not in err
    # the alarm alone is 1
    rc, err = cli([str(bag), "--out", str(tmp_path / "o2"), "--fail-on-alarm", *CFG_ARGS],
                  capsys)
    assert rc == 1


def test_read_only_out_is_exit_2(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)],
                       capture_output=True)
    if r.returncode != 0:
        if os.geteuid() == 0:
            pytest.skip("cannot mount a read-only tmpfs here")
        ro.chmod(0o555)
    try:
        bag = flight_bag(tmp_path / "bag")
        rc, err = cli([str(bag), "--out", str(ro / "o"), "--fail-on-alarm", *CFG_ARGS], capsys)
        assert rc == 2 and "read-only" in err and err.count("\n") == 1
    finally:
        subprocess.run(["umount", "-l", str(ro)], capture_output=True)


def test_help_lists_the_exit_codes():
    r = subprocess.run([sys.executable, "-m", "falm_monitor", "replay", "--help"],
                       capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    text = " ".join(r.stdout.split())
    for code in ("0 every log replayed", "1 an alarm was raised", "2 bad usage",
                 "3 a log was damaged part-way"):
        assert code in text


# -- stamps: an outlier at the start, a log recorded twice, a file listed twice ---------------
def _odometry_streams(t_state, t_ref, recv_state, recv_ref, diverge_at=None):
    """Odometry state and reference messages with the stamps and receive times given."""
    from bagtools import TS2, odometry

    def pos(t):
        tau = np.asarray(t) - 1.7e9
        return np.stack([3 * tau, np.zeros(len(tau)), 100 - 0.1 * tau], axis=1)

    rng = np.random.default_rng(1)
    ps = pos(t_state) + 0.2 * rng.standard_normal((len(t_state), 3))
    if diverge_at is not None:
        tau = np.asarray(t_state) - 1.7e9
        ps[:, 0] += np.where(tau > diverge_at, np.exp(np.minimum(tau - diverge_at, 10.0)), 0.0)
    vel = (3.0, 0.0, -0.1)
    return {"/lander/state": ("nav_msgs/msg/Odometry", [
                (round(r * 1e9), odometry(TS2, t, p, vel=vel))
                for t, r, p in zip(t_state, recv_state, ps.tolist())]),
            "/lander/reference": ("nav_msgs/msg/Odometry", [
                (round(r * 1e9), odometry(TS2, t, p, vel=vel))
                for t, r, p in zip(t_ref, recv_ref, pos(t_ref).tolist())])}


def test_an_outlier_first_stamp_does_not_shift_the_time_base(tmp_path, capsys):
    from bagtools import write_bag2

    t = 1.7e9 + np.arange(1500) * 0.02
    ts = t.copy()
    ts[0] = 2.1e9  # one garbage stamp on the first state message
    bag = write_bag2(tmp_path / "bag", _odometry_streams(ts, t, t + 0.002, t + 0.001,
                                                         diverge_at=20.0))
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["t_start"] == pytest.approx(1.7e9 + 0.02, abs=1e-3)
    assert 0.0 <= s["first_sample_s"] < 1.0
    (a, _b, _c), = s["alarm_intervals_since_start"][:1]
    assert 20.0 < a < 25.0


def test_a_log_recorded_twice_splits_intervals_at_the_jump_and_says_so(tmp_path, capsys):
    from bagtools import write_bag2

    t1 = 1.7e9 + np.arange(1500) * 0.02  # 30 s, diverging from 20 s, raised at the end
    t = np.concatenate([t1, t1])  # the same stamps again, received after the first pass
    recv = np.concatenate([t1, t1 + 40.0])
    bag = write_bag2(tmp_path / "bag", _odometry_streams(t, t, recv + 0.002, recv + 0.001,
                                                         diverge_at=20.0))
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["time_jumps_back"] == 1
    assert any("went back 1 time" in w for w in s["warnings"])
    for a, b, _c in s["alarm_intervals"]:
        assert b >= a
    assert all(b >= a for a, b in s["warning_intervals_since_start"])
    assert len(s["alarm_intervals"]) >= 2  # one in each pass
    g = s["worst_growing_stretch"]
    assert g is None or g["duration_s"] >= 0.0


def test_a_metadata_file_listed_twice_is_read_once(tmp_path, capsys):
    import yaml

    bag = flight_bag(tmp_path / "bag", n=500)
    meta = bag / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    files = info["rosbag2_bagfile_information"]["relative_file_paths"]
    info["rosbag2_bagfile_information"]["relative_file_paths"] = files + files
    meta.write_text(yaml.safe_dump(info))
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)
    assert rc == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["n_read"] == s["n_claimed"] == 1000
    assert any("more than once" in w for w in s["warnings"])


@pytest.mark.parametrize("cut", [0.3, 0.6, 0.9, -1])
def test_a_truncated_mcap_keeps_its_prefix_marked_incomplete(tmp_path, capsys, cut):
    """A recorder killed, a copy cut off: no footer, no summary. The whole records are read."""
    bag = flight_bag(tmp_path / "bag", n=20_000)
    f = next(bag.glob("*.mcap"))
    raw = f.read_bytes()
    f.write_bytes(raw[:len(raw) + cut if cut < 0 else int(cut * len(raw))])
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)
    assert rc == 3 and err.count("\n") == 1 and "truncated" in err, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["status"] == "incomplete" and s["complete"] is False
    if cut > 0:  # the prefix up to the cut (the whole records of the chunk it cuts too)
        assert cut - 0.1 < s["n_state"] / 20_000 <= cut + 0.01
    else:  # only the summary was cut: every message is there
        assert s["n_state"] == 20_000


# -- hostile files: an alias bomb, a FIFO ---------------------------------------------------------
BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi"))


def test_a_yaml_alias_bomb_is_refused_at_once(tmp_path, capsys):
    from falm_monitor.config import ConfigError, load_config

    cfg = tmp_path / "bomb.yaml"
    cfg.write_text("falm_monitor:\n  ros__parameters:\n    " + BOMB.replace("\n", "\n    "))
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="aliases"):
        load_config(cfg)
    bag = flight_bag(tmp_path / "bag", n=200)
    meta = bag / "metadata.yaml"
    meta.write_text(BOMB + meta.read_text())
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)
    assert rc == 2 and "aliases" in err and err.count("\n") == 1, err
    assert time.monotonic() - t0 < 10.0


@pytest.mark.parametrize("where", ["log", "storage", "config"])
def test_a_fifo_in_place_of_a_file_is_refused_not_waited_on(tmp_path, where):
    bag = flight_bag(tmp_path / "bag", n=200)
    args = [str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS]
    if where == "log":
        os.mkfifo(tmp_path / "pipe.mcap")
        args[0] = str(tmp_path / "pipe.mcap")
    elif where == "storage":
        f = next(bag.glob("*.mcap"))
        f.unlink()
        os.mkfifo(f)
    else:
        os.mkfifo(tmp_path / "cfg.yaml")
        args += ["--config", str(tmp_path / "cfg.yaml")]
    r = subprocess.run([sys.executable, "-m", "falm_monitor", "replay", *args],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a regular file" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_junit_stays_well_formed_whatever_a_log_path_holds(tmp_path):
    import xml.etree.ElementTree as ET

    from falm_monitor.io.results.summary import write_junit

    odd = "/logs/a\x01b\x1b[31m\udcff\nc\x7f\ufffe.mcap"
    j = tmp_path / "j.xml"
    write_junit(j, [(odd, None, "damaged\x00 at \x07"), ("/logs/ok", None, "x")])
    root = ET.parse(j).getroot()
    assert root.get("errors") == "2"
    names = [c.get("name") for c in root.iter("testcase")]
    assert names[0] == "/logs/a\\x01b\\x1b[31m\\udcff\nc\x7f\\ufffe.mcap"


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_end_a_rerun_as_ctrl_c_does(tmp_path, long_bag, sig):
    """`timeout 4 falm replay BIG --out res --overwrite` (SIGTERM) must not leave the
    previous run's result looking current, nor a temporary folder, nor a process."""
    small = flight_bag(tmp_path / "small")
    out = tmp_path / "res"
    env = dict(os.environ, PYTHONPATH=str(ROOT), FALM_KILL_TOKEN=f"term-{sig}-{os.getpid()}")
    cmd = [sys.executable, "-m", "falm_monitor", "replay"]
    r = subprocess.run([*cmd, str(small), "--out", str(out), *CFG_ARGS], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and status(out) == "ok", r.stderr
    p = subprocess.Popen([*cmd, str(long_bag), "--out", str(out), "--overwrite", *CFG_ARGS],
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 60
    while time.monotonic() < end and not (carrying(env["FALM_KILL_TOKEN"]) - {p.pid}):
        time.sleep(0.01)  # until its writer process runs: well inside the replay
    time.sleep(0.3)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, (p.returncode, err)
    assert err.strip() == f"falm: terminated by {signal.Signals(sig).name}", err
    assert status(out) == "failed"  # the old result is gone, not left looking current
    assert not [q.name for q in tmp_path.iterdir() if q.name.startswith(".")]
    assert not carrying(env["FALM_KILL_TOKEN"])



def test_a_sigterm_whose_exception_was_dropped_still_ends_the_run_unwritten(
        tmp_path, monkeypatch, capsys):
    """Raised inside a finaliser (a pool's process cleaned up), the handler's exception is
    printed and dropped and the run goes on; the run still ends at its commit, exit
    128 + the signal, --out marked failed, never a terminated run's results written."""
    import gc

    from falm_monitor import errors

    monkeypatch.setattr(errors, "_RECEIVED", [])
    small = flight_bag(tmp_path / "small")
    out = tmp_path / "res"
    real_commit = __import__("falm_monitor.io.results.outputs").io.results.outputs.RunOutput.commit

    class Dropping:  # what the interpreter does with an exception raised in __del__
        def __del__(self):
            errors.terminate(signal.SIGTERM, None)

    def commit(self):
        Dropping()
        gc.collect()
        real_commit(self)

    monkeypatch.setattr("falm_monitor.io.results.outputs.RunOutput.commit", commit)
    rc = main(["replay", str(small), "--out", str(out), *CFG_ARGS])
    err = capsys.readouterr().err
    assert rc == 128 + signal.SIGTERM, err
    assert err.strip().endswith("falm: terminated by SIGTERM"), err
    assert status(out) == "failed"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_while_the_command_loads_ends_it_with_its_line(monkeypatch, capsys, sig):
    """A SIGTERM or SIGHUP while the subcommand's modules load (numpy, scipy: the first
    second of every command) ends it as one later does: its line and 128 + N, never
    the default death (-15) with nothing said."""
    import os

    from falm_monitor import cli, errors

    monkeypatch.setattr(errors, "_RECEIVED", [])
    real = cli.build_parser

    def loading(argv=None):
        os.kill(os.getpid(), sig)  # arrives while the modules load
        return real(argv)

    monkeypatch.setattr(cli, "build_parser", loading)
    rc = main(["replay", "--help"])
    assert rc == 128 + sig
    assert capsys.readouterr().err.strip() == f"falm: terminated by {signal.Signals(sig).name}"
    assert signal.getsignal(sig) is not errors.terminate  # the handler is the caller's again

def test_a_closed_pipe_is_a_quiet_exit_and_an_os_error_one_line(monkeypatch, capsys):
    """`falm replay ... | head -1`: exit 0, no error line; an OS error without a file
    name is one line without an empty field."""
    import errno

    from falm_monitor import cli

    def broken(_args):
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    def full(_args):
        raise OSError(errno.ENOSPC, "No space left on device")

    for fn, rc, text in ((broken, 0, ""), (full, 2, "falm: error: disk full (ENOSPC)\n")):
        monkeypatch.setattr(cli, "build_parser", lambda argv, fn=fn: _parser_running(fn))
        assert cli.main(["replay", "x"]) == rc
        assert capsys.readouterr().err == text


def _parser_running(fn):
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("rest", nargs="*")
    p.set_defaults(_run=fn)
    return p


def test_control_characters_in_a_logs_names_reach_the_terminal_as_text(tmp_path, capsys):
    """A frame id with ESC, an OSC title sequence, CR and a newline: --list and the
    error lines write them out, so nothing in a log commands the terminal."""
    from falm_monitor.io.logs.simbags import OdometrySeries, write_odometry_bag

    n = 50
    t = 1.7e9 + np.arange(n) * 0.1
    z = np.zeros((n, 3))
    evil = "map\x1b]0;pwned\x07\r\nfake"
    bag = write_odometry_bag(tmp_path / "evil", {"/s\x1b[31m": OdometrySeries(t, z, z),
                                                 "/r": OdometrySeries(t, z, z)},
                             storage="mcap", frame_id=evil)
    assert main(["replay", str(bag), "--list"]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out and "\r" not in out
    assert "map\\x1b]0;pwned\\x07\\r\\nfake" in out
    rc = main(["replay", str(bag), "--state-topic", "/nope", "--reference-topic", "/r",
               "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert "\x1b" not in err and "\x07" not in err and "\r" not in err
    assert rc == 2 and err.count("\n") == 1, err


# -- mcap as other writers lay it out, cut short, lying, or a bomb -------------------------------
def _relaid(tmp_path, name, n=4000, **layout):
    """A flight bag whose mcap is rewritten (bagtools.write_mcap) with ``layout``."""
    from bagtools import mcap_records, write_mcap

    bag = flight_bag(tmp_path / name, n=n)
    f = next(bag.glob("*.mcap"))
    write_mcap(f, mcap_records(f), **layout)
    return bag, f


def _states(tmp_path, bag, capsys, out="o"):
    rc, err = cli([str(bag), "--out", str(tmp_path / out), *CFG_ARGS], capsys)
    f = tmp_path / out / "summary.json"
    return rc, err, (json.loads(f.read_text()) if f.exists() else {})


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
@pytest.mark.parametrize("cut", [0.3, 0.6, 0.9])
def test_a_one_chunk_mcap_cut_short_gives_the_messages_before_the_cut(tmp_path, capsys,
                                                                     compression, cut):
    """Short recordings are often one compressed chunk: its stream's prefix decodes."""
    bag, f = _relaid(tmp_path, "bag", compression=compression)
    raw = f.read_bytes()
    pos = 8 + 9 + struct.unpack_from("<Q", raw, 9)[0]  # the chunk, after the header
    assert raw[pos] == 0x06
    clen = struct.unpack_from("<I", raw, pos + 9 + 28)[0]
    (csize,) = struct.unpack_from("<Q", raw, pos + 9 + 32 + clen)
    data = pos + 9 + 40 + clen
    f.write_bytes(raw[:data + int(cut * csize)])  # cut its compressed stream at ``cut``
    rc, err, s = _states(tmp_path, bag, capsys)
    assert rc == 3 and err.count("\n") == 1 and "truncated" in err, err
    assert s["status"] == "incomplete" and s["complete"] is False
    # the messages are spread evenly over the stream: the share read is the share kept,
    # less at most a block (zstd 128 KiB, lz4 64 KiB of the 6 MB decoded)
    assert cut - 0.05 < s["n_state"] / 4000 <= cut + 0.005, s["n_state"]
    assert "unchecked by CRC" in s["incomplete_reason"]


def test_a_lying_chunk_index_is_checked_against_the_records(tmp_path, capsys):
    bag, _ = _relaid(tmp_path, "bag", chunk_bytes=50_000, index_only=3)
    rc, err, s = _states(tmp_path, bag, capsys)
    assert rc == 0, err
    assert s["n_state"] == 4000  # every message, not the indexed third
    assert any("chunk index disagrees" in w for w in s["warnings"]), s["warnings"]


@pytest.mark.parametrize("layout", [dict(message_index=False), dict(empty_counts=True),
                                    dict(summary=False)])
def test_a_spec_valid_mcap_without_optional_records_is_read_whole(tmp_path, capsys, layout):
    bag, _ = _relaid(tmp_path, "bag", chunk_bytes=50_000, **layout)
    rc, err, s = _states(tmp_path, bag, capsys)
    assert rc == 0, err
    assert s["n_state"] == 4000 and s["complete"] is True


def test_a_zero_filled_mcap_is_refused_at_once(tmp_path, capsys):
    bag, f = _relaid(tmp_path, "bag", n=200)
    raw = f.read_bytes()
    head = raw[:8 + 9 + struct.unpack_from("<Q", raw, 9)[0]]
    with open(f, "wb") as fh:  # the header, then 200 MB of zeros (sparse: no disk used)
        fh.write(head)
        fh.truncate(200 * 2**20)
    t0 = time.monotonic()
    rc, err, _ = _states(tmp_path, bag, capsys)
    assert rc == 2 and "opcode 0x00" in err and "nothing to read" in err, err
    assert time.monotonic() - t0 < 10


def _bomb(tmp_path, claim):
    """A whole mcap whose last chunk expands a few kB into 300 MB of zeros."""
    from backports import zstd
    from bagtools import mcap_records, write_mcap

    bag = flight_bag(tmp_path / "bag", n=4000)
    f = next(bag.glob("*.mcap"))
    recs = mcap_records(f)
    write_mcap(f, recs, chunk_bytes=50_000)
    raw = bytearray(f.read_bytes())
    pos, last = 8, None
    while True:  # find the last chunk record
        op, n = struct.unpack_from("<BQ", raw, pos)
        if op == 0x0F:
            break
        last = pos if op == 0x06 else last
        pos += 9 + n
    bomb = zstd.compress(b"\0" * (300 * 2**20))
    body = raw[last + 9:last + 9 + 28]  # times, size, crc: then its compression and data
    usize = claim(len(bomb))
    body[16:24] = struct.pack("<Q", usize)
    body[24:28] = struct.pack("<I", 0)
    rec = bytes(body) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(bomb)) + bomb
    f.write_bytes(bytes(raw[:last]) + struct.pack("<BQ", 0x06, len(rec)) + rec
                  + struct.pack("<BQ", 0x0F, 4) + b"\0" * 4)  # no summary: scanned
    return bag


@pytest.mark.parametrize("claim", [lambda c: 300 * 2**20, lambda c: 1000])
def test_a_decompression_bomb_is_bounded_and_the_data_before_it_kept(tmp_path, capsys, claim):
    """A chunk claiming 300 MB from 10 kB is refused by ratio; one claiming 1000 bytes is
    decoded to 1001 at most: either way the chunks before it are read, exit 3."""
    import tracemalloc

    bag = _bomb(tmp_path, claim)
    tracemalloc.start()
    try:
        rc, err, s = _states(tmp_path, bag, capsys)
        grew = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert rc == 3 and err.count("\n") == 1, err
    assert "decompression bomb" in s["incomplete_reason"] or "mismatch" in err, err
    assert 3000 < s["n_state"] < 4000
    assert grew < 100 * 2**20, f"{grew} B"  # never near the 300 MB the stream holds
    print(s["incomplete_reason"])


@pytest.mark.parametrize("mode", ["file", "message"])
def test_a_compressed_rosbag2_bomb_is_bounded(tmp_path, capsys, monkeypatch, mode):
    """A few kB of zstd that expand to 200 MB: a file-compressed bag is refused before it
    fills $TMPDIR (nothing left there); a message-compressed one keeps the messages before."""
    import tempfile

    import yaml
    from backports import zstd

    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmpd))
    bag = flight_bag(tmp_path / "bag", n=1000, storage="sqlite3" if mode == "file" else "mcap")
    meta = bag / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    b = info["rosbag2_bagfile_information"]
    b["compression_mode"], b["compression_format"] = mode.upper(), "zstd"
    bomb = zstd.compress(b"\0" * (200 * 2**20))
    if mode == "file":
        f = next(bag.glob("*.db3"))
        (bag / (f.name + ".zstd")).write_bytes(bomb)
        f.unlink()
        b["relative_file_paths"] = [f.name + ".zstd"]
    else:  # every message compressed, the last state a bomb
        from bagtools import mcap_records, write_mcap

        f = next(bag.glob("*.mcap"))
        recs = mcap_records(f)
        last = max(k for k, (op, _) in enumerate(recs) if op == 0x05)
        recs = [(op, body[:22] + (bomb if k == last else zstd.compress(body[22:])))
                if op == 0x05 else (op, body) for k, (op, body) in enumerate(recs)]
        write_mcap(f, recs, compression="")
    meta.write_text(yaml.safe_dump(info))
    rc, err, s = _states(tmp_path, bag, capsys)
    assert err.count("\n") == 1 and "Traceback" not in err, err
    if mode == "file":
        assert rc == 2 and "decompression bomb" in err and "zstd -d" in err, err
        assert len(err) <= 200 + len(str(tmp_path))
    else:
        assert rc == 3 and "decompression bomb" in s["incomplete_reason"], err
        assert 990 <= s["n_state"] < 1000
    assert not list(tmpd.iterdir())


@pytest.mark.parametrize("cut", [0.3, 0.6, 0.9])
def test_a_sqlite3_bag_cut_short_gives_its_readable_rows(tmp_path, capsys, monkeypatch, cut):
    import tempfile

    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmpd))
    bag = flight_bag(tmp_path / "bag", n=20_000, storage="sqlite3")
    f = next(bag.glob("*.db3"))
    raw = f.read_bytes()
    f.write_bytes(raw[:int(cut * len(raw))])
    rc, err, s = _states(tmp_path, bag, capsys)
    assert rc == 3 and err.count("\n") == 1 and "truncated" in err, err
    assert s["status"] == "incomplete"
    # rows fill the pages in order; the index and free pages are a few per cent
    assert cut - 0.1 < s["n_state"] / 20_000 <= cut, s["n_state"]
    assert not list(tmpd.iterdir())  # the recovered copy is gone with the run


@pytest.mark.parametrize("compression", ["", "bz2", "lz4"])
@pytest.mark.parametrize("cut", [0.3, 0.9])
def test_a_ros1_bag_cut_short_gives_its_whole_chunks(tmp_path, capsys, compression, cut):
    from bagtools import TS1, odometry, write_bag1

    n = 5000
    t = 1.7e9 + np.arange(n) * 0.02
    kind = "nav_msgs/msg/Odometry"
    ref = [(int(x * 1e9), odometry(TS1, x, (3 * (x - t[0]), 0, 100))) for x in t]
    st = [(int(x * 1e9) + 1000, odometry(TS1, x, (3 * (x - t[0]) + 0.1, 0, 100))) for x in t]
    bag = write_bag1(tmp_path / "r.bag", {"/lander/reference": (kind, ref),
                                          "/lander/state": (kind, st)},
                     chunk_bytes=100_000, compression=compression)
    raw = bag.read_bytes()
    full = main(["replay", str(bag), "--out", str(tmp_path / "full"), *CFG_ARGS])
    capsys.readouterr()
    end = int(cut * len(raw))
    from rosbags.rosbag1 import Reader  # the whole bag's index says what is before the cut

    with Reader(bag) as r:
        sid = next(c.id for c in r.connections if c.topic == "/lander/state")
        whole = sum(ci.connection_counts.get(sid, 0) for ci in r.chunk_infos
                    if r.chunks[ci.pos].datapos + r.chunks[ci.pos].datasize <= end)
        most = max(ci.connection_counts.get(sid, 0) for ci in r.chunk_infos)
    bag.write_bytes(raw[:end])
    rc, err, s = _states(tmp_path, bag, capsys)
    assert full == 0 and rc == 3 and err.count("\n") == 1 and "truncated" in err, err
    if compression:  # whole chunks only
        assert s["n_state"] == whole
    else:  # and the whole records of the chunk the cut runs through
        assert whole <= s["n_state"] <= whole + most


# -- one commit rule for every output folder: a rerun of any layout over any other --------
def _tree(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def three_bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("three")
    return [flight_bag(root / name, n=600, diverge_at=300 if name == "failed" else None)
            for name in ("failed", "biased", "successful")]


def _layout(kind: str, bags, out: Path, overwrite: bool) -> int:
    over = ["--overwrite"] if overwrite else []
    if kind == "single":
        return main(["replay", str(bags[2]), "--out", str(out), *over, *CFG_ARGS])
    if kind == "multi":
        return main(["replay", *map(str, bags), "--out", str(out), *over, *CFG_ARGS])
    return main(["fleet", *map(str, bags), "--out", str(out), "--jobs", "1", *over,
                 *[a for a in CFG_ARGS if a != "--quiet"], "--quiet"])


@pytest.mark.parametrize(("first", "then"), [("single", "multi"), ("multi", "single"),
                                             ("fleet", "single"), ("multi", "fleet"),
                                             ("multi", "multi")])
def test_a_rerun_over_any_layout_leaves_only_its_own_results(tmp_path, three_bags, first,
                                                            then):
    """`--overwrite` into a folder a falm run of another layout wrote (one log, several, a
    fleet): the folder then holds exactly what the second run writes into an empty one,
    no file of the first, and the top summary.json is the second run's."""
    out, fresh = tmp_path / "res", tmp_path / "fresh"
    assert _layout(first, three_bags, out, False) == 0
    assert _layout(then, three_bags, out, True) == 0
    assert _layout(then, three_bags, fresh, False) == 0
    assert _tree(out) == _tree(fresh)
    s = json.loads((out / "summary.json").read_text())
    assert s == json.loads((fresh / "summary.json").read_text())
    if then == "multi":
        assert s["status"] == "ok" and [x["folder"] for x in s["logs"]] == [
            "failed", "biased", "successful"]


def test_a_multi_log_run_with_a_failing_log_says_so_at_the_top(tmp_path, three_bags, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log")
    out = tmp_path / "res"
    assert main(["replay", str(three_bags[0]), str(junk), "--out", str(out), *CFG_ARGS]) == 2
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and not s["complete"]
    assert [x["status"] for x in s["logs"]] == ["ok", "failed"] and s["logs"][1]["error"]
    assert status(out / s["logs"][1]["folder"]) == "failed"
    assert status(out / s["logs"][0]["folder"]) == "ok"
    assert capsys.readouterr().err.count("falm: error:") == 1


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
@pytest.mark.parametrize("delay", [0.3, 1.5, 3.0])
def test_a_multi_log_rerun_killed_leaves_a_failed_marker_never_the_old_result(
        tmp_path, long_bag, three_bags, sig, delay):
    """The first command of the sequence, then the multi-log rerun killed by SIGKILL or
    SIGTERM at several moments: --out holds the failed marker and nothing of the earlier
    run (its indicators.csv and its 'ok' summary are gone)."""
    out = tmp_path / "res"
    assert _layout("single", three_bags, out, False) == 0
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "falm_monitor", "replay", str(three_bags[0]),
                          str(long_bag), str(three_bags[1]), "--out", str(out), "--overwrite",
                          *CFG_ARGS], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 60
    while status(out) == "ok" and time.monotonic() < end:
        time.sleep(0.01)  # until the rerun has marked the folder failed (its first act)
    time.sleep(delay)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    if p.returncode == 0 or status(out) == "ok":  # committed before the signal: the new set
        s = json.loads((out / "summary.json").read_text())
        assert s["status"] == "ok" and len(s["logs"]) == 3
        assert all((out / x["folder"] / "indicators.csv").exists() for x in s["logs"])
        return
    assert sorted(q.name for q in out.iterdir()) == [".falm-run", "summary.json"], err
    assert status(out) == "failed"
    if sig == signal.SIGKILL:  # no handler ran: the next run to this --out sweeps its part
        assert _layout("single", three_bags, out, True) == 0
    assert not [q.name for q in tmp_path.iterdir() if q.name.startswith(".")]


def test_a_librarys_warning_while_drawing_is_one_escaped_note(capsys):
    """matplotlib's own warnings (with its source path and line) reach the user as one
    note each, escaped, once per distinct message; the drawing's value comes back."""
    import warnings

    from falm_monitor.errors import warnings_as_notes

    @warnings_as_notes("calibration.png")
    def draw():
        for _ in range(3):
            warnings.warn("Data has no positive values,\n and therefore cannot be log-scaled.",
                          stacklevel=1)
        warnings.warn("a \x1b[31mname", stacklevel=1)
        return 7

    assert draw() == 7
    err = capsys.readouterr().err
    assert err.splitlines() == [
        "falm: note: calibration.png: Data has no positive values, and therefore cannot be "
        "log-scaled.", "falm: note: calibration.png: a \\x1b[31mname"]
    assert ".py:" not in err


@pytest.mark.parametrize("frac", [0.1, 0.3, 0.5, 0.7, 0.9])
def test_a_sqlite3_bag_cut_short_gives_the_messages_before_the_cut(tmp_path, capsys, frac):
    """A recorder killed part-way: the rows of the whole pages before the cut are replayed
    (exit 3, said incomplete, counted against what the metadata lists), never refused with
    the NOT NULL IntegrityError a zeroed page's cells raised (10 % was refused so)."""
    full = flight_bag(tmp_path / "full", n=20_000, storage="sqlite3")
    bag = tmp_path / "cut"
    shutil.copytree(full, bag)
    db = next(bag.glob("*.db3"))
    raw = db.read_bytes()
    db.write_bytes(raw[:int(frac * len(raw))])
    rc, err = cli([str(bag), "--out", str(tmp_path / "o"), *CFG_ARGS], capsys)
    assert rc == 3, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["status"] == "incomplete" and not s["complete"]
    total = 2 * 20_000  # state and reference
    assert s["n_claimed"] == total
    assert 0.85 * frac * total <= s["n_read"] <= frac * total + 50, s["n_read"]
    assert f"of {total} listed messages read" in err and len(err.strip()) <= 200, err
