"""Run scenario episodes with a simple policy, print each episode's metrics, optionally record a GIF/video.

Example: ``agrl sim --scenario merging --episodes 2 --policy random --video /tmp/merging.gif``. Rendering is
offscreen (SDL_VIDEODRIVER=dummy, render_mode="rgb_array"); one frame per simulation sub-step.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from agrl_ros.commands._args import UsageError, add_env_argument, at_least, env_overrides, positive_number


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario", choices=("lane-change", "yielding", "merging"), default="lane-change", help="paper §4 scenario"
    )
    parser.add_argument("--episodes", type=at_least(1), default=1, help="episodes to run")
    parser.add_argument(
        "--policy",
        choices=("keep", "random", "expert"),
        default="keep",
        help="keep: always lane keep (the safe action); random: uniform over the actions; "
        "expert: the scenario's rule-based driver (sim_bridge.reference)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="episode i is reset with seed + i (and seeds --policy random)"
    )
    parser.add_argument(
        "--video", default=None, help="write the episodes here: .gif (always), .mp4 only if imageio can without ffmpeg"
    )
    parser.add_argument("--fps", type=positive_number, default=10.0, help="frames per second of the video")
    parser.add_argument("--frame-skip", type=at_least(1), default=1, help="keep every n-th sub-step frame")
    parser.add_argument("--max-steps", type=at_least(1), default=None, help="cut each episode after this many steps")
    add_env_argument(parser, old="--set")  # --set was this command's scenario option before 0.1
    parser.add_argument("--json", action="store_true", help="print one JSON object per episode instead of a table")


class _FrameWriter:
    """Streams every n-th rendered frame to the video file (a long GIF never sits in memory)."""

    def __init__(self, path: str, fps: float, skip: int) -> None:
        import imageio.v2 as imageio

        gif = path.lower().endswith(".gif")
        try:
            self.writer = (
                imageio.get_writer(path, duration=1000.0 / fps, loop=0) if gif else imageio.get_writer(path, fps=fps)
            )
        except Exception as error:  # no backend for the extension (mp4 without ffmpeg), or an unwritable path
            advice = "" if gif else "; .gif always works"
            raise UsageError(f"cannot write {path} ({error}){advice}") from None
        self.skip, self.seen, self.frames = skip, 0, 0

    def append(self, frame: Any) -> None:
        if self.seen % self.skip == 0:
            self.writer.append_data(frame)
            self.frames += 1
        self.seen += 1

    def close(self) -> None:
        self.writer.close()


def main(args: argparse.Namespace) -> int:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import sim_bridge
    from sim_bridge.metrics import EpisodeMetrics
    from sim_bridge.reference import make_policy

    config = env_overrides(args.scenario, args.env)
    writer = _FrameWriter(args.video, args.fps, args.frame_skip) if args.video else None  # fails before simulating
    env = sim_bridge.make(args.scenario, render_mode="rgb_array" if args.video else None, **config)
    env.unwrapped.frame_sink = writer
    policy = make_policy(args.policy, env, args.seed)
    try:
        for episode in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + episode)
            metrics = EpisodeMetrics()
            done, steps = False, 0
            while not done:
                obs, reward, terminated, truncated, info = env.step(policy(obs))
                metrics.add(reward, info)
                steps += 1
                done = terminated or truncated or (args.max_steps is not None and steps >= args.max_steps)
            row = {"episode": episode, **metrics.summary()}
            if args.json:
                print(json.dumps(row))
            else:
                print(
                    f"episode {episode}: return {row['return']:.2f}  success {row['success']}  collision "
                    f"{row['collision']}  steps {row['steps']}  avg_speed {row['avg_speed']:.1f} m/s  safety "
                    f"{row['safety_cost']:.2f}  comfort {row['comfort_cost']:.2f}  merge {row['merge_cost']:.2f}"
                )
    finally:
        env.close()
        if writer is not None:
            writer.close()
    if writer is not None:
        print(f"wrote {writer.frames} frames to {args.video}", file=sys.stderr)
    return 0
