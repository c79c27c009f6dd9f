"""Run scenario episodes with a simple policy, print each episode's metrics, optionally record a GIF/video.

Example: ``agrl sim --scenario merging --episodes 2 --policy random --video /tmp/merging.gif``. Rendering is
offscreen (SDL_VIDEODRIVER=dummy, render_mode="rgb_array"); one frame per simulation sub-step.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=("lane-change", "yielding", "merging"), default="lane-change")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--policy", choices=("keep", "random", "expert"), default="keep",
                        help="keep: always lane keep (the safe action); random: uniform over the actions; "
                             "expert: the scenario's rule-based driver (sim_bridge.reference)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--video", default=None,
                        help="write the episodes here: .gif (always), .mp4 only if imageio can without ffmpeg")
    parser.add_argument("--fps", type=float, default=10.0, help="frames per second of the video")
    parser.add_argument("--frame-skip", type=int, default=1, help="keep every n-th sub-step frame")
    parser.add_argument("--max-steps", type=int, default=None, help="cut each episode after this many decisions")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                        help='config overrides, e.g. --set simulation_frequency=10 reward=\'{"alpha1": 0.2}\'')
    parser.add_argument("--json", action="store_true", help="print one JSON object per episode instead of a table")


def _overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main(args: argparse.Namespace) -> int:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import numpy as np

    import sim_bridge
    from sim_bridge.metrics import EpisodeMetrics
    from sim_bridge.reference import make_policy

    env = sim_bridge.make(args.scenario, render_mode="rgb_array" if args.video else None, **_overrides(args.set))
    base = env.unwrapped
    frames: list[np.ndarray] | None = [] if args.video else None
    base.frame_sink = frames
    policy = make_policy(args.policy, env, args.seed)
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
            print(f"episode {episode}: return {row['return']:.2f}  success {row['success']}  collision "
                  f"{row['collision']}  steps {row['steps']}  avg_speed {row['avg_speed']:.1f} m/s  safety "
                  f"{row['safety_cost']:.2f}  comfort {row['comfort_cost']:.2f}  merge {row['merge_cost']:.2f}")
    env.close()
    if frames is not None:
        return _write_video(args.video, frames[:: max(args.frame_skip, 1)], args.fps)
    return 0


def _write_video(path: str, frames: list, fps: float) -> int:
    import imageio.v2 as imageio

    if not frames:
        print("agrl sim: no frames to write", file=sys.stderr)
        return 1
    try:
        if path.lower().endswith(".gif"):
            imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
        else:
            imageio.mimsave(path, frames, fps=fps)
    except Exception as error:  # e.g. mp4 without an ffmpeg backend
        print(f"agrl sim: cannot write {path} ({error}); use a .gif path", file=sys.stderr)
        return 1
    print(f"wrote {len(frames)} frames to {path}")
    return 0
