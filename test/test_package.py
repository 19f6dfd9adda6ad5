"""The ament_python package: package.xml, colcon build layout, lint."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def test_package_xml_parses_with_catkin_pkg():
    catkin_pkg = pytest.importorskip("catkin_pkg.package", reason="catkin_pkg not installed")
    pkg = catkin_pkg.parse_package(str(ROOT / "package.xml"))
    assert pkg.name == "falm_monitor" and pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    deps = {d.name for d in pkg.exec_depends}
    assert {"rclpy", "std_msgs", "nav_msgs", "geometry_msgs", "diagnostic_msgs", "python3-numpy",
            "python3-scipy", "python3-yaml", "python3-rosbags-pip"} <= deps
    assert "python3-pytest" in {d.name for d in pkg.test_depends}


def _colcon() -> str | None:
    exe = BIN / "colcon"
    return str(exe) if exe.exists() else shutil.which("colcon")


@pytest.mark.skipif(_colcon() is None, reason="colcon is not installed")
def test_colcon_build_installs_the_ament_layout(tmp_path):
    ws = tmp_path / "ws"
    (ws / "src").mkdir(parents=True)
    shutil.copytree(ROOT, ws / "src" / "falm_monitor",
                    ignore=shutil.ignore_patterns(".venv", ".git", "build", "install", "log",
                                                  "*.egg-info", "__pycache__", "falm-demo"))
    r = subprocess.run([_colcon(), "build", "--event-handlers", "console_direct+"], cwd=ws,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    inst = ws / "install" / "falm_monitor"
    assert (inst / "lib" / "falm_monitor" / "monitor_node").exists()
    for rel in ("package.xml", "config/monitor.yaml", "launch/monitor.launch.py"):
        assert (inst / "share" / "falm_monitor" / rel).exists(), rel
    assert (inst / "share" / "ament_index" / "resource_index" / "packages" /
            "falm_monitor").exists()


@pytest.mark.skipif(shutil.which("ruff", path=str(BIN)) is None and shutil.which("ruff") is None,
                    reason="ruff is not installed")
def test_style_ruff_with_ament_rules():
    ruff = shutil.which("ruff", path=str(BIN)) or shutil.which("ruff")
    r = subprocess.run([ruff, "check", "falm_monitor", "launch", "setup.py"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:]
