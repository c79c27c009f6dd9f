"""Every test here runs real rclpy nodes in real processes: marked ``ros`` (``scripts/test --quick`` skips them)."""

import pytest


def pytest_collection_modifyitems(items):
    for item in items:
        if "/tests/ros/" in str(item.fspath):
            item.add_marker(pytest.mark.ros)
