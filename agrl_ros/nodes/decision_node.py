"""decision_node: PAE-KAN decisions with LRP-KAN attribution for every observation on ``<ns>/observation``.

Per observation: decode and validate (msg_spec), one ``AttributionGuidedPolicy.decide`` (Q-values, LRP for
every action at s and s̃, D_a) that hands over the maneuver as soon as the action is known (on a greedy
step, before LRP), then relevance, sensitivity and Q-values.
Anything malformed is answered with lane keep and an error log that says why; the node never crashes on
input. A checkpoint announced on ``<ns>/checkpoint`` replaces the policy without a restart; a bad file is
logged and the old policy kept.

    ros2 run agrl_ros decision_node --ros-args -p checkpoint:=/path/policy.pt -p exploration:=true
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from rclpy.node import Node

from agrl_ros.checkpoint import CheckpointError, load_checkpoint, shipped_policy_path
from agrl_ros.exploration import METRICS, AttributionGuidedPolicy, EpsilonSchedule
from agrl_ros.nodes.common import (
    StartupError,
    declare,
    limit_torch_threads,
    publisher,
    run_node,
    spin_lockstep,
    subscription,
)
from msg_spec import (
    DEFAULT_NAMESPACE,
    NO_KEY,
    SAFE_ACTION,
    ManeuverCodec,
    ObservationCodec,
    SpecError,
    decode_checkpoint,
    decode_header,
    decode_json,
    encode_json,
    per_action_codec,
    relevance_codec,
)


class DecisionNode(Node):
    def __init__(self) -> None:
        super().__init__("decision_node")
        self.namespace = declare(self, "namespace", DEFAULT_NAMESPACE, "prefix of every agrl topic")
        path = declare(self, "checkpoint", "", "policy checkpoint to load; empty = the shipped lane-change policy")
        self.exploration = declare(self, "exploration", False,
                                   "attribution-guided exploration on (epsilon schedule) or greedy",
                                   read_only=False)  # fmt: skip
        self.schedule = EpsilonSchedule(
            declare(self, "epsilon_start", 1.0, "epsilon at decision 0", minimum=0.0, maximum=1.0),
            declare(self, "epsilon_end", 0.05, "epsilon floor", minimum=0.0, maximum=1.0),
            declare(self, "epsilon_decay", 5e-4, "epsilon = end + (start - end) exp(-decay t)", minimum=0.0),
        )
        self.metric = declare(self, "metric", "euclidean", "attribution-change metric for exploration",
                              choices=METRICS)  # fmt: skip
        self.seed = declare(self, "seed", 0, "seed of exploration and of the perturbation s~", minimum=0)
        self.publish_attribution = declare(
            self, "publish_attribution", True, "publish relevance, sensitivity and Q-values after each maneuver"
        )
        self.add_post_set_parameters_callback(self._on_parameters)  # `ros2 param set ... exploration` takes effect
        limit_torch_threads()
        self.decisions = 0
        self.rejected = 0
        self.reloads = 0
        self.spec_mismatch: str | None = None  # set while the bridge's latched spec disagrees with the policy
        try:
            self._install(load_checkpoint(Path(path) if path else shipped_policy_path()))
        except CheckpointError as err:
            raise StartupError(f"decision_node: cannot load the initial policy: {err}") from None
        ns = self.namespace
        self.pub_maneuver = publisher(self, "maneuver", ns)
        self.pub_relevance = publisher(self, "relevance", ns)
        self.pub_sensitivity = publisher(self, "sensitivity", ns)
        self.pub_q = publisher(self, "q_values", ns)
        self.pub_policy = publisher(self, "policy", ns)
        self._announce_policy()
        self.sub_observation = subscription(self, "observation", ns, self.on_observation)
        subscription(self, "checkpoint", ns, self.on_checkpoint)
        subscription(self, "spec", ns, self.on_spec)
        self.get_logger().info(
            f"ready: {self.checkpoint.path} ({self.checkpoint.method}, {self.checkpoint.scenario}), exploration "
            f"{'on, metric ' + self.metric if self.exploration else 'off (greedy)'}, topics under {ns}"
        )

    # ------------------------------------------------------------------------------------------------
    def _install(self, checkpoint: Any) -> None:
        """Swap in a policy; the codecs follow its sizes (built once here, not per message)."""
        policy = AttributionGuidedPolicy(checkpoint.model, checkpoint.feature_names, self.metric,
                                         self.seed + 1000 * self.reloads)  # fmt: skip
        n_features, n_actions = len(checkpoint.feature_names), len(checkpoint.action_names)
        self.checkpoint, self.policy = checkpoint, policy
        self.obs_codec = ObservationCodec(n_features)
        self.maneuver_codec = ManeuverCodec(n_actions)
        self.relevance_codec = relevance_codec(n_actions, n_features)
        self.sensitivity_codec = per_action_codec(n_actions)
        self.q_codec = per_action_codec(n_actions)

    def _on_parameters(self, parameters: list[Any]) -> None:
        for parameter in parameters:
            if parameter.name == "exploration":
                self.exploration = bool(parameter.value)
                self.get_logger().info(f"exploration {'on' if self.exploration else 'off (greedy)'}")

    def _announce_policy(self) -> None:
        ck = self.checkpoint
        self.pub_policy.publish(encode_json({
            "path": str(ck.path), "scenario": ck.scenario, "method": ck.method, "n_features": len(ck.feature_names),
            "n_actions": len(ck.action_names), "reloads": self.reloads,
        }))  # fmt: skip

    def _answer_safe(self, key: Any, reason: str) -> None:
        self.rejected += 1
        self.get_logger().error(f"malformed observation (episode {key.episode}, step {key.step}): {reason}; "
                                "answering lane keep")  # fmt: skip
        self.pub_maneuver.publish(self.maneuver_codec.encode_action(key, SAFE_ACTION, False))

    # ------------------------------------------------------------------------------------------------
    def on_observation(self, msg: Any) -> None:
        try:
            key, state = self.obs_codec.decode(msg)
        except SpecError as err:
            try:  # answer the step the message names, if its header can be read
                key = decode_header(msg)
            except SpecError:
                key = NO_KEY
            self._answer_safe(key, str(err))
            return
        if self.spec_mismatch is not None:
            self._answer_safe(key, self.spec_mismatch)
            return
        answered = False

        def publish_maneuver(action: int, explored: bool) -> None:
            nonlocal answered
            self.pub_maneuver.publish(self.maneuver_codec.encode_action(key, action, explored))
            answered = True

        try:
            epsilon = self.schedule(self.decisions) if self.exploration else 0.0
            # The maneuver goes out as soon as the action is known (on a greedy step, before LRP): it is what
            # the bridge waits for; the arrays follow while it steps.
            decision = self.policy.decide(state, epsilon, on_action=publish_maneuver)
        except Exception as err:  # noqa: BLE001 - a policy failure must not take the vehicle's decider down
            if answered:
                self.get_logger().error(f"attribution failed after the maneuver: {type(err).__name__}: {err}")
            else:
                self._answer_safe(key, f"policy failed: {type(err).__name__}: {err}")
            return
        self.decisions += 1
        if self.publish_attribution:
            self.pub_relevance.publish(self.relevance_codec.encode(key, decision.relevance))
            self.pub_sensitivity.publish(self.sensitivity_codec.encode(key, decision.sensitivity))
            self.pub_q.publish(self.q_codec.encode(key, decision.q))

    def on_checkpoint(self, msg: Any) -> None:
        try:
            path = decode_checkpoint(msg)["path"]
        except SpecError as err:
            self.get_logger().error(f"ignoring checkpoint announcement: {err}")
            return
        if self.checkpoint.path is not None and Path(path) == Path(self.checkpoint.path):
            return
        started = time.perf_counter()
        try:
            checkpoint = load_checkpoint(path)
        except CheckpointError as err:
            self.get_logger().error(f"keeping the current policy: {err}")
            return
        old = self.checkpoint
        if (checkpoint.feature_names, checkpoint.action_names) != (old.feature_names, old.action_names):
            self.get_logger().error(
                f"keeping the current policy: {path} has {len(checkpoint.feature_names)} features / "
                f"{len(checkpoint.action_names)} actions ({checkpoint.scenario}), the running one "
                f"{len(old.feature_names)} / {len(old.action_names)} ({old.scenario})"
            )
            return
        self.reloads += 1
        self._install(checkpoint)
        self._announce_policy()
        self.get_logger().info(f"reloaded policy {path} in {1e3 * (time.perf_counter() - started):.1f} ms")

    def on_spec(self, msg: Any) -> None:
        """The bridge's latched contract: warn once if its features are not the ones the policy was trained on."""
        try:
            names = tuple(decode_json(msg, ("feature_names",))["feature_names"])
        except SpecError as err:
            self.get_logger().error(f"unreadable spec message: {err}")
            return
        mismatch = names != tuple(self.checkpoint.feature_names)
        if mismatch and self.spec_mismatch is None:
            self.get_logger().error(
                f"the bridge publishes {len(names)} features, the policy expects {len(self.checkpoint.feature_names)}"
                " with other names: its observations will be answered with lane keep"
            )
        self.spec_mismatch = f"the bridge's feature names are not the policy's ({names[:2]}...)" if mismatch else None

    def close(self) -> None:
        self.get_logger().info(f"{self.decisions} decisions, {self.rejected} malformed observations answered "
                               f"with lane keep, {self.reloads} reloads")  # fmt: skip


def main(args: list[str] | None = None) -> int:
    return run_node(DecisionNode, args, body=lambda node, executor: spin_lockstep(node, executor, node.sub_observation))


if __name__ == "__main__":
    raise SystemExit(main())
