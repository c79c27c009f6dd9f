"""Record agrl topics to a rosbag2 bag (MCAP, Jazzy typestore) that `ros2 bag play` and the trainer read.

``agrl record runs/bag1 --until-done`` records the default topics (observation, maneuver, step, replay,
episode, spec, checkpoint, clock) until the bridge announces it is done; ``--topics replay step`` picks
topics by key, ``--duration`` stops after a time. Every message is flushed as it is written, so a recorder
that is killed leaves a truncated bag the offline trainer still trains on (with a warning). Stop with
Ctrl-C for a complete, indexed bag. Train on it: ``trainer_node --ros-args -p mode:=offline -p bag:=runs/bag1``.

A bag holds what was published after the recorder subscribed: start it before the bridge, or start the bridge
with ``-p wait_for_recorder:=true`` (it then waits for the recorder before its first step). A bridge always
waits for a recorder that is already running.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agrl_ros.commands._args import ros_namespace
    from msg_spec import TOPICS

    parser.add_argument("output", help="bag directory to create (must not exist)")
    parser.add_argument(
        "--topics",
        nargs="*",
        default=None,
        choices=sorted(TOPICS),
        metavar="KEY",
        help=f"topic keys (default: the loop's); one of {', '.join(sorted(TOPICS))}",
    )
    parser.add_argument("--namespace", type=ros_namespace, default="/agrl", help="namespace of the loop to record")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = never)")
    parser.add_argument("--until-done", action="store_true", help="stop when the sim bridge reports it is done")


def main(args: argparse.Namespace) -> int:
    from agrl_ros.nodes.processes import ensure_ros_env, ros_args
    from agrl_ros.nodes.recorder_node import DEFAULT_TOPICS
    from agrl_ros.nodes.recorder_node import main as recorder_main

    ensure_ros_env()
    params = {
        "output": args.output,
        "topics": list(args.topics or DEFAULT_TOPICS),
        "duration_s": float(args.duration),
        "until_done": bool(args.until_done),
    }
    return recorder_main(["agrl-record", *ros_args(params, args.namespace)])
