"""Processes a test started: their descendants, and whether they are still alive (Linux /proc)."""

from __future__ import annotations

from pathlib import Path


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` now (children, their children, ...)."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = {int(x) for x in (task / "children").read_text().split()}
            except OSError:
                continue
            todo += list(kids - out)
            out |= kids
    return out


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, waiting for its parent to reap it, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"  # after the name, which may hold spaces


def carrying(token: str) -> set[int]:
    """Every live process whose environment holds ``token`` (what a test started, at any
    depth, re-parented or not: children inherit the environment)."""
    needle = token.encode()
    out = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if needle in (d / "environ").read_bytes() and alive(int(d.name)):
                out.add(int(d.name))
        except OSError:
            continue
    return out


def kill_at(cmd: list[str], env: dict, delay: float, timeout: float = 60.0,
            sig: int = 9) -> tuple[set, set]:
    """Start ``cmd``, signal it (SIGKILL) ``delay`` s after its first child process appears.

    Returns (the processes it had started, those still alive 5 s after the kill).
    Whatever is left is killed before returning, so a failing test leaves nothing.
    Every process is found by a token in its environment, not by parentage, so a
    child born in the instant before the kill is counted too.
    """
    import os
    import signal
    import subprocess
    import time
    import uuid

    token = f"FALM_KILL_TOKEN={uuid.uuid4().hex}"
    env = dict(env, FALM_KILL_TOKEN=token.split("=", 1)[1])
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    seen: set[int] = set()
    end = time.monotonic() + timeout
    while time.monotonic() < end and not seen and proc.poll() is None:
        seen = descendants(proc.pid)
        time.sleep(0.002)
    if not seen:
        proc.kill()
        proc.wait()
        raise AssertionError(f"{cmd[:4]} started no child process within {timeout} s")
    kill_time = time.monotonic() + delay
    while time.monotonic() < kill_time:
        seen |= descendants(proc.pid)
        time.sleep(0.005)
    proc.send_signal(sig)
    proc.wait(timeout=30)
    seen |= carrying(token)
    end = time.monotonic() + 5
    left = carrying(token)
    while left and time.monotonic() < end:
        time.sleep(0.05)
        left = carrying(token)
    for pid in left:  # leave nothing behind, even when the assertion fails
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return seen, left
