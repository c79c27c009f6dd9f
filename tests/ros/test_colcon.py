"""`colcon build` installs the three executables where `ros2 run agrl_ros NAME` looks for them.

``ros2 run`` resolves ``<prefix>/lib/<package>/<executable>`` with the package prefix from the ament index
(``ament_index_python.get_package_prefix``); the ``ros2`` CLI itself is not installable here, so the test
checks exactly that lookup against a workspace built in a temporary directory, then runs one executable.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EXECUTABLES = ("decision_node", "sim_bridge_node", "trainer_node")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        colcon = Path(shutil.which("colcon") or "colcon")
    ws = tmp_path_factory.mktemp("ws")
    (ws / "src").mkdir()
    (ws / "src" / "agrl_ros").symlink_to(REPO, target_is_directory=True)
    proc = subprocess.run(
        [
            str(colcon),
            "--log-base",
            str(ws / "log"),
            "build",
            "--base-paths",
            str(ws / "src"),
            "--build-base",
            str(ws / "build"),
            "--install-base",
            str(ws / "install"),
        ],
        cwd=ws,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws / "install"


def test_executables_installed_where_ros2_run_finds_them(workspace):
    for name in EXECUTABLES:
        assert (workspace / "agrl_ros" / "lib" / "agrl_ros" / name).is_file(), name
    assert (workspace / "agrl_ros" / "share" / "agrl_ros" / "launch" / "agrl.launch.py").is_file()
    code = (
        "import os\n"
        "from ament_index_python import get_package_prefix\n"
        "prefix = get_package_prefix('agrl_ros')\n"
        "for name in ('decision_node', 'sim_bridge_node', 'trainer_node'):\n"
        "    path = os.path.join(prefix, 'lib', 'agrl_ros', name)\n"
        "    assert os.access(path, os.X_OK), path\n"
        "print(prefix)\n"
    )
    env = {**os.environ, "AMENT_PREFIX_PATH": str(workspace / "agrl_ros")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()) == workspace / "agrl_ros"


def test_installed_executable_starts(workspace):
    """The installed script runs (bad parameter → clean error exit, no traceback): its imports resolve."""
    exe = workspace / "agrl_ros" / "lib" / "agrl_ros" / "decision_node"
    out = subprocess.run(
        [str(exe), "--ros-args", "-p", "checkpoint:=/nonexistent/policy.pt"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 1, out.stdout + out.stderr
    assert "cannot load the initial policy" in out.stderr and "Traceback" not in out.stderr
