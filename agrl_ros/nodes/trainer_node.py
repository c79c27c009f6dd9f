"""trainer_node: learns from transitions with the same ``Agent`` as ``agrl train``, and announces checkpoints.

Online mode subscribes to ``replay`` of every actor namespace in ``actors`` (default: its own), so one
trainer learns from a fleet of sim bridges (Ape-X style, over DDS): every transition goes to ``agent.observe``
then ``agent.learn`` (the agent decides when a batch is due), and every ``checkpoint_every`` transitions a
checkpoint is written atomically (``checkpoint_dir/<method>_<scenario>_<step>.pt``, never overwritten) and
announced on ``checkpoint`` (latched), where decision nodes pick it up (remap theirs to it in a fleet).
Transitions received, lost (gaps in an actor's episode/step sequence) and rejected are counted per actor and
latched on ``trainer/status``; once every actor's bridge is done and fully received, a final checkpoint is
announced while the graph is still up. Offline mode reads the replay topic of a
recording (``bag``), trains ``offline_epochs`` passes over it, writes and announces the final checkpoint and
exits. A recording cut short by a crash trains on what it holds, with a warning. Transitions from another
scenario (the bag's or the bridge's ``spec``) are refused; malformed rows are rejected, logged and counted;
a run that made no update writes no checkpoint and exits 1.

    ros2 run agrl_ros trainer_node --ros-args -r __ns:=/agrl -p checkpoint_dir:=/tmp/agrl -p checkpoint_every:=500
    ros2 run agrl_ros trainer_node --ros-args -r __ns:=/agrl -p "actors:=[car1, car2]"
    ros2 run agrl_ros trainer_node --ros-args -p mode:=offline -p bag:=runs/bag1
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from agrl_ros.checkpoint import shipped_prior_path
from agrl_ros.nodes.common import (
    GapCounter,
    LatchedStatus,
    ParameterError,
    declare,
    limit_torch_threads,
    publisher,
    run_node,
    subscription,
    topic_name,
)
from msg_spec import (
    SCENARIOS,
    SpecError,
    TransitionCodec,
    action_names,
    checkpoint_payload,
    decode_json,
    decode_spec,
    encode_json,
    feature_names,
    spec_mismatch,
)

STATUS_PERIOD_S = 0.25  # trainer/status is republished at most this often
LOGGED_REJECTIONS = 20  # one line each for the first malformed rows; after that they are counted, not logged


@dataclass
class ActorStream:
    """One actor's replay stream as the trainer sees it: its namespace, counts and contract."""

    name: str  # namespace as given in `actors` ("" = the trainer's own)
    topic: str = ""  # resolved replay topic
    received: int = 0
    published: int = 0  # by its bridge's "end" events
    done: bool = False  # its bridge announced "done"
    rejected: int = 0
    gaps: GapCounter = field(default_factory=GapCounter)
    spec_problem: str | None = None  # set while its bridge's spec is not this trainer's

    def counts(self) -> dict[str, int]:
        return {"received": self.received, "lost": self.gaps.lost, "rejected": self.rejected}


