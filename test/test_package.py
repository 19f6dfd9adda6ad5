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


#: Python modules of ROS packages (the rosdep key is the package's name)
ROS_MODULES = {"rclpy", "std_msgs", "nav_msgs", "geometry_msgs", "sensor_msgs", "tf2_msgs",
               "diagnostic_msgs", "rcl_interfaces", "lifecycle_msgs", "builtin_interfaces",
               "rosgraph_msgs", "launch", "launch_ros", "ament_index_python"}
#: third-party modules the package imports at run time, and their rosdep keys
PYTHON_KEYS = {"numpy": "python3-numpy", "scipy": "python3-scipy", "yaml": "python3-yaml",
               "rosbags": "python3-rosbags-pip", "matplotlib": "python3-matplotlib",
               "tqdm": "python3-tqdm",
               # rosbags' own dependencies (its storage readers): installed with it
               "lz4": "python3-rosbags-pip", "apsw": "python3-rosbags-pip"}
#: optional extras, imported only by the features that need them (setup.py extras), and
#: zstd (Python 3.14's compression.zstd, or the backport rosbags itself depends on)
OPTIONAL = {"pyulog", "dask", "distributed", "pyarrow", "compression", "backports"}


def _imports(paths) -> set[str]:
    import ast

    out = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                out |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                out.add(node.module.split(".")[0])
    return out


def test_package_xml_names_every_ros_and_python_package_the_code_imports():
    """rosdep installs what package.xml names: every import, and every message type read."""
    import xml.etree.ElementTree as ET

    from falm_monitor.interfaces import MESSAGE_TYPES

    root = ET.parse(ROOT / "package.xml").getroot()
    exec_deps = {e.text for e in root.iter("exec_depend")}
    files = list((ROOT / "falm_monitor").rglob("*.py")) + list((ROOT / "launch").glob("*.py"))
    stdlib = set(sys.stdlib_module_names) | {"falm_monitor", "__future__"}
    used = _imports(files) - stdlib
    unknown = used - ROS_MODULES - set(PYTHON_KEYS) - OPTIONAL
    assert not unknown, f"imported, with no rosdep key known to this test: {unknown}"
    ros = (used & ROS_MODULES) | {t.split("/")[0] for t in MESSAGE_TYPES}  # node: msg_class
    ros |= {"lifecycle_msgs"}  # rclpy.lifecycle's services
    missing = sorted((ros | {PYTHON_KEYS[m] for m in used & set(PYTHON_KEYS)}) - exec_deps)
    assert not missing, f"package.xml lacks <exec_depend> for {missing}"
