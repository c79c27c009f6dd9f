"""A fleet over DDS (Ape-X style): N actor pairs (sim bridge + decision node), one learner (trainer node).

``plan`` says which nodes run, in which namespace, with which parameters and remaps; the launch file
(launch/agrl.launch.py) and ``agrl fleet`` both start what it says, so the two cannot drift apart. No rclpy
at import (the launch file imports this on any ROS install).

Topology for ``actors = N >= 1`` under namespace ``/agrl``::

    /agrl/actor0/{sim_bridge_node, decision_node}   ...   /agrl/actor<N-1>/{sim_bridge_node, decision_node}
    /agrl/trainer_node   actors:=[actor0, ...]: subscribes to every /agrl/actor<i>/replay, publishes /agrl/checkpoint
    each decision node:  -r checkpoint:=/agrl/checkpoint, so all of them hot-reload the learner's checkpoints

Actor i explores with a constant ε_i = ε^(1 + α i / (N - 1)) (Ape-X, Horgan et al. 2018: ε = 0.4, α = 7), so
one actor stays near greedy and another explores a lot; its bridge draws episodes from seed + 10000 i, its
decision node's perturbations from seed + i. ``actors = 0`` is the single loop directly in the namespace
(the demo's), the trainer optional.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

APEX_EPSILON, APEX_ALPHA = 0.4, 7.0
SHIPPED_POLICIES = Path(__file__).resolve().parents[1] / "policies"  # agrl_ros.checkpoint.POLICY_DIR, without torch
ACTOR_SEED_STRIDE = 10_000  # bridge seeds of two actors never overlap within 10 000 episodes


@dataclass(frozen=True)
class NodeSpec:
    """One node to start: executable, namespace (absolute), parameters and remap rules."""

    executable: str
    namespace: str
    params: dict[str, Any]
    remap: dict[str, str] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """Unique within a plan: the namespace's last part and the executable, ``actor0.sim_bridge_node``."""
        return f"{self.namespace.rstrip('/').rsplit('/', 1)[-1] or 'root'}.{self.executable}"


def actor_epsilon(index: int, actors: int, epsilon: float = APEX_EPSILON, alpha: float = APEX_ALPHA) -> float:
    """Ape-X's per-actor exploration rate ε_i = ε^(1 + α i / (N - 1)); one actor gets ε."""
    return epsilon if actors <= 1 else epsilon ** (1.0 + alpha * index / (actors - 1))


def actor_namespaces(namespace: str, actors: int) -> list[str]:
    return [f"{namespace.rstrip('/')}/actor{i}" for i in range(actors)]


def plan(
    actors: int = 0,
    namespace: str = "/agrl",
    scenario: str = "lane-change",
    method: str = "agrl",
    seed: int = 0,
    steps_per_actor: int = 0,
    episodes: int = 0,
    trainer: bool = True,
    use_sim_time: bool = False,
    bridge: dict[str, Any] | None = None,
    decision: dict[str, Any] | None = None,
    learner: dict[str, Any] | None = None,
) -> list[NodeSpec]:
    """The nodes of a single loop (``actors=0``) or of an N-actor fleet; ``bridge``, ``decision`` and
    ``learner`` add parameters to every node of that kind (e.g. ``env``, ``checkpoint``, ``prior``).

    ``use_sim_time`` sets it on every node that follows one bridge's clock (``-r /clock:=clock`` resolves to
    the clock of its own namespace); a fleet's trainer hears N clocks at N paces, so it keeps wall time.
    """
    namespace = "/" + namespace.strip("/")
    if trainer or actors:  # decision nodes accept what this run's trainer writes, and the shipped policies
        written = (learner or {}).get("checkpoint_dir", "agrl_checkpoints")
        decision = {"checkpoint_dirs": [str(SHIPPED_POLICIES), str(written)], **(decision or {})}
    # with a learner, a bridge waits for its replay and episode subscriptions: a reliable, volatile topic drops
    # what is published before the match, and the trainer needs every transition and every "end" and "done"
    waits = {"wait_for_subscribers": ["replay", "episode"]} if trainer or actors else {}
    run = {"scenario": scenario, "max_steps": steps_per_actor, "episodes": episodes, **waits, **(bridge or {})}
    clock = {"/clock": "clock"} if use_sim_time else {}
    sim_time = {"use_sim_time": True} if use_sim_time else {}
    # the trainer exits once every bridge is done and received and its final checkpoint is out: what ends a run
    trainer_params = {"scenario": scenario, "method": method, "seed": seed, "exit_when_done": True, **(learner or {})}
    if actors == 0:
        nodes = [
            NodeSpec(
                "decision_node",
                namespace,
                {"scenario": scenario, "seed": seed, **sim_time, **(decision or {})},
                dict(clock),
            ),
            NodeSpec("sim_bridge_node", namespace, {"seed": seed, **run}),
        ]
        if trainer:
            nodes.append(NodeSpec("trainer_node", namespace, {**trainer_params, **sim_time}, dict(clock)))
        return nodes
    nodes = [NodeSpec("trainer_node", namespace, {**trainer_params, "actors": [f"actor{i}" for i in range(actors)]})]
    for i, ns in enumerate(actor_namespaces(namespace, actors)):
        eps = actor_epsilon(i, actors)
        explore = {"exploration": True, "epsilon_start": eps, "epsilon_end": eps}
        nodes.append(
            NodeSpec(
                "decision_node",
                ns,
                {"scenario": scenario, "seed": seed + i, **explore, **sim_time, **(decision or {})},
                {**clock, "checkpoint": f"{namespace}/checkpoint"},
            )
        )
        nodes.append(NodeSpec("sim_bridge_node", ns, {"seed": seed + ACTOR_SEED_STRIDE * i, **run}))
    return nodes
