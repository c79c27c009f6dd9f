"""Global attribution prior of a trained KAN policy (paper eq. 14-15): the gate initialisation for AGRL.

Runs the policy greedily for ``--states`` M decisions (or samples M states from the run's replay buffer
with ``--source replay``), computes the LRP-KAN relevance of the greedy action in each, and writes
u_i = mean_m |r_i^(m)| with ``save_prior``. ``agrl train --method agrl --prior OUT`` then min-max scales it
and takes its logit (eq. 16-17) to initialise the PAE-KAN gate.

``--checkpoint`` may name several trained runs of one scenario (issue 20 item 4: 4,000 states over 3 seeds):
the M states are split among them as evenly as possible (the first ones take the remainder), each policy
contributes its own greedy states and relevances, and u is the mean of |r| over all M (eq. 15 over the pooled
states). One checkpoint is the paper's stage 1 as before.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agrl_ros.commands._args import add_env_argument, at_least


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        required=True,
        nargs="+",
        help="a trained KAN-IDRL (or PAE-KAN) checkpoint, or several of one scenario (M split among them)",
    )
    parser.add_argument("--out", required=True, help="prior file to write")
    parser.add_argument("--states", type=at_least(1), default=2000, help="M, the number of states (in all)")
    parser.add_argument(
        "--source",
        choices=("rollout", "replay"),
        default="rollout",
        help="rollout: states of greedy episodes; replay: states sampled from the run's replay buffer",
    )
    parser.add_argument("--seed", type=int, default=12345, help="seed of the rollout episodes (or the replay sample)")
    add_env_argument(parser, ["road_engine=fast"])


def collect_states(checkpoint, n_states: int, seed: int, env_config: dict) -> np.ndarray:
    """M states visited by the greedy policy, over as many episodes as it takes."""
    from agrl_ros.evaluation import greedy_policy
    from agrl_ros.training import make_env

    act = greedy_policy(checkpoint.model)
    env = make_env(checkpoint.scenario, env_config)
    states, episode = [], 0
    try:
        while len(states) < n_states:
            obs, _ = env.reset(seed=seed + episode)
            episode += 1
            done = False
            while not done and len(states) < n_states:
                states.append(obs)
                obs, _, terminated, truncated, _ = env.step(act(obs))
                done = terminated or truncated
    finally:
        env.close()
    return np.stack(states).astype(np.float32)


def make_prior(
    checkpoint: str | Path | list[str | Path],
    out: str | Path,
    n_states: int,
    seed: int,
    env_config: dict,
    source: str = "rollout",
    loaded: Any = None,
) -> tuple[Any, torch.Tensor, int]:
    """Eq. 14–15 for a trained KAN checkpoint, saved as a prior file; (checkpoint, u, M). Also used by agrl sweep.

    ``checkpoint`` may be a list of several (the module docstring); the first is returned. ``loaded`` is
    ``load_checkpoint(checkpoint)`` of a single checkpoint where the caller has read it already."""
    from agrl_ros.checkpoint import load_checkpoint, save_prior

    paths = list(checkpoint) if isinstance(checkpoint, list | tuple) else [checkpoint]
    if len(paths) > 1:
        return _pooled_prior(paths, out, n_states, seed, env_config, source)
    ckpt = loaded if loaded is not None else load_checkpoint(paths[0])
    importance, n = _importance(ckpt, paths[0], n_states, seed, env_config, source)
    extra = {
        "source_checkpoint": str(paths[0]),
        "source_method": ckpt.method,
        "n_states": n,
        "state_source": source,
        "seed": seed,
    }
    save_prior(out, importance, feature_names=ckpt.feature_names, scenario=ckpt.scenario, extra=extra)
    return ckpt, importance, n


def _importance(ckpt: Any, path: str | Path, n_states: int, seed: int, env_config: dict, source: str):
    """(u of eq. 15 over the policy's M states, M) for one loaded KAN checkpoint."""
    from agrl_ros.attribution import global_importance_of_policy
    from agrl_ros.commands._args import UsageError
    from agrl_ros.models import PAEKAN
    from agrl_ros.replay import ReplayBuffer

    if not isinstance(ckpt.model, PAEKAN):
        raise UsageError(f"{path}: LRP-KAN needs a KAN policy, this is a {ckpt.config['kind']} network")
    if source == "replay":
        replay = ReplayBuffer.load(Path(path).with_suffix(".replay.npz"))
        idx = np.random.default_rng(seed).choice(len(replay), size=min(n_states, len(replay)), replace=False)
        states = replay.obs[idx]
    else:
        states = collect_states(ckpt, n_states, seed, env_config)
    return global_importance_of_policy(ckpt.model, torch.from_numpy(states)), int(len(states))


def _pooled_prior(
    paths: list[str | Path], out: str | Path, n_states: int, seed: int, env_config: dict, source: str
) -> tuple[Any, torch.Tensor, int]:
    """Eq. 15 over the states of several policies: M split among them, u the mean of |r| over all states."""
    from agrl_ros.checkpoint import load_checkpoint, save_prior
    from agrl_ros.commands._args import UsageError

    if n_states < len(paths):
        raise UsageError(f"--states {n_states}: fewer states than the {len(paths)} checkpoints to take them from")
    loaded = [load_checkpoint(p) for p in paths]
    first = loaded[0]
    for path, ckpt in zip(paths[1:], loaded[1:], strict=True):
        if (ckpt.scenario, tuple(ckpt.feature_names)) != (first.scenario, tuple(first.feature_names)):
            raise UsageError(f"{path}: a {ckpt.scenario} policy, {paths[0]} one of {first.scenario}: one scenario")
    shares = [n_states // len(paths) + (i < n_states % len(paths)) for i in range(len(paths))]
    parts = [_importance(c, p, n, seed, env_config, source) for c, p, n in zip(loaded, paths, shares, strict=True)]
    counts = [n for _, n in parts]
    importance = sum(u.double() * n for u, n in parts) / sum(counts)  # the mean of |r| over the pooled states
    extra = {
        "source_checkpoints": [str(p) for p in paths],
        "source_methods": [c.method for c in loaded],
        "n_states": sum(counts),
        "states_per_checkpoint": counts,
        "state_source": source,
        "seed": seed,
    }
    importance = importance.float()
    save_prior(out, importance, feature_names=first.feature_names, scenario=first.scenario, extra=extra)
    return first, importance, sum(counts)


def main(args: argparse.Namespace) -> int:
    from agrl_ros.checkpoint import load_checkpoint
    from agrl_ros.commands._args import env_overrides

    torch.set_num_threads(1)
    loaded = load_checkpoint(args.checkpoint[0])
    env = env_overrides(loaded.scenario, args.env)
    checkpoint = args.checkpoint[0] if len(args.checkpoint) == 1 else args.checkpoint
    ckpt, importance, n_states = make_prior(
        checkpoint,
        args.out,
        args.states,
        args.seed,
        env,
        args.source,
        loaded=loaded if len(args.checkpoint) == 1 else None,
    )
    top = torch.argsort(importance, descending=True)[:8].tolist()
    print(
        json.dumps(
            {
                "out": args.out,
                "n_states": n_states,
                "top_features": [[ckpt.feature_names[i], round(float(importance[i]), 5)] for i in top],
            }
        )
    )
    return 0
