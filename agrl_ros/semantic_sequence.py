"""Paper §5.5: attribution along a continuous semantic driving sequence, trained vs untrained (Table 11, Fig. 9).

The paper shows one sequence: the ego in the leftmost lane while the gap Δx to the front-right vehicle (the
``right_leader`` slot) shrinks, and the LRP-KAN relevance of the right-lane-change action at each frame. Table 11
averages four attribution-change metrics over the three consecutive frame pairs. One sequence is an anecdote, so
here the first such stretch of each held-out episode counts: ``frames`` consecutive decisions of the shipped
lane-change policy, the ego in lane 0 throughout, a right leader present in every frame and its
Δx falling at each step. The same states go through the trained policy and through untrained networks of the
same method (its initial weights, one per seed), and each figure is a mean with a bootstrap 95 % CI over the
sequences (the untrained column: over sequences × seeds).

The metrics are ``exploration.attribution_change``'s, read as the paper reports them: Euclidean distance,
cosine *similarity* (1 − the cosine change), sign-flip rate, and top-5 *overlap* (1 − the top-k change).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from agrl_ros.attribution import lrp
from agrl_ros.exploration import TOP_K, attribution_change
from agrl_ros.seeds import held_out_seed

METRICS = ("euclidean", "cosine", "signflip", "topk")
COLUMNS = ("mean Euclidean distance", "mean cosine similarity", "mean sign-flip rate", "mean top-5 overlap")
PAPER = {"trained": (1.83, 0.79, 0.185, 0.733), "untrained": (1.44, 0.48, 0.352, 0.533)}  # Table 11
ACTION = "lane_right"
SLOT = "right_leader"


@dataclass
class Sequences:
    states: np.ndarray  # [N, frames, F]
    feature_names: tuple[str, ...]
    action_names: tuple[str, ...]
    episodes: int  # episodes searched


def find_sequences(policy: Any, n: int, frames: int = 4, seed: int = 0, max_episodes: int = 400) -> Sequences:
    """The first approach sequence of each held-out episode driven greedily by ``policy``, until ``n`` are found
    (one per episode, so that the sequences are as independent as the episodes)."""
    from agrl_ros.evaluation import greedy_policy
    from agrl_ros.training import env_names, make_env

    env = make_env("lane-change")
    features, actions = env_names(env)
    dx = features.index(f"{SLOT}.x")
    present = features.index(f"{SLOT}.presence")
    act = greedy_policy(policy)
    found: list[np.ndarray] = []
    episode = 0
    while len(found) < n and episode < max_episodes:
        obs, _ = env.reset(seed=held_out_seed(seed, episode))
        episode += 1
        window: list[np.ndarray] = []
        done = False
        while not done:
            ego = env.unwrapped.vehicle
            ok = ego.lane_index[2] == 0 and obs[present] > 0.5
            if ok and window and obs[dx] < window[-1][dx]:
                window.append(obs.copy())
            else:
                window = [obs.copy()] if ok else []
            if len(window) == frames:
                found.append(np.stack(window))
                break
            obs, _, terminated, truncated, _ = env.step(act(obs))
            done = terminated or truncated
    env.close()
    states = np.stack(found) if found else np.zeros((0, frames, len(features)), np.float32)
    return Sequences(states.astype(np.float32), features, actions, episode)


def pair_metrics(relevance: np.ndarray) -> np.ndarray:
    """Table 11's four figures for one sequence of relevance vectors ``[frames, F]``, averaged over pairs."""
    r, r_next = relevance[:-1], relevance[1:]
    change = np.stack([attribution_change(r, r_next, m, TOP_K) for m in METRICS], -1)  # [pairs, 4]
    change[:, 1], change[:, 3] = 1.0 - change[:, 1], 1.0 - change[:, 3]  # similarity and overlap
    return change.mean(0)


