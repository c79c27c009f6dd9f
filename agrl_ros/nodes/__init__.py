"""ROS 2 nodes: thin rclpy adapters over the learning core. Only this package imports rclpy.

A node program (``python -m agrl_ros.nodes.NAME``, or its console script) ends by the default action of SIGINT
while it is still importing: Python's KeyboardInterrupt would land inside some import and print its traceback.
Until ``run_node`` takes over, there is nothing to clean up, so Ctrl-C then ends the process at once and
silently (status -2, 130 in a shell), as a C++ ROS node does. An inherited SIG_IGN is kept.
"""

import os
import signal
import sys
import threading

NODE_PROGRAMS = frozenset({"decision_node", "sim_bridge_node", "trainer_node", "recorder_node", "echo_node"})


def started_as_node_program() -> bool:
    """True while this package is imported to run a node: with ``python -m`` the first argument is "-m" while
    the module is being located (that is when its package is imported); a console script is named after its
    node (setup.py, ``ros2 run``)."""
    first = sys.argv[0] if sys.argv else ""
    return first == "-m" or os.path.basename(first) in NODE_PROGRAMS


if (
    started_as_node_program()
    and threading.current_thread() is threading.main_thread()
    and signal.getsignal(signal.SIGINT) is signal.default_int_handler
):
    signal.signal(signal.SIGINT, signal.SIG_DFL)
