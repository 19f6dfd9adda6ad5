"""The node as a user runs it: ``ros2 run`` and ``ros2 launch`` from a colcon build.

Clean shutdown on SIGINT and SIGTERM (no traceback), the launch file's
arguments, ``ros2 param describe`` and ``ros2 node info``. Every ros2 CLI call
uses ``--no-daemon``, so no daemon outlives the tests.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import import_rclpy, needs, spawn

import_rclpy()
pytestmark = [pytest.mark.ros, *needs("launch", "ros2cli")]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    """The package built with colcon into a workspace; the environment that sources it."""
    ws = tmp_path_factory.mktemp("ws")
    shutil.copytree(ROOT, ws / "src" / "falm_monitor",
                    ignore=shutil.ignore_patterns(".venv", ".git", "build", "install", "log",
                                                  "*.egg-info", "__pycache__", "falm-demo"))
    colcon = shutil.which("colcon", path=str(Path(sys.executable).parent)) or \
        shutil.which("colcon")
    if colcon is None:
        pytest.skip("colcon is not installed (make test installs it)")
    r = subprocess.run([colcon, "build"], cwd=ws, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = subprocess.run(["bash", "-c", f". {ws}/install/setup.sh && env -0"],
                         capture_output=True, check=True).stdout
    env = dict(kv.split("=", 1) for kv in out.decode().split("\0") if "=" in kv)
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"  # python3 = this venv
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start(env, *cmd):
    return spawn(list(cmd), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                 text=True)


def ros2(env, *args, timeout=30):
    return subprocess.run(["ros2", *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def wait_for_node(env, name, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r = ros2(env, "node", "list", "--no-daemon")
        if name in r.stdout.split():
            return True
        time.sleep(0.3)
    return False


def stop(proc, sig, timeout=15):
    # to the process group, as a terminal (Ctrl-C) or a service manager (stop) sends it
    os.killpg(proc.pid, sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"did not stop on {sig!r}: {out[-2000:]}")
    return proc.returncode, out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ros2_run_starts_shows_and_stops_cleanly(ros_env, sig):
    # a node name of its own: the in-process node tests of this session ran nodes
    # named falm_monitor in the same DDS domain, and a graph that still lists one of
    # them (discovery is not instantaneous) would answer `ros2 node info` for it
    name = f"falm_run_{sig.name.lower()}_{os.getpid()}"
    p = start(ros_env, "ros2", "run", "falm_monitor", "monitor_node", "--ros-args",
              "-r", f"__node:={name}", "-r", "state:=/nav/odom", "-p", "window_s:=3.0")
    try:
        assert wait_for_node(ros_env, f"/{name}")
        info = ros2(ros_env, "node", "info", f"/{name}", "--no-daemon").stdout
        assert "/nav/odom: nav_msgs/msg/Odometry" in info, info
        assert "/falm/alarm: std_msgs/msg/Bool" in info and "/diagnostics" in info
        d = ros2(ros_env, "param", "describe", f"/{name}", "window_s", "--no-daemon")
        assert "[s]" in d.stdout and "range [0.001, 1e+06]" in d.stdout, d.stdout
        g = ros2(ros_env, "param", "get", f"/{name}", "window_s", "--no-daemon")
        assert "3.0" in g.stdout
    finally:
        rc, out = stop(p, sig)
    assert "Traceback" not in out, out
    assert rc in (0, -signal.SIGINT, 130, -signal.SIGTERM), (rc, out)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ros2_launch_with_its_arguments_stops_cleanly(ros_env, tmp_path, sig):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("/**:\n  ros__parameters:\n    window_s: 4.0\n")
    p = start(ros_env, "ros2", "launch", "falm_monitor", "monitor.launch.py",
              f"config:={cfg}", "namespace:=robot7", "state_topic:=/nav/state",
              "reference_topic:=/guidance/ref", "use_sim_time:=true")
    try:
        assert wait_for_node(ros_env, "/robot7/falm_monitor")
        info = ros2(ros_env, "node", "info", "/robot7/falm_monitor", "--no-daemon").stdout
        assert "/nav/state" in info and "/guidance/ref" in info
        assert "/robot7/falm/alpha" in info
        g = ros2(ros_env, "param", "get", "/robot7/falm_monitor", "window_s", "--no-daemon")
        assert "4.0" in g.stdout
        g = ros2(ros_env, "param", "get", "/robot7/falm_monitor", "use_sim_time",
                 "--no-daemon")
        assert "True" in g.stdout
    finally:
        rc, out = stop(p, sig)
    assert "Traceback" not in out, out[-3000:]
    if sig == signal.SIGINT:  # launch reports its process; on SIGTERM it exits at once
        assert "process has finished cleanly" in out, out[-3000:]
    import re

    pid = int(re.search(r"process started with pid \[(\d+)\]", out).group(1))
    end = time.monotonic() + 10
    while time.monotonic() < end and Path(f"/proc/{pid}").exists() and \
            Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z":
        time.sleep(0.1)
    assert not Path(f"/proc/{pid}").exists() or \
        Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z", "the node outlived launch"


def test_lifecycle_executable_is_installed(ros_env):
    r = ros2(ros_env, "pkg", "executables", "falm_monitor")
    assert "monitor_lifecycle_node" in r.stdout and "monitor_node" in r.stdout


def _calibrated_params(tmp_path):
    """A params file as falm calibrate writes it (the same writer), keyed /**."""
    from falm_monitor.config import MonitorConfig, config_to_yaml

    cfg = MonitorConfig().with_values(window_s=83.5, amplitude_floor=5.8, warning_sigma=7.25)
    f = tmp_path / "params.yaml"
    f.write_text(config_to_yaml(cfg))
    assert f.read_text().startswith("/**:")
    return f


def test_ros2_launch_in_a_namespace_reads_calibrates_params_file(ros_env, tmp_path):
    f = _calibrated_params(tmp_path)
    p = start(ros_env, "ros2", "launch", "falm_monitor", "monitor.launch.py", f"config:={f}",
              "namespace:=veh1")
    try:
        assert wait_for_node(ros_env, "/veh1/falm_monitor")
        for name, want in (("window_s", "83.5"), ("amplitude_floor", "5.8"),
                           ("warning_sigma", "7.25")):
            g = ros2(ros_env, "param", "get", "/veh1/falm_monitor", name, "--no-daemon")
            assert f"Double value is: {want}" in g.stdout, (name, g.stdout)
    finally:
        stop(p, signal.SIGINT)


def test_ros2_run_under_another_name_reads_it_too_and_refuses_a_typo(ros_env, tmp_path):
    f = _calibrated_params(tmp_path)
    name = f"falm_b_{os.getpid()}"
    p = start(ros_env, "ros2", "run", "falm_monitor", "monitor_node", "--ros-args",
              "-r", f"__node:={name}", "--params-file", str(f))
    try:
        assert wait_for_node(ros_env, f"/{name}")
        g = ros2(ros_env, "param", "get", f"/{name}", "window_s", "--no-daemon")
        assert "Double value is: 83.5" in g.stdout, g.stdout
    finally:
        stop(p, signal.SIGINT)
    for body, words in (("    windw_s: 2.0\n", "did you mean 'window_s'"),
                        ("    window_s: 2.0\n    window_s: 3.0\n", "appears twice")):
        bad = tmp_path / "bad.yaml"
        bad.write_text("/**:\n  ros__parameters:\n" + body)
        r = subprocess.run(["ros2", "run", "falm_monitor", "monitor_node", "--ros-args",
                            "-r", f"__node:={name}", "--params-file", str(bad)], env=ros_env,
                           capture_output=True, text=True, timeout=60)
        err = r.stdout + r.stderr
        lines = [ln for ln in err.splitlines() if words in ln]
        assert r.returncode != 0 and "Traceback" not in err, err
        assert len(lines) == 1 and len(lines[0]) <= 200, err


def test_ros2_launch_lifecycle_autostarts_through_configure_and_activate(ros_env, tmp_path):
    f = _calibrated_params(tmp_path)
    p = start(ros_env, "ros2", "launch", "falm_monitor", "monitor.launch.py", f"config:={f}",
              "namespace:=veh2", "lifecycle:=true")
    try:
        assert wait_for_node(ros_env, "/veh2/falm_monitor")
        end, state = time.monotonic() + 20, ""
        while time.monotonic() < end and "active" not in state.split("label=")[-1][:10]:
            state = ros2(ros_env, "service", "call", "/veh2/falm_monitor/get_state",
                         "lifecycle_msgs/srv/GetState").stdout
            time.sleep(0.3)
        assert "label='active'" in state, state
        g = ros2(ros_env, "param", "get", "/veh2/falm_monitor", "window_s", "--no-daemon")
        assert "Double value is: 83.5" in g.stdout, g.stdout
    finally:
        stop(p, signal.SIGINT)
