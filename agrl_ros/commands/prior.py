"""Global attribution prior of a trained KAN policy (paper eq. 14-15): the gate initialisation for AGRL.

Runs the policy greedily for ``--states`` M decisions (or samples M states from the run's replay buffer
with ``--source replay``), computes the LRP-KAN relevance of the greedy action in each, and writes
u_i = mean_m |r_i^(m)| with ``save_prior``. ``agrl train --method agrl --prior OUT`` then min-max scales it
and takes its logit (eq. 16-17) to initialise the PAE-KAN gate.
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
    parser.add_argument("--checkpoint", required=True, help="a trained KAN-IDRL (or PAE-KAN) checkpoint")
    parser.add_argument("--out", required=True, help="prior file to write")
    parser.add_argument("--states", type=at_least(1), default=2000, help="M, the number of states")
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
    checkpoint: str | Path,
    out: str | Path,
    n_states: int,
    seed: int,
    env_config: dict,
    source: str = "rollout",
    loaded: Any = None,
) -> tuple[Any, torch.Tensor, int]:
    """Eq. 14–15 for a trained KAN checkpoint, saved as a prior file; (checkpoint, u, M). Also used by agrl sweep.

    ``loaded`` is ``load_checkpoint(checkpoint)`` where the caller has read it already."""
    from agrl_ros.attribution import global_importance_of_policy
    from agrl_ros.checkpoint import load_checkpoint, save_prior
    from agrl_ros.commands._args import UsageError
    from agrl_ros.models import PAEKAN
    from agrl_ros.replay import ReplayBuffer

    ckpt = loaded if loaded is not None else load_checkpoint(checkpoint)
    if not isinstance(ckpt.model, PAEKAN):
        raise UsageError(f"{checkpoint}: LRP-KAN needs a KAN policy, this is a {ckpt.config['kind']} network")
    if source == "replay":
        replay = ReplayBuffer.load(Path(checkpoint).with_suffix(".replay.npz"))
        idx = np.random.default_rng(seed).choice(len(replay), size=min(n_states, len(replay)), replace=False)
        states = replay.obs[idx]
    else:
        states = collect_states(ckpt, n_states, seed, env_config)
    importance = global_importance_of_policy(ckpt.model, torch.from_numpy(states))
    extra = {
        "source_checkpoint": str(checkpoint),
        "source_method": ckpt.method,
        "n_states": int(len(states)),
        "state_source": source,
        "seed": seed,
    }
    save_prior(out, importance, feature_names=ckpt.feature_names, scenario=ckpt.scenario, extra=extra)
    return ckpt, importance, len(states)


def main(args: argparse.Namespace) -> int:
    from agrl_ros.checkpoint import load_checkpoint
    from agrl_ros.commands._args import env_overrides

    torch.set_num_threads(1)
    loaded = load_checkpoint(args.checkpoint)
    env = env_overrides(loaded.scenario, args.env)
    ckpt, importance, n_states = make_prior(
        args.checkpoint, args.out, args.states, args.seed, env, args.source, loaded=loaded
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
