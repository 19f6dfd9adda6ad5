"""Shared test set-up: the test helpers on the path, the real ROS 2, no process left.

Two ROS 2 environments, never mixed: ``make test`` runs the suite with the card's
PyPI packages in ``.venv`` (rclpy, the common messages, lifecycle_msgs) and
``FALM_REQUIRE_ROS=1``: a ROS test that cannot import rclpy fails instead of
skipping. What PyPI lacks (tf2_msgs for live TF, launch, ros2cli) marks a test
``fullros``; it skips there naming the package, and runs where a full Jazzy is
sourced (``make test-fullros``: ``../shared/ros`` in CI, a separate venv), where
``FALM_REQUIRE_FULLROS=1`` makes a skip a failure.

Property tests (hypothesis) run a fixed set of generated examples under ``make
test`` (the ``ci`` profile, derandomised: a run on main passes or fails the same
way every time); ``make fuzz`` runs them with fresh random draws and many more
examples (the ``fuzz`` profile) to look for new failures.

Processes the tests start (:func:`spawn`) die with the test session: on SIGTERM
(a CI time-out) the session ends through its teardown, and each child gets
SIGTERM from Linux when the session dies, even by SIGKILL.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # bagtools, rostools

try:
    from hypothesis import settings as _hyp

    _hyp.register_profile("ci", derandomize=True, print_blob=True)
    _hyp.register_profile("fuzz", print_blob=True)  # counts: props.examples
    _hyp.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
except ImportError:  # the test extra not installed: the property tests skip by import
    pass

REQUIRE_ROS = os.environ.get("FALM_REQUIRE_ROS") == "1"
REQUIRE_FULLROS = os.environ.get("FALM_REQUIRE_FULLROS") == "1"
# a DDS domain of each test process's own, on loopback: no cross-talk with other ROS,
# nor between the session's xdist workers, which inherit the controller's environment
# (a default set there once was every worker's: two workers' nodes of one name on one
# domain saw each other's topics, and node tests failed at random)
_BASE = int(os.environ.setdefault("FALM_TEST_DOMAIN_BASE", os.environ.get(
    "ROS_DOMAIN_ID", str(30 + os.getpid() % 60))))
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
os.environ["ROS_DOMAIN_ID"] = str(
    (_BASE + 1 + int(_WORKER[2:])) % 232 if _WORKER[2:].isdigit() else _BASE)
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

#: what a test needs beyond the card's PyPI packages, and the module that shows it
FULLROS = {"tf2_msgs": "tf2_msgs.msg", "launch": "launch_ros", "ros2cli": "ros2cli"}


def import_rclpy():
    """Import rclpy, or skip (fail under FALM_REQUIRE_ROS) with the reason."""
    try:
        import rclpy  # noqa: F401
    except ImportError as err:
        if REQUIRE_ROS or REQUIRE_FULLROS:
            pytest.fail(f"FALM_REQUIRE_ROS=1 but rclpy does not import here ({err}); make test "
                        "installs it from PyPI (the 'ros' extra)", pytrace=False)
        pytest.skip(f"rclpy (ROS 2) is not installed here: {err}; pip install "
                    "'falm_monitor[ros]'", allow_module_level=True)
    return sys.modules["rclpy"]


def have(package: str) -> bool:
    """Whether a ROS package PyPI lacks (a key of :data:`FULLROS`) imports here."""
    import importlib

    try:
        importlib.import_module(FULLROS[package])
    except ImportError:
        return False
    return True


def needs(*packages: str):
    """Mark a test that needs ROS packages PyPI lacks: skip without them, saying which."""
    missing = [p for p in packages if not have(p)]
    reason = (f"needs {', '.join(missing)}, not on PyPI: runs where a full ROS 2 Jazzy is "
              "sourced (make test-fullros)")
    return [pytest.mark.fullros, pytest.mark.skipif(bool(missing) and not REQUIRE_FULLROS,
                                                    reason=reason)]


def needs_or_fail(*packages: str) -> None:
    """Inside a test or fixture: fail under FALM_REQUIRE_FULLROS when a package is missing."""
    missing = [p for p in packages if not have(p)]
    if missing:
        msg = f"needs {', '.join(missing)}, not on PyPI: runs where a full Jazzy is sourced"
        if REQUIRE_FULLROS:
            pytest.fail(f"FALM_REQUIRE_FULLROS=1 but {msg}", pytrace=False)
        pytest.skip(msg)


# -- processes the tests start ------------------------------------------------------------
_CHILDREN: list = []


def _parent_death_sigterm() -> None:  # runs in the child, before exec
    import ctypes
    import signal

    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def spawn(cmd, **kw):
    """Start a process that cannot outlive the test session (module docstring)."""
    import subprocess

    kw.setdefault("start_new_session", True)
    if sys.platform.startswith("linux"):
        kw.setdefault("preexec_fn", _parent_death_sigterm)
    p = subprocess.Popen(cmd, **kw)
    _CHILDREN.append(p)
    return p


def _end_children() -> None:
    import signal

    for p in _CHILDREN:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=5)
            except Exception:  # whatever it is, the next line ends it
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except OSError:
                    pass


def pytest_sessionstart(session):
    """SIGTERM (a CI time-out) ends the session through its teardown, not mid-air.

    The first lines say which SIMD kernels numpy chose on this CPU (a twin's last bit
    depends on them) and the numpy, scipy and Python the report comes from, under -q
    too; once, from the controller of an xdist run.
    """
    import atexit
    import platform
    import signal

    import scipy
    from simd import simd_report

    tr = session.config.pluginmanager.get_plugin("terminalreporter")
    if tr is not None and not hasattr(session.config, "workerinput"):
        tr.write_line(simd_report())
        tr.write_line(f"scipy {scipy.__version__}, Python {platform.python_version()}")

    def on_term(signum, frame):
        _end_children()
        raise KeyboardInterrupt("SIGTERM")

    signal.signal(signal.SIGTERM, on_term)
    atexit.register(_end_children)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under FALM_REQUIRE_ROS a skipped ROS test is a failure."""
    outcome = yield
    rep = outcome.get_result()
    ros = item.get_closest_marker("ros") is not None
    full = item.get_closest_marker("fullros") is not None
    if rep.skipped and ((REQUIRE_ROS and ros and not full) or (REQUIRE_FULLROS and full)):
        rep.outcome = "failed"
        rep.longrepr = f"a ROS test skipped under FALM_REQUIRE_ROS=1: {rep.longrepr}"


