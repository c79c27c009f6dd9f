"""Every test here runs real rclpy nodes in real processes: marked ``ros`` (``scripts/test --quick`` skips them)."""

import pytest


def pytest_collection_modifyitems(items):
    for item in items:
        if "/tests/ros/" in str(item.fspath):
            item.add_marker(pytest.mark.ros)


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load) the numba decision kernels once, here, before any node process starts: after an edit
    of agrl_ros/kernel.py every node would compile them at its first import, several at once, and miss the
    tests' start-up bounds."""
    import agrl_ros.kernel  # noqa: F401