class TrainerNode(Node):
    def __init__(self) -> None:
        super().__init__("trainer_node")
        actors = declare(
            self,
            "actors",
            [""],
            "namespaces whose replay topics to learn from, relative ones "
            'resolved in this node\'s ("car1" under /agrl is /agrl/car1); "" = this node\'s own',
        )
        self.scenario = declare(
            self, "scenario", "lane-change", "scenario the transitions come from", choices=SCENARIOS
        )
        self.method = declare(self, "method", "agrl", "learning method (agrl_ros.hyperparams.METHODS)")
        self.seed = declare(self, "seed", 0, "seed of the agent", minimum=0)
        self.mode = declare(
            self, "mode", "online", "learn from the replay topic, or from a recording", choices=("online", "offline")
        )
        self.bag = declare(self, "bag", "", "offline mode: rosbag2 directory to train on")
        self.offline_epochs = declare(self, "offline_epochs", 1, "offline mode: passes over the recording", minimum=1)
        self.checkpoint_dir = Path(
            declare(self, "checkpoint_dir", "agrl_checkpoints", "directory the checkpoints are written to")
        )
        self.checkpoint_every = declare(
            self,
            "checkpoint_every",
            1000,
            "online mode: write and announce a checkpoint every N transitions",
            minimum=1,
        )
        self.exit_when_done = declare(
            self,
            "exit_when_done",
            False,
            "online mode: exit once every actor's bridge is done and received and the final checkpoint is announced",
        )
        prior = declare(
            self,
            "prior",
            "",
            "global prior for the gate (eq. 15-17); empty = the shipped "
            "lane-change prior for the methods that need one",
        )
        overrides = declare(
            self,
            "agent_overrides",
            "{}",
            'JSON object of TrainConfig overrides (e.g. {"buffer_size": 100000, "learning_starts": 512})',
        )
        limit_torch_threads()
        try:
            self.overrides = json.loads(overrides)
            if not isinstance(self.overrides, dict):
                raise ValueError("not a JSON object")
        except ValueError as err:
            raise ParameterError(f"trainer_node: parameter agent_overrides={overrides!r}: {err}") from None
        from agrl_ros.agents import build_agent
        from agrl_ros.hyperparams import method_spec

        self.features, self.actions = feature_names(self.scenario), action_names(self.scenario)
        try:
            spec = method_spec(self.method)
            prior_arg = (prior or str(shipped_prior_path(self.scenario))) if spec.prior else None
            self.agent = build_agent(
                self.method, self.features, self.actions, self.scenario, self.seed, prior=prior_arg, **self.overrides
            )
        except Exception as err:  # noqa: BLE001 - unknown method, bad prior or override: explain and stop
            raise ParameterError(
                f"trainer_node: cannot build a {self.method} agent (method, prior, agent_overrides): {err}"
            ) from None
        self.codec = TransitionCodec(len(self.features), len(self.actions))
        self.pub_checkpoint = publisher(self, "checkpoint")
        self.actors = {name: ActorStream(name) for name in dict.fromkeys(actors)}
        self.rejected = 0
        self.status_out = LatchedStatus(self, "trainer_status", self.status, STATUS_PERIOD_S)
        self.finished = False  # every actor done and received (announce_final_if_done)
        self.updates = 0
        self.last_saved_step = 0
        self.last_loss: float | None = None
        for name in self.actors:
            try:
                self.resolve_topic_name(topic_name("replay", name))
            except Exception as err:  # noqa: BLE001 - InvalidTopicNameException: its first line says why
                raise ParameterError(
                    f"trainer_node: parameter actors: {name!r} is not a namespace: {str(err).splitlines()[0]}"
                ) from None
        if self.mode == "online":
            for actor in self.actors.values():
                replay = subscription(self, "replay", lambda msg, a=actor: self.on_transition(a, msg), under=actor.name)
                subscription(self, "spec", lambda msg, a=actor: self.on_spec(a, msg), under=actor.name)
                subscription(self, "episode", lambda msg, a=actor: self.on_episode(a, msg), under=actor.name)
                actor.topic = replay.topic_name
        elif not self.bag:
            raise ParameterError("trainer_node: mode offline needs the bag parameter")
        self.get_logger().info(
            f"{self.mode} {self.method} trainer for {self.scenario}; checkpoints in {self.checkpoint_dir}"
        )

    # ------------------------------------------------------------------------------------------------
    def reject(self, actor: ActorStream, reason: str) -> None:
        actor.rejected += 1
        self.rejected += 1
        self.status_out.changed()
        if self.rejected <= LOGGED_REJECTIONS:
            more = "; further ones are counted, not logged" if self.rejected == LOGGED_REJECTIONS else ""
            self.get_logger().error(f"rejected transition {self.rejected}: {reason}{more}")

    def learn_from(self, actor: ActorStream, msg: Any) -> bool:
        """Decode one transition and learn from it; False (logged, counted) if it is malformed or foreign."""
        if actor.spec_problem is not None:
            self.reject(actor, actor.spec_problem)
            return False
        try:
            t = self.codec.decode_transition(msg)
        except SpecError as err:
            self.reject(actor, str(err))
            return False
        actor.received += 1
        self.status_out.changed()
        lost = actor.gaps.see(t.key.episode, t.key.step)
        if lost:
            self.get_logger().warning(
                f"{lost} transitions before episode {t.key.episode} step {t.key.step} of "
                f"{actor.topic} are missing ({actor.gaps.lost} in all)",
                throttle_duration_sec=1.0,
            )
        self.agent.observe(t.obs, t.action, t.reward, t.next_obs, t.terminated, t.truncated)
        stats = self.agent.learn()
        if stats is not None:
            self.updates += 1
            self.last_loss = stats.get("loss")
        return True

    def check_spec(self, spec: dict[str, Any]) -> str | None:
        problem = spec_mismatch(spec, self.scenario, self.features, self.actions)
        if problem is None:
            return None
        return (
            f"its transitions come from another task (theirs vs this trainer's: {problem}); scenario:="
            f"{spec.get('scenario')} would fit"
        )

    def on_spec(self, actor: ActorStream, msg: Any) -> None:
        try:
            actor.spec_problem = self.check_spec(decode_spec(msg))
        except SpecError as err:
            self.get_logger().error(f"unreadable spec message: {err}")
            return
        if actor.spec_problem:
            self.get_logger().error(f"the spec of {actor.topic}: {actor.spec_problem}; they are rejected")

    def on_transition(self, actor: ActorStream, msg: Any) -> None:
        # No checkpoint before the first update: the decision node would swap in an untrained policy.
        if (
            self.learn_from(actor, msg)
            and self.updates > 0
            and self.agent.step_count - self.last_saved_step >= self.checkpoint_every
        ):
            self.save_and_announce()
        self.announce_final_if_done()

    def on_episode(self, actor: ActorStream, msg: Any) -> None:
        """An actor's episode events: "end" says how many transitions its bridge published, "done" that it
        stopped. A bridge that is done and fully received counts as finished (see ``announce_final_if_done``)."""
        try:
            event = decode_json(msg, ("event",))
        except SpecError:
            return
        if event["event"] == "end" and isinstance(event.get("steps"), int):
            actor.published += event["steps"]
        elif event["event"] == "done":
            actor.done = True
        self.announce_final_if_done()

    def announce_final_if_done(self) -> None:
        """Once every actor's bridge is done and each transition it published is here, write and announce the
        final checkpoint, while the graph is still up: one written at shutdown can no longer be announced
        (a SIGINT shuts the context down first), so the decision nodes would never run what was learned last.
        With ``exit_when_done`` the node then exits (a launch file shuts the fleet down on that)."""
        if self.finished or not all(a.done and a.received + a.gaps.lost >= a.published for a in self.actors.values()):
            return
        self.finished = True
        if self.updates > 0 and self.agent.step_count > self.last_saved_step:
            self.get_logger().info("every actor is done and received: final checkpoint")
            self.save_and_announce()
        elif self.updates == 0:
            self.get_logger().warning(
                f"every actor is done: {self.agent.step_count} transitions made no update, so there is no checkpoint"
            )

    def save_and_announce(self) -> Path:
        """Atomic write (agent.save → save_checkpoint: temp file + rename), then the announcement."""
        step = self.agent.step_count
        path = self.checkpoint_dir / f"{self.method}_{self.scenario}_{step:08d}.pt"
        self.agent.save(path, replay=False, extra={"trained_by": f"trainer_node ({self.mode})"})
        self.last_saved_step = step
        try:
            self.pub_checkpoint.publish(
                encode_json(checkpoint_payload(str(path.resolve()), step, self.scenario, self.method))
            )
        except Exception as err:  # noqa: BLE001 - after shutdown the file is written but nobody can be told
            self.get_logger().warning(f"checkpoint {path} written but not announced: {err}")
        loss = f", loss {self.last_loss:.4f}" if self.last_loss is not None else ""
        self.get_logger().info(f"checkpoint {path} after {step} transitions, {self.updates} updates{loss}")
        return path

    def run_offline(self, executor: SingleThreadedExecutor) -> int:
        from agrl_ros.recording import RecordingError, bag_topics, read_bag

        log = self.get_logger()
        by_topic = {self.resolve_topic_name(topic_name("replay", a.name)): a for a in self.actors.values()}
        for topic, actor in by_topic.items():
            actor.topic = topic
        specs = [topic.rsplit("/", 1)[0] + "/spec" for topic in by_topic]
        started = time.perf_counter()
        try:
            problem = self.bag_spec_problem(read_bag(self.bag, specs))
            if problem:
                log.error(f"{self.bag}: {problem}; nothing trained")
                return 1
            for epoch in range(self.offline_epochs):
                count = 0
                for message in read_bag(self.bag, list(by_topic)):
                    actor = by_topic[message.topic]
                    try:
                        msg = message.decode()
                    except RecordingError as err:
                        self.reject(actor, str(err))
                        continue
                    count += self.learn_from(actor, msg)
                log.info(
                    f"epoch {epoch + 1}/{self.offline_epochs}: {count} transitions from {self.bag}, "
                    f"{self.rejected} rejected so far, {self.lost()} missing"
                )
                if count == 0:
                    others = sorted(bag_topics(self.bag))
                    hint = [t for t in others if t.endswith("/replay")]
                    log.error(
                        f"{self.bag} holds no usable {', '.join(by_topic)} transitions ({self.rejected} "
                        f"rejected); its topics: {others}"
                        + (
                            f" (start the trainer in the namespace of one of {hint} with -r __ns:=..., or "
                            "list them in actors:=[...])"
                            if hint
                            else ""
                        )
                    )
                    return 1
        except (RecordingError, OSError) as err:
            log.error(f"cannot read the recording: {err}")
            return 1
        if self.updates == 0:
            log.error(
                f"{self.agent.step_count} transitions made no update (learning starts after "
                f"{max(self.agent.config.learning_starts, self.agent.config.batch_size)}): no checkpoint "
                "written"
            )
            return 1
        log.info(
            f"trained offline in {time.perf_counter() - started:.1f} s: {self.updates} updates, "
            f"{self.rejected} transitions rejected, {self.lost()} missing from the recording"
        )
        self.save_and_announce()
        end = time.monotonic() + 0.5  # let a listening decision node receive the announcement
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        return 0

    def bag_spec_problem(self, messages: Any) -> str | None:
        """Why the bag's ``spec`` rules it out for this trainer, if it does; a bag without one only warns."""
        from agrl_ros.recording import RecordingError

        seen = 0
        for message in messages:
            try:
                problem = self.check_spec(decode_spec(message.decode()))
            except (RecordingError, SpecError) as err:
                return f"unreadable spec: {err}"
            if problem is not None:
                return problem
            seen += 1
        if not seen:
            self.get_logger().warning(
                f"{self.bag} has no spec topic: its scenario cannot be checked, only the row width"
            )
        return None

    def lost(self) -> int:
        return sum(actor.gaps.lost for actor in self.actors.values())

    def status(self) -> dict[str, Any]:
        return {
            "actors": {a.topic: a.counts() for a in self.actors.values()},
            "transitions": self.agent.step_count,
            "updates": self.updates,
            "rejected": self.rejected,
            "lost": self.lost(),
            "last_checkpoint_step": self.last_saved_step,
        }

    def close(self) -> None:
        # Checkpoints already written stay (each is a complete file under its own name); a final one keeps
        # what was learned since the last, unless nothing new was observed.
        if self.mode == "online" and self.agent.step_count > self.last_saved_step and self.updates == 0:
            self.get_logger().warning(f"{self.agent.step_count} transitions made no update: no final checkpoint")
        elif self.mode == "online" and self.agent.step_count > self.last_saved_step:
            try:
                self.save_and_announce()
            except Exception as err:  # noqa: BLE001 - shutting down: report, do not mask the exit
                self.get_logger().error(f"final checkpoint not written: {err}")
        self.status_out.close()
        self.get_logger().info(f"per actor (received, lost, rejected): {self.status()['actors']}")


def _body(node: TrainerNode, executor: SingleThreadedExecutor) -> int:
    if node.mode == "offline":
        return node.run_offline(executor)
    while executor.context.ok() and not (node.exit_when_done and node.finished):
        executor.spin_once(timeout_sec=0.1)
    end = time.monotonic() + 0.5  # the final announcement reaches the decision nodes before this node goes
    while executor.context.ok() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    return 0


def main(args: list[str] | None = None) -> int:
    return run_node(TrainerNode, args, body=_body)


if __name__ == "__main__":
    raise SystemExit(main())