def pytest_configure(config):
    config.addinivalue_line("markers", "ros: needs a real ROS 2 (rclpy); fails under "
                                       "FALM_REQUIRE_ROS=1 instead of skipping")
    config.addinivalue_line("markers", "slow: a slow case (make test and make test-fast "
                                       "leave it out; make test-slow and CI run it)")
    config.addinivalue_line("markers", "fullros: needs what PyPI lacks (tf2_msgs, launch, "
                                       "ros2cli); fails under FALM_REQUIRE_FULLROS=1 instead "
                                       "of skipping")
    config.addinivalue_line("markers", "faultmatrix: a case of the fault matrix "
                                       "(test/test_fault_matrix.py); counted at the end")


MATRIX: dict[str, int] = {"tried": 0, "survived": 0}
#: per fault class (the test function), [cases, survived]
CLASSES: dict[str, list[int]] = {}
#: every refusal line the command line printed in this session: (length, line)
REFUSALS: list[tuple[int, str]] = []
_TMP = re.compile(r"/tmp/pytest-of-[^/]+/pytest-\d+/[^/ ]+")


def pytest_runtest_logreport(report):
    if report.when == "call" and "faultmatrix" in report.keywords:
        MATRIX["tried"] += 1
        MATRIX["survived"] += report.passed
        c = CLASSES.setdefault(report.nodeid.split("::")[-1].split("[")[0], [0, 0])
        c[0] += 1
        c[1] += report.passed
    if report.when == "teardown":  # (from the workers too, under xdist)
        for key, value in report.user_properties:
            if key == "refusal_lines":
                REFUSALS.extend((n, line) for n, line in value)


@pytest.fixture(autouse=True)
def _measure_refusals(monkeypatch, request):
    """Measure every ``falm: error:`` line a command prints, less the test's own folder.

    A line over 200 characters fails the test that printed it (the rule: one line,
    the problem and the fix), so every refusal path the suite walks is measured, not
    only those a test asserts on; the session's end reports the count and the longest.
    """
    import falm_monitor.cli as cli_mod
    import falm_monitor.errors as errors

    seen: list[tuple[int, str]] = []

    def recording(text: str, _real=errors.escaped) -> str:
        out = _real(text)
        line = _TMP.sub("", out if out.startswith("falm: error:") else f"falm: error: {out}")
        seen.append((len(line), line))
        return out

    monkeypatch.setattr(cli_mod, "escaped", recording)
    fleet = sys.modules.get("falm_monitor.fleet.cli")
    if fleet is not None:
        monkeypatch.setattr(fleet, "escaped", recording)
    yield
    request.node.user_properties.append(("refusal_lines", seen))
    over = [line for n, line in seen if n > 200]
    if over:
        pytest.fail(f"a refusal line of {len(over[0])} characters (over 200): {over[0]}")


def pytest_terminal_summary(terminalreporter):
    if MATRIX["tried"]:
        terminalreporter.write_line(f"fault matrix: {MATRIX['tried']} cases tried, "
                                    f"{MATRIX['survived']} survived")
        if os.environ.get("HYPOTHESIS_PROFILE") == "fuzz":  # make fuzz: each class
            for name, (n, ok) in sorted(CLASSES.items()):
                terminalreporter.write_line(f"  {name}: {n} cases, {ok} survived")
    if REFUSALS:
        longest = max(REFUSALS)
        terminalreporter.write_line(
            f"refusal lines: {len(REFUSALS)} printed ({len({ln for _, ln in REFUSALS})} "
            f"distinct), the longest {longest[0]} characters (at most 200, each checked)")
