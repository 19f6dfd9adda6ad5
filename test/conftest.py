"""Shared test set-up: the test helpers on the path, and the real ROS 2 when it is there.

``make test`` activates ``../shared/ros`` when it exists and sets
``FALM_REQUIRE_ROS=1``: then a ROS test that cannot import rclpy fails instead of
skipping, so CI cannot pass with the node untested. Without it (a user's clone
with no ROS) the ROS tests skip, saying why.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # bagtools, rostools

REQUIRE_ROS = os.environ.get("FALM_REQUIRE_ROS") == "1"
# a DDS domain of this test session's own: no cross-talk with other ROS on the machine
os.environ.setdefault("ROS_DOMAIN_ID", str(30 + os.getpid() % 150))


def import_rclpy():
    """Import rclpy, or skip (fail under FALM_REQUIRE_ROS) with the reason."""
    try:
        import rclpy  # noqa: F401
        import tf2_msgs.msg  # noqa: F401
    except ImportError as err:
        if REQUIRE_ROS:
            pytest.fail(f"FALM_REQUIRE_ROS=1 but ROS 2 does not import here ({err}); "
                        "activate ../shared/ros or a Jazzy install", pytrace=False)
        pytest.skip(f"rclpy (ROS 2) is not installed here: {err}", allow_module_level=True)
    return sys.modules["rclpy"]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under FALM_REQUIRE_ROS a skipped ROS test is a failure."""
    outcome = yield
    rep = outcome.get_result()
    if REQUIRE_ROS and rep.skipped and item.get_closest_marker("ros") is not None:
        rep.outcome = "failed"
        rep.longrepr = f"a ROS test skipped under FALM_REQUIRE_ROS=1: {rep.longrepr}"


def pytest_configure(config):
    config.addinivalue_line("markers", "ros: needs a real ROS 2 (rclpy); fails under "
                                       "FALM_REQUIRE_ROS=1 instead of skipping")