def sequence_relevance(model: torch.nn.Module, states: np.ndarray, action: int) -> np.ndarray:
    """Relevance for ``action`` of every frame: ``[N, frames, F]``."""
    n, frames, features = states.shape
    r = lrp(model, torch.from_numpy(states.reshape(-1, features)))[:, action]
    return r.numpy().reshape(n, frames, features)


def bootstrap_ci(values: np.ndarray, rng: np.random.Generator, samples: int = 2000) -> tuple[float, float]:
    means = values[rng.integers(0, len(values), (samples, len(values)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def table11(trained: torch.nn.Module, untrained: list[torch.nn.Module], seqs: Sequences) -> dict[str, Any]:
    """Per model kind: mean and bootstrap CI of each metric over sequences (× untrained seeds)."""
    action = seqs.action_names.index(ACTION)
    rng = np.random.default_rng(0)
    per = {
        "trained": np.stack([pair_metrics(r) for r in sequence_relevance(trained, seqs.states, action)]),
        "untrained": np.stack([pair_metrics(r) for m in untrained for r in sequence_relevance(m, seqs.states, action)]),
    }
    out: dict[str, Any] = {
        "sequences": len(seqs.states),
        "episodes_searched": seqs.episodes,
        "untrained_seeds": len(untrained),
        "paper": PAPER,
    }
    for kind, values in per.items():
        out[kind] = {
            m: {"mean": float(values[:, i].mean()), "ci95": bootstrap_ci(values[:, i], rng)}
            for i, m in enumerate(METRICS)
        }
    return out


def markdown(result: dict[str, Any]) -> str:
    def cell(stats: dict[str, Any], i: int) -> str:
        pct = i >= 2
        scale, unit = (100, " %") if pct else (1, "")
        lo, hi = stats["ci95"]
        return f"{scale * stats['mean']:.2f}{unit} [{scale * lo:.2f}, {scale * hi:.2f}]"

    lines = ["| model | " + " | ".join(COLUMNS) + " |", "| --- |" + " --- |" * len(COLUMNS)]
    for kind in ("trained", "untrained"):
        row = [cell(result[kind][m], i) for i, m in enumerate(METRICS)]
        lines.append(f"| {kind} (this code, mean [95 % CI]) | " + " | ".join(row) + " |")
    for kind, values in PAPER.items():
        shown = [f"{v:.2f}" if i < 2 else f"{100 * v:.1f} %" for i, v in enumerate(values)]
        lines.append(f"| {kind} (paper, one sequence) | " + " | ".join(shown) + " |")
    return "\n".join(lines)


def plot_sequence(path: str, trained_r: np.ndarray, untrained_r: np.ndarray, features: tuple[str, ...]) -> None:
    """Fig. 9: relevance of the right lane change per frame, 6 vehicle rows × 6 features, one colour scale."""
    import matplotlib.pyplot as plt

    frames = trained_r.shape[0]
    rows = [name.split(".")[0] for name in features[::6]]
    cols = [name.split(".")[1] for name in features[:6]]
    limit = float(max(np.abs(trained_r).max(), np.abs(untrained_r).max(), 1e-9))
    fig, axes = plt.subplots(2, frames, figsize=(2.4 * frames, 5.2), constrained_layout=True)
    for row, (label, r) in enumerate((("trained", trained_r), ("untrained", untrained_r))):
        for f in range(frames):
            ax = axes[row, f]
            image = ax.imshow(r[f].reshape(len(rows), 6), cmap="RdBu_r", vmin=-limit, vmax=limit)
            ax.set_xticks(range(6), cols, fontsize=7, rotation=45)
            ax.set_yticks(range(len(rows)), rows if f == 0 else [""] * len(rows), fontsize=7)
            ax.set_title(f"{label}, frame {f + 1}", fontsize=8)
    fig.colorbar(image, ax=axes, shrink=0.7, label=f"LRP-KAN relevance for {ACTION}")
    fig.savefig(path, dpi=110)
    plt.close(fig)
