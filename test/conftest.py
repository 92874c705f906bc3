"""Shared fixtures for the system tests (real rclpy, real DDS, real processes).

Every test session gets a ROS_DOMAIN_ID of its own and discovery limited to this machine,
so two test runs, or a test and a demo, never see each other's nodes. Child processes
inherit that environment.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
if "EXO_TEST_DOMAIN_FIXED" not in os.environ:
    os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 200)


def _workspace_built() -> bool:
    try:
        import rclpy  # noqa: F401

        import exo_msgs.msg  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture
def ros_node(request):
    """rclpy initialised (default context) and a node in the test process; shut down after the test."""
    import rclpy

    if not _workspace_built():
        raise RuntimeError("the workspace is not built/sourced: run the tests through `make test`")
    rclpy.init()
    name = "".join(c if c.isalnum() else "_" for c in request.node.name)[:40]
    node = rclpy.create_node("test_" + name)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
