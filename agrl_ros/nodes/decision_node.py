"""decision_node: PAE-KAN decisions with LRP-KAN attribution for every observation on ``<ns>/observation``.

Per observation: decode and validate (msg_spec), one ``AttributionGuidedPolicy.decide`` (Q-values, LRP for
every action at s and s̃, D_a) that hands over the maneuver as soon as the action is known (on a greedy
step, before LRP), then relevance, sensitivity and Q-values. Before the maneuver goes out, the safety
supervisor (``-p supervisor:=off|monitor|enforce``, ``agrl_ros.supervisor``) checks the policy's action on the
same observation; a veto is counted and published on ``<ns>/decision/supervisor``, and only under enforce is
another maneuver sent. The attribution arrays always describe the policy's own decision.
Anything malformed is answered with lane keep (a fallback) and an error log that says why; the node never
crashes on input. Fallbacks, decisions and observations lost to a full queue are counted and latched on
``<ns>/decision/status``. A checkpoint announced on ``<ns>/checkpoint`` replaces the policy without a
restart; a bad file, or one for another scenario, is logged and the old policy kept.

    ros2 run agrl_ros decision_node --ros-args -r __ns:=/agrl -p checkpoint:=/path/policy.pt -p exploration:=true
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from agrl_ros.attribution import RULES
from agrl_ros.checkpoint import POLICY_DIR, CheckpointError, load_checkpoint, shipped_policy_path
from agrl_ros.exploration import METRICS, AttributionGuidedPolicy, EpsilonSchedule
from agrl_ros.nodes.common import (
    LatchedStatus,
    ParameterError,
    StartupError,
    declare,
    declare_fleet_key,
    limit_torch_threads,
    publisher,
    run_node,
    spin_lockstep,
    subscription,
)
from agrl_ros.nodes.viewer_msgs import ViewerPublisher
from agrl_ros.supervisor import MODES, Supervisor, Verdict
from msg_spec import (
    NO_KEY,
    SAFE_ACTION,
    SCENARIOS,
    GapCounter,
    ManeuverCodec,
    ObservationCodec,
    SpecError,
    action_names,
    decode_checkpoint,
    decode_header,
    decode_spec,
    encode_json,
    feature_names,
    per_action_codec,
    relevance_codec,
    spec_mismatch,
    supervisor_payload,
)
from msg_spec.observation import ranges_of


class SupervisorFailure(RuntimeError):
    """A supervisor rule raised under enforce: the step is answered with lane keep (a fallback)."""


class SupervisedDecisions:
    """The node's supervisor (``rules``; None when off) and what ``decision/status`` reports of it.

    ``vetoes``: decisions whose proposed maneuver failed a rule (monitor and enforce); ``replaced``: those
    sent as another maneuver (enforce only); ``by_rule``: vetoes by the rule that fired; ``no_lane``: lane changes
    into no lane that passed as lane keep (the ego ignores them; no vetoes, sent as they are); ``failures``:
    checks that raised."""

    def __init__(self, mode: str, scenario: str) -> None:
        self.mode, self.scenario = mode, scenario
        self.rules = None if mode == "off" else Supervisor(scenario, mode)
        self.ranges = "default"  # whose observation ranges and lane count the node decodes with: default or spec
        self.checked = self.vetoes = self.replaced = self.no_lane = self.failures = 0
        self.by_rule: dict[str, int] = {}

    def follow(self, spec: dict[str, Any]) -> bool:
        """Decode with the observation ranges and lane count of the bridge's ``spec`` (a fitting one: its scenario
        is the rules'); a spec without them means the defaults. True when the rules or ``ranges`` changed. With the
        supervisor off there are no rules, but ``ranges`` still says what the scene markers decode with."""
        ranges = "spec" if "observation" in spec or "lanes_count" in spec else "default"
        if self.rules is None:
            changed, self.ranges = ranges != self.ranges, ranges
            return changed
        rules = Supervisor.from_config(self.scenario, spec, self.mode)
        if ranges == self.ranges and (rules.ranges, rules.lanes) == (self.rules.ranges, self.rules.lanes):
            return False
        self.rules, self.ranges = rules, ranges
        return True

    def check(self, state: Any, action: int, q_values: Callable[[Any], Any]) -> Verdict:
        """The verdict on ``action``; the policy's Q-values (``q_values(state)``) rank the replacements, so only
        enforce needs them."""
        verdict = self.rules.check(state, q_values(state) if self.mode == "enforce" else None, action)
        self.checked += 1
        if verdict.vetoed:
            self.vetoes += 1
            self.by_rule[verdict.rule] = self.by_rule.get(verdict.rule, 0) + 1
            self.replaced += int(verdict.action != verdict.proposed)
        elif verdict.no_lane:
            self.no_lane += 1
        return verdict

    def status(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "ranges": self.ranges,
            "checked": self.checked,
            "vetoes": self.vetoes,
            "replaced": self.replaced,
            "by_rule": dict(self.by_rule),
            "no_lane": self.no_lane,
            "failures": self.failures,
        }


class DecisionNode(Node):
    def __init__(self) -> None:
        super().__init__("decision_node")
        path = declare(self, "checkpoint", "", "policy checkpoint to load; empty = the shipped policy of scenario")
        self.scenario = declare(
            self,
            "scenario",
            "",
            "scenario the policy must fit (refused at start otherwise); "
            "empty = the checkpoint's, checked against the bridge's spec when it arrives",
        )
        self.exploration = declare(
            self,
            "exploration",
            False,
            "attribution-guided exploration on (epsilon schedule) or greedy",
            read_only=False,
        )
        self.schedule = EpsilonSchedule(
            declare(self, "epsilon_start", 1.0, "epsilon at decision 0", minimum=0.0, maximum=1.0),
            declare(self, "epsilon_end", 0.05, "epsilon floor", minimum=0.0, maximum=1.0),
            declare(self, "epsilon_decay", 5e-4, "epsilon = end + (start - end) exp(-decay t)", minimum=0.0),
        )
        self.metric = declare(self, "metric", "euclidean", "attribution-change metric for exploration", choices=METRICS)
        self.attribution = declare(
            self,
            "attribution",
            "lrp",
            "relevance rule of the attribution topics: lrp (the paper's) or lrp-ref (against the empty road; "
            "exploration keeps the paper's rule)",
            choices=RULES,
        )
        self.seed = declare(self, "seed", 0, "seed of exploration and of the perturbation s~", minimum=0)
        supervisor_mode = declare(
            self,
            "supervisor",
            "monitor",
            "safety rules checked on every decision before its maneuver is published: off; monitor (publish "
            "each veto on decision/supervisor, send the policy's maneuver anyway); enforce (send the best-ranked "
            "maneuver that passes instead); read only, so that no parameter call on the graph can switch it",
            choices=MODES,
        )
        self.publish_attribution = declare(
            self, "publish_attribution", True, "publish relevance, sensitivity and Q-values after each maneuver"
        )
        self.publish_viewers = declare(
            self,
            "publish_viewers",
            True,
            "publish attribution/image and scene/markers (best effort) after the attribution arrays",
        )
        dirs = declare(
            self,
            "checkpoint_dirs",
            [str(POLICY_DIR), "agrl_checkpoints"],
            "directories an announced checkpoint may come from (relative ones resolved at start); any other "
            "path is refused, counted and logged. Default: the shipped policies and the trainer's default "
            "checkpoint_dir",
        )
        self.checkpoint_dirs = tuple(Path(d).resolve() for d in dirs if d)
        self.fleet_key = declare_fleet_key(self)
        self.add_post_set_parameters_callback(self._on_parameters)  # `ros2 param set ... exploration` takes effect
        limit_torch_threads()
        self.decisions = 0
        self.fallbacks = 0
        self.reasons: dict[str, int] = {}  # fallback kind -> count, in the status
        self.last_fallback = ""
        self.gaps = GapCounter()
        self.reloads = 0
        self.refused_checkpoints = 0
        self.last_refusal = ""
        self.spec_mismatch: str | None = None  # set while the bridge's latched spec disagrees with the policy
        if self.scenario and self.scenario not in SCENARIOS:
            raise ParameterError(
                f"decision_node: parameter scenario={self.scenario!r}: choose from "
                f"{', '.join(SCENARIOS)} (or leave it empty)"
            )
        try:
            checkpoint = load_checkpoint(Path(path) if path else shipped_policy_path(self.scenario or "lane-change"))
        except CheckpointError as err:
            raise StartupError(f"decision_node: cannot load the initial policy: {err}") from None
        if self.scenario:
            scenario = self.scenario
            problem = spec_mismatch(
                self._spec_of(checkpoint), scenario, feature_names(scenario), action_names(scenario)
            )
            if problem:
                raise StartupError(
                    f"decision_node: {checkpoint.path} does not fit scenario {scenario} (policy vs scenario: {problem})"
                )
        self._install(checkpoint)
        try:  # the rules follow the policy's scenario; a reload must fit it, so they never change
            self.supervisor = SupervisedDecisions(supervisor_mode, self.checkpoint.scenario)
        except ValueError as err:
            raise StartupError(f"decision_node: cannot start the supervisor: {err}") from None
        self.pub_maneuver = publisher(self, "maneuver")
        self.pub_supervisor = publisher(self, "supervisor")
        self.pub_relevance = publisher(self, "relevance")
        self.pub_sensitivity = publisher(self, "sensitivity")
        self.pub_residual = publisher(self, "residual")
        self.pub_q = publisher(self, "q_values")
        self.pub_policy = publisher(self, "policy")
        self.viewers = ViewerPublisher(self, self.attribution) if self.publish_viewers else None
        self._announce_policy()
        self.status_out = LatchedStatus(self, "status", self.status)
        self.sub_observation = subscription(self, "observation", self.on_observation)
        subscription(self, "checkpoint", self.on_checkpoint)
        subscription(self, "spec", self.on_spec)
        self.get_logger().info(
            f"ready: {self.checkpoint.path} ({self.checkpoint.method}, {self.checkpoint.scenario}), exploration "
            f"{'on, metric ' + self.metric if self.exploration else 'off (greedy)'}, supervisor "
            f"{self.supervisor.mode}, namespace {self.get_namespace()}"
        )

    # ------------------------------------------------------------------------------------------------
    def _install(self, checkpoint: Any) -> None:
        """Swap in a policy; the codecs follow its sizes (built once here, not per message)."""
        policy = AttributionGuidedPolicy(
            checkpoint.model,
            checkpoint.feature_names,
            self.metric,
            self.seed + 1000 * self.reloads,
            attribution=self.attribution,
        )
        n_features, n_actions = len(checkpoint.feature_names), len(checkpoint.action_names)
        self.checkpoint, self.policy = checkpoint, policy
        self.obs_codec = ObservationCodec(n_features)
        self.maneuver_codec = ManeuverCodec(n_actions)
        self.relevance_codec = relevance_codec(n_actions, n_features)
        self.sensitivity_codec = per_action_codec(n_actions)
        self.residual_codec = per_action_codec(n_actions)
        self.q_codec = per_action_codec(n_actions)

    def _on_parameters(self, parameters: list[Any]) -> None:
        for parameter in parameters:
            if parameter.name == "exploration":
                self.exploration = bool(parameter.value)
                self.get_logger().info(f"exploration {'on' if self.exploration else 'off (greedy)'}")

    def _announce_policy(self) -> None:
        ck, reference = self.checkpoint, self.policy.reference
        self.pub_policy.publish(
            encode_json(
                {
                    "path": str(ck.path),
                    "scenario": ck.scenario,
                    "method": ck.method,
                    "n_features": len(ck.feature_names),
                    "n_actions": len(ck.action_names),
                    "reloads": self.reloads,
                    "attribution": self.attribution,
                    "reference": None if reference is None else reference.tolist(),
                    "reference_q": None if reference is None else self.policy.q_values(reference).tolist(),
                    "supervisor": self.supervisor.mode,
                }
            )
        )

    @staticmethod
    def _spec_of(checkpoint: Any) -> dict[str, Any]:
        return {
            "scenario": checkpoint.scenario,
            "feature_names": list(checkpoint.feature_names),
            "action_names": list(checkpoint.action_names),
        }

    def status(self) -> dict[str, Any]:
        return {
            "observations": self.decisions + self.fallbacks,
            "decisions": self.decisions,
            "fallbacks": self.fallbacks,
            "dropped": self.gaps.lost,
            "reasons": dict(self.reasons),
            "last_fallback": self.last_fallback,
            "refused_checkpoints": self.refused_checkpoints,
            "last_refusal": self.last_refusal,
            "supervisor": self.supervisor.status(),
        }

    def _answer_safe(self, key: Any, kind: str, reason: str) -> None:
        """The fallback: lane keep for the step ``key`` names, one error line, counted by ``kind``."""
        self.fallbacks += 1
        self.reasons[kind] = self.reasons.get(kind, 0) + 1
        self.last_fallback = reason
        self.status_out.changed()
        self.get_logger().error(f"{kind} (episode {key.episode}, step {key.step}): {reason}; answering lane keep")
        self.pub_maneuver.publish(self.maneuver_codec.encode_action(key, SAFE_ACTION, False))

    # ------------------------------------------------------------------------------------------------
    def on_observation(self, msg: Any) -> None:
        try:
            self._decide(msg)
        except Exception as err:  # noqa: BLE001 - no input may take the vehicle's decider down
            if not self.context.ok():  # stopping: the answer could not go out, and nobody is waiting for it
                raise ExternalShutdownException() from None
            self.get_logger().error(f"observation not handled: {type(err).__name__}: {err}")

    def _decide(self, msg: Any) -> None:
        try:
            key, state = self.obs_codec.decode(msg)
        except SpecError as err:
            try:  # answer the step the message names, if its header can be read
                key = decode_header(msg)
            except SpecError:
                key = NO_KEY  # unreadable or out of range: the answer says so with -1, -1, 0, 0
            self._count_gap(key)
            self._answer_safe(key, "malformed observation", str(err))
            return
        self._count_gap(key)
        if self.spec_mismatch is not None:
            self._answer_safe(key, "spec mismatch", self.spec_mismatch)
            return
        answered = False
        verdict: Verdict | None = None

        def publish_maneuver(action: int, explored: bool) -> None:
            nonlocal answered, verdict
            verdict = self._supervise(state, action)  # the same observation, greedy and exploratory steps alike
            sent = action if verdict is None else verdict.action
            self.pub_maneuver.publish(self.maneuver_codec.encode_action(key, sent, explored))
            answered = True

        try:
            epsilon = self.schedule(self.decisions) if self.exploration else 0.0
            # The maneuver goes out as soon as the action is known (on a greedy step, before LRP): it is what
            # the bridge waits for; the arrays follow while it steps.
            decision = self.policy.decide(state, epsilon, on_action=publish_maneuver)
        except Exception as err:  # noqa: BLE001 - a policy failure must not take the vehicle's decider down
            if answered:
                self.get_logger().error(f"attribution failed after the maneuver: {type(err).__name__}: {err}")
            elif isinstance(err, SupervisorFailure):
                self._answer_safe(key, "supervisor failure", str(err))
            else:
                self._answer_safe(key, "policy failure", f"{type(err).__name__}: {err}")
            return
        self.decisions += 1
        self.status_out.changed()
        if verdict is not None and verdict.vetoed:  # after the maneuver, before the arrays that describe the policy
            self.pub_supervisor.publish(
                encode_json(
                    supervisor_payload(
                        key,
                        self.supervisor.mode,
                        verdict.proposed,
                        verdict.action,
                        decision.explored,
                        verdict.rule,
                        verdict.margins,
                        self.checkpoint.action_names,
                    )
                )
            )
        if self.publish_attribution:
            self.pub_relevance.publish(self.relevance_codec.encode(key, decision.relevance))
            self.pub_sensitivity.publish(self.sensitivity_codec.encode(key, decision.attribution_change))
            self.pub_residual.publish(self.residual_codec.encode(key, decision.residual))
            self.pub_q.publish(self.q_codec.encode(key, decision.q))
        if self.viewers is not None:  # last: what a person watches must not delay what the loop needs
            veto = (verdict.rule, verdict.action) if verdict is not None and verdict.vetoed else None
            self.viewers.publish(key, state, decision, self.checkpoint.action_names, veto)

    def _supervise(self, state: Any, action: int) -> Verdict | None:
        """The supervisor's verdict on the policy's ``action`` (None when off). A rule that raises must not
        change what monitor sends (logged, counted as a failure); under enforce it raises SupervisorFailure,
        and the step is answered with lane keep like any policy failure (a fallback of its own kind)."""
        if self.supervisor.rules is None:
            return None
        try:
            return self.supervisor.check(state, action, self.policy.q_values)
        except Exception as err:  # noqa: BLE001 - see the docstring
            self.supervisor.failures += 1
            if self.supervisor.mode == "enforce":
                raise SupervisorFailure(f"{type(err).__name__}: {err}") from err
            self.get_logger().error(
                f"supervisor failure: {type(err).__name__}: {err}; sending the policy's maneuver",
                throttle_duration_sec=1.0,
            )
            return None

    def _count_gap(self, key: Any) -> None:
        if key == NO_KEY:
            self.gaps.see_unplaced()  # it arrived: not lost, whatever gap follows it
            return
        lost = self.gaps.see(key.episode, key.step)
        if lost:
            self.status_out.changed()
            self.get_logger().warning(
                f"{lost} observations before episode {key.episode} step {key.step} never reached this node "
                f"({self.gaps.lost} in all): the depth-10 queue overflowed, observations came faster than "
                "decisions",
                throttle_duration_sec=1.0,
            )

    def on_checkpoint(self, msg: Any) -> None:
        """An announced checkpoint: installed only if its signature (with a fleet key), directory
        (``checkpoint_dirs``), content hash (when announced), format and spec all pass; otherwise the old
        policy stays and the refusal is logged with its path and counted on ``decision/status``."""
        try:
            payload = decode_checkpoint(msg, self.fleet_key)
        except SpecError as err:
            self._refuse(f"ignoring checkpoint announcement: {err}")
            return
        path = payload["path"]
        if self.checkpoint.path is not None and Path(path) == Path(self.checkpoint.path):
            return
        resolved = Path(path).resolve()
        if not any(resolved.is_relative_to(d) for d in self.checkpoint_dirs):
            dirs = ", ".join(map(str, self.checkpoint_dirs))
            self._refuse(f"keeping the current policy: {path} is outside checkpoint_dirs ({dirs})")
            return
        started = time.perf_counter()
        try:
            checkpoint = load_checkpoint(resolved, payload.get("sha256"))
        except CheckpointError as err:
            self._refuse(f"keeping the current policy: {err}")
            return
        old = self.checkpoint
        problem = spec_mismatch(self._spec_of(checkpoint), old.scenario, old.feature_names, old.action_names)
        if problem:
            self._refuse(f"keeping the current policy: {path} does not fit it (new vs running: {problem})")
            return
        self.reloads += 1
        self._install(checkpoint)
        self._announce_policy()
        self.get_logger().info(f"reloaded policy {path} in {1e3 * (time.perf_counter() - started):.1f} ms")

    def _refuse(self, reason: str) -> None:
        self.refused_checkpoints += 1
        self.last_refusal = reason
        self.status_out.changed()
        self.get_logger().error(reason)

    def on_spec(self, msg: Any) -> None:
        """The bridge's latched contract: while its last spec is unreadable or names another scenario, features or
        actions than the policy's, every observation is answered with lane keep (one error line now, one per
        fallback after); a fitting spec lifts that and sets the ranges and lanes the supervisor and viewers use."""
        try:
            spec = decode_spec(msg)
        except SpecError as err:  # the bridge's contract is unknown: no observation may be trusted until it is
            problem = f"the bridge's spec is unreadable ({err})"
            if problem != self.spec_mismatch:
                self.get_logger().error(f"{problem}: its observations will be answered with lane keep")
            self.spec_mismatch = problem
            return
        ck = self.checkpoint
        problem = spec_mismatch(spec, ck.scenario, ck.feature_names, ck.action_names)
        if problem:
            problem = f"the bridge's spec does not fit the policy {ck.path} (bridge vs policy: {problem})"
            if problem != self.spec_mismatch:
                self.get_logger().error(f"{problem}: its observations will be answered with lane keep")
        self.spec_mismatch = problem
        if problem is None and self.viewers is not None:
            self.viewers.ranges = ranges_of(spec)
        if problem is None and self.supervisor.follow(spec):
            if (rules := self.supervisor.rules) is not None:
                self.get_logger().info(
                    f"supervisor: decoding observations with the {self.supervisor.ranges} ranges {rules.ranges} and "
                    f"{rules.lanes} lanes"
                )
            self.status_out.changed()

    def close(self) -> None:
        self.status_out.close()
        self.get_logger().info(
            f"{self.decisions} decisions, {self.fallbacks} lane-keep fallbacks {self.reasons}, "
            f"{self.gaps.lost} observations lost to a full queue, {self.reloads} reloads, supervisor "
            f"{self.supervisor.mode}: {self.supervisor.vetoes} vetoes, {self.supervisor.replaced} replaced "
            f"{self.supervisor.by_rule}, {self.supervisor.no_lane} lane changes into no lane"
        )


def main(args: list[str] | None = None) -> int:
    return run_node(DecisionNode, args, body=lambda node, executor: spin_lockstep(node, executor, node.sub_observation))


if __name__ == "__main__":
    raise SystemExit(main())
