"""Test-wide settings.

ROS traffic stays on loopback and every test run gets its own DDS domain, so parallel runs (and a
developer's own ROS graph) never hear each other. Set before any test imports rclpy or starts a node
process; child processes inherit it.
"""

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 50))
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")
