"""The node as a process, on whatever rclpy is installed (the card's PyPI wheels too).

``python -m falm_monitor.ros.node`` (what the ``monitor_node`` console script runs):
it starts, says which executor it runs, stops cleanly on SIGINT and SIGTERM; a
bad parameter or a type whose package is missing is one line, never a
traceback; a test session stopped by SIGTERM leaves no node behind.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import have, import_rclpy, spawn
from proctools import alive

import_rclpy()
pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parents[1]


def node_cmd(*ros_args):
    name = f"falm_start_{os.getpid()}_{time.monotonic_ns() % 100000}"
    return [sys.executable, "-m", "falm_monitor.ros.node", "--ros-args", "-r",
            f"__node:={name}", *ros_args]


def read_until(p, text, timeout=60.0):
    """Read the process's output until ``text`` appears (or it ends); return what came.

    Returns as soon as it appears: the minute is for a machine loaded by other suites
    (the node once took over 20 s to start there).
    """
    import selectors

    # the pipe's descriptor read directly: a buffered readline could take two lines
    # from the pipe and hand back one, and the selector would then wait for ever on
    # the line already read into the buffer
    out = b""
    fd = p.stdout.fileno()
    sel = selectors.DefaultSelector()
    sel.register(fd, selectors.EVENT_READ)
    end = time.monotonic() + timeout
    want = text.encode()

    def line_came() -> bool:  # the text and the end of its line
        at = out.find(want)
        return at >= 0 and b"\n" in out[at:]

    while time.monotonic() < end and not line_came():
        if not sel.select(timeout=0.2):
            if p.poll() is not None:
                break
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        out += chunk
    sel.close()
    return out.decode(errors="replace")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_the_node_starts_says_its_executor_and_stops_cleanly(sig):
    p = spawn(node_cmd(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
              cwd=ROOT)
    out = read_until(p, "executor: ")
    assert "executor: events" in out or "executor: single_threaded" in out, out
    os.killpg(p.pid, sig)
    rest, _ = p.communicate(timeout=15)
    assert "Traceback" not in out + rest, out + rest
    assert p.returncode in (0, -sig, 130), (p.returncode, out + rest)


@pytest.mark.parametrize("args, words", [
    (("-p", "window_s:=0.0"), "parameter 'window_s'"),
    (("-p", "executor:=fast"), "parameter 'executor'"),
    (("-p", "amplitude_floor:=1e9"), "can never alarm"),
])
def test_a_bad_parameter_at_start_is_one_line(args, words):
    r = subprocess.run(node_cmd(*args), capture_output=True, text=True, timeout=60, cwd=ROOT)
    err = r.stdout + r.stderr
    assert r.returncode != 0 and "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if words in ln]
    assert lines and all(len(ln) <= 200 for ln in lines), err


_QOS = "/**:\n  ros__parameters:\n    qos_overrides:\n      {topic}:\n        subscription:\n" \
       "          {policy}: {value}\n"
#: params files rcl cannot parse, and qos_overrides rclpy or rcl fail on at start or would
#: ignore without a word: (file text or bytes, or None for a missing file; words of the line)
BAD_FILES = {
    "missing": (None, "not found"),
    "a folder": ("FOLDER", "is a folder"),
    "not UTF-8": (b"\xff\xfe window_s: 2\n", "not UTF-8"),
    "a top-level list": ("- a\n- b\n", "a list at the top level"),
    "ros__parameters null": ("/**:\n  ros__parameters: null\n", "not a mapping"),
    "a value before ros__parameters": ("window_s: 3\n", "not node keys"),
    "over 4 MiB": ("#" * (5 << 20), "more than"),
    "reliability bogus": (_QOS.format(topic="/state", policy="reliability", value="bogus"),
                          "give one of reliable"),
    "depth -1": (_QOS.format(topic="/state", policy="depth", value="-1"), "whole number"),
    "depth 2^40": (_QOS.format(topic="/state", policy="depth", value=str(2**40)),
                   "whole number"),
    "a misspelt policy": (_QOS.format(topic="/state", policy="relaibility",
                                      value="reliable"), "did you mean 'reliability'"),
    "liveliness": (_QOS.format(topic="/state", policy="liveliness", value="automatic"),
                   "not liveliness"),
    "a relative topic": (_QOS.format(topic="state", policy="depth", value="5"),
                         "fully qualified"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_a_params_file_the_node_cannot_use_is_one_line(tmp_path, case):
    """rcl and rclpy would stop the node with a traceback (or ignore the setting without
    a word): the node refuses at start in one line naming the file or the parameter."""
    body, words = BAD_FILES[case]
    f = tmp_path / "p.yaml"
    if body == "FOLDER":
        f.mkdir()
    elif isinstance(body, bytes):
        f.write_bytes(body)
    elif body is not None:
        f.write_text(body)
    r = subprocess.run(node_cmd("--params-file", str(f)), capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    err = r.stdout + r.stderr
    assert r.returncode != 0 and "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if words in ln]
    assert len(lines) == 1 and len(lines[0]) <= 200, err


@pytest.mark.skipif(have("tf2_msgs"), reason="tf2_msgs is installed here: nothing is missing")
def test_a_tf_message_state_without_tf2_msgs_is_one_line_naming_the_package():
    r = subprocess.run(node_cmd("-p", "state_type:=tf2_msgs/msg/TFMessage",
                                "-p", "state_tf_child:=base_link", "-p", "components:=[position]"),
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    err = r.stdout + r.stderr
    assert r.returncode != 0 and "Traceback" not in err, err
    assert "ros-jazzy-tf2-msgs" in err and "tf2_msgs" in err, err


def test_a_test_session_stopped_by_sigterm_leaves_no_node(tmp_path):
    """A CI time-out sends SIGTERM to pytest: the node it started must not survive it."""
    pid_file = tmp_path / "pid"
    (tmp_path / "test_child.py").write_text(textwrap.dedent(f"""
        import os, subprocess, sys, time
        from conftest import spawn

        def test_sleeps():
            p = spawn({node_cmd()!r}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            open({str(pid_file) + ".tmp"!r}, "w").write(str(p.pid))
            os.replace({str(pid_file) + ".tmp"!r}, {str(pid_file)!r})  # whole, or absent
            time.sleep(120)
    """))
    for helper in ("conftest.py", "simd.py"):  # the conftest and what it imports
        (tmp_path / helper).write_text((ROOT / "test" / helper).read_text())
    child = subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-p", "no:launch_testing",
                              "-p", "no:launch_ros", "-p", "no:cacheprovider",
                              str(tmp_path / "test_child.py")], cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    end = time.monotonic() + 60
    while time.monotonic() < end and not pid_file.exists():
        time.sleep(0.2)
    assert pid_file.exists(), child.stdout.read() if child.poll() is not None else "no pid"
    pid = int(pid_file.read_text())
    time.sleep(1.0)
    child.send_signal(signal.SIGTERM)
    child.communicate(timeout=30)
    end = time.monotonic() + 15
    while time.monotonic() < end and alive(pid):
        time.sleep(0.2)
    assert not alive(pid), "the node outlived the test session"
