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
a run that made no update writes no checkpoint and exits 1. With ``fleet_key_file`` online transitions are
learned from only with a valid HMAC from their bridge's "end" event (``SignedReplay``); a bag is trusted.

    ros2 run agrl_ros trainer_node --ros-args -r __ns:=/agrl -p checkpoint_dir:=/tmp/agrl -p checkpoint_every:=500
    ros2 run agrl_ros trainer_node --ros-args -r __ns:=/agrl -p "actors:=[car1, car2]"
    ros2 run agrl_ros trainer_node --ros-args -p mode:=offline -p bag:=runs/bag1
"""

from __future__ import annotations

import hmac
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from agrl_ros.checkpoint import file_sha256, shipped_prior_path
from agrl_ros.nodes.common import (
    LatchedStatus,
    ParameterError,
    declare,
    declare_fleet_key,
    declare_json_object,
    drain,
    limit_torch_threads,
    publisher,
    run_node,
    subscription,
    topic_name,
    transition_hmac,
)
from agrl_ros.offline import ActorStream, TransitionIntake, train_offline
from msg_spec import (
    SCENARIOS,
    SpecError,
    action_names,
    announcement_hmac,
    checkpoint_payload,
    decode_header,
    decode_json,
    decode_spec,
    encode_json,
    feature_names,
)


class SignedReplay:
    """With a fleet key, one actor's transitions are learned from only if signed: each waits here until its
    bridge's "end" event brings the episode's HMACs (``replay_hmac``, one per step, in step order), or is checked
    at once if they came first (the episode topic and the replay topic are not ordered with each other).
    Arrival order is kept. A transition whose HMAC does not match is rejected ("wrong signature"), and one
    without an HMAC once the end event of its episode (or of a later one) has come is rejected ("unsigned").
    A wrong one does not use up its step's HMAC, so a forged copy cannot push out the bridge's own row."""

    HELD = 20_000  # at most this many transitions and HMACs held per actor; beyond, the oldest go

    def __init__(self, key: bytes, accept: Callable[[Any], None], reject: Callable[[Any, str], None]) -> None:
        self.key, self.accept, self.reject = key, accept, reject
        self.held: list[tuple[tuple[int, int], Any]] = []  # (episode, step), message; in arrival order
        self.tags: dict[tuple[int, int], str] = {}
        self.ended = -1  # the latest episode whose end event came

    def transition(self, msg: Any) -> None:
        try:
            key = decode_header(msg)
        except SpecError:
            self.accept(msg)  # the intake rejects it for its header, and counts it
            return
        step = (key.episode, key.step)
        if step in self.tags:
            self._check(step, msg)
            return
        if step[0] <= self.ended:
            self.reject(msg, self._unsigned(step))
            return
        self.held.append((step, msg))
        if len(self.held) > self.HELD:
            self.reject(self.held.pop(0)[1], "unsigned: held too long without an HMAC")

    def end(self, episode: int, tags: Any) -> None:
        """The end event of ``episode`` with its HMACs (anything but a list of strings counts as none)."""
        if isinstance(tags, list) and all(isinstance(t, str) for t in tags):
            self.tags.update(((episode, i), tag) for i, tag in enumerate(tags))
            for old in list(self.tags)[: max(0, len(self.tags) - self.HELD)]:
                del self.tags[old]
        self.ended = max(self.ended, episode)
        held, self.held = self.held, []
        for step, msg in held:
            if step in self.tags:
                self._check(step, msg)
            elif step[0] <= self.ended:
                self.reject(msg, self._unsigned(step))
            else:
                self.held.append((step, msg))

    @staticmethod
    def _unsigned(step: tuple[int, int]) -> str:
        return f"unsigned: no HMAC for episode {step[0]} step {step[1]} in its end event"

    def _check(self, step: tuple[int, int], msg: Any) -> None:
        if hmac.compare_digest(self.tags[step], transition_hmac(self.key, msg)):
            del self.tags[step]
            self.accept(msg)
        else:
            self.reject(msg, f"wrong signature (hmac) for episode {step[0]} step {step[1]}")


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
            "global prior for the gate (eq. 15-17); empty = the scenario's shipped prior for the methods that need one",
        )
        self.overrides = declare_json_object(
            self,
            "settings",
            "JSON object of training settings (TrainConfig fields), as agrl's --set K=V "
            '(e.g. {"buffer_size": 100000, "learning_starts": 512})',
            deprecated_name="agent_overrides",
        )
        self.resume = declare(
            self,
            "resume",
            False,
            "online mode: continue from the newest complete checkpoint in checkpoint_dir (policy, agent state "
            "and replay), and save the replay with every checkpoint, so a killed trainer loses nothing it saved",
        )
        self.fleet_key = declare_fleet_key(self)
        limit_torch_threads()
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
                f"trainer_node: cannot build a {self.method} agent (method, prior, settings): {err}"
            ) from None
        self.last_saved_step = 0
        if self.resume and self.mode == "online":
            self._resume()
        self.pub_checkpoint = publisher(self, "checkpoint")
        streams = {}
        for name in dict.fromkeys(actors):
            try:
                topic = self.resolve_topic_name(topic_name("replay", name))
            except Exception as err:  # noqa: BLE001 - InvalidTopicNameException: its first line says why
                raise ParameterError(
                    f"trainer_node: parameter actors: {name!r} is not a namespace: {str(err).splitlines()[0]}"
                ) from None
            streams[topic] = ActorStream(name, topic)
        self.intake = TransitionIntake(
            self.agent, self.scenario, self.features, self.actions, streams, self.get_logger()
        )
        self.actors = streams
        self.signed = {
            topic: SignedReplay(
                self.fleet_key,
                lambda msg, a=actor: self.learn(a, msg),
                lambda msg, why, a=actor: self.intake.reject(a, why, msg),
            )
            for topic, actor in streams.items()
            if self.fleet_key is not None
        }
        self.status_out = LatchedStatus(self, "trainer_status", self.status)
        self.finished = False  # every actor done and received (announce_final_if_done)
        self.refused_events = 0  # with a fleet key: episode events without a valid signature
        if self.mode == "online":
            for actor in self.actors.values():
                subscription(self, "replay", lambda msg, a=actor: self.on_transition(a, msg), under=actor.name)
                subscription(self, "spec", lambda msg, a=actor: self.on_spec(a, msg), under=actor.name)
                subscription(self, "episode", lambda msg, a=actor: self.on_episode(a, msg), under=actor.name)
        elif not self.bag:
            raise ParameterError("trainer_node: mode offline needs the bag parameter")
        self.get_logger().info(
            f"{self.mode} {self.method} trainer for {self.scenario}; checkpoints in {self.checkpoint_dir}"
        )

    # ------------------------------------------------------------------------------------------------
    def _resume(self) -> None:
        """Load the newest checkpoint whose state and replay files are both there (each is written atomically,
        the replay last, so such a set is complete)."""
        from agrl_ros.agents import Agent

        for path in sorted(self.checkpoint_dir.glob(f"{self.method}_{self.scenario}_*.pt"), reverse=True):
            agent = self.agent
            if path.name.endswith(".state.pt") or not (
                agent.state_path(path).is_file() and agent.replay_path(path).is_file()
            ):
                continue
            self.agent = Agent.load(path)
            self.last_saved_step = self.agent.step_count
            self.get_logger().info(
                f"resumed from {path}: step {self.agent.step_count}, replay {len(self.agent.replay)} transitions"
            )
            return
        self.get_logger().info(f"resume: no complete checkpoint in {self.checkpoint_dir}; starting fresh")

    def on_spec(self, actor: ActorStream, msg: Any) -> None:
        try:
            actor.spec_problem = self.intake.check_spec(decode_spec(msg))
        except SpecError as err:  # the actor's contract is unknown: as a spec of another task, until a readable one
            actor.spec_problem = f"unreadable spec ({err})"
        if actor.spec_problem:
            self.get_logger().error(f"the spec of {actor.topic}: {actor.spec_problem}; they are rejected")

    def on_transition(self, actor: ActorStream, msg: Any) -> None:
        if actor.topic in self.signed:
            self.signed[actor.topic].transition(msg)
        else:
            self.learn(actor, msg)
        self.status_out.changed()
        self.announce_final_if_done()

    def learn(self, actor: ActorStream, msg: Any) -> None:
        # No checkpoint before the first update: the decision node would swap in an untrained policy.
        if (
            self.intake.learn_from(actor, msg)
            and self.intake.updates > 0
            and self.agent.step_count - self.last_saved_step >= self.checkpoint_every
        ):
            self.save_and_announce()

    def on_episode(self, actor: ActorStream, msg: Any) -> None:
        """An actor's episode events: "end" says how many transitions its bridge published, "done" that it
        stopped. A bridge that is done and fully received counts as finished (see ``announce_final_if_done``)."""
        try:
            event = decode_json(msg, ("event",))
        except SpecError:
            return
        if self.fleet_key is not None and not (
            isinstance(event.get("hmac"), str)
            and hmac.compare_digest(event["hmac"], announcement_hmac(event, self.fleet_key))
        ):
            self.refused_events += 1
            self.get_logger().warning(
                f"ignoring an unsigned or wrongly signed {event['event']!r} event on {actor.topic} "
                f"({self.refused_events} in all)",
                throttle_duration_sec=5.0,
            )
            return
        if event["event"] == "end" and isinstance(event.get("steps"), int):
            actor.published += event["steps"]
            if actor.topic in self.signed and isinstance(event.get("episode"), int):
                self.signed[actor.topic].end(event["episode"], event.get("replay_hmac"))
                self.status_out.changed()
        elif event["event"] == "done":
            actor.done = True
        self.announce_final_if_done()

    def announce_final_if_done(self) -> None:
        """Once every actor's bridge is done and each transition it published is here, write and announce the
        final checkpoint, while the graph is still up: one written at shutdown can no longer be announced
        (a SIGINT shuts the context down first), so the decision nodes would never run what was learned last.
        With ``exit_when_done`` the node then exits (a launch file shuts the fleet down on that)."""
        if self.finished or not all(actor.complete() for actor in self.actors.values()):
            return
        self.finished = True
        if self.intake.updates > 0 and self.agent.step_count > self.last_saved_step:
            self.get_logger().info("every actor is done and received: final checkpoint")
            self.save_and_announce()
        elif self.intake.updates == 0:
            self.get_logger().warning(
                f"every actor is done: {self.agent.step_count} transitions made no update, so there is no checkpoint"
            )

    def save_and_announce(self) -> Path:
        """Atomic write (agent.save → save_checkpoint: temp file + rename), then the announcement."""
        step = self.agent.step_count
        path = self.checkpoint_dir / f"{self.method}_{self.scenario}_{step:08d}.pt"
        self.agent.save(path, replay=self.resume, extra={"trained_by": f"trainer_node ({self.mode})"})
        self.last_saved_step = step
        try:
            self.pub_checkpoint.publish(
                encode_json(
                    checkpoint_payload(
                        str(path.resolve()), step, self.scenario, self.method, file_sha256(path), self.fleet_key
                    )
                )
            )
        except Exception as err:  # noqa: BLE001 - after shutdown the file is written but nobody can be told
            self.get_logger().warning(f"checkpoint {path} written but not announced: {err}")
        loss = f", loss {self.intake.last_loss:.4f}" if self.intake.last_loss is not None else ""
        self.get_logger().info(f"checkpoint {path} after {step} transitions, {self.intake.updates} updates{loss}")
        return path

    def run_offline(self, executor: SingleThreadedExecutor) -> int:
        code = train_offline(self.intake, self.bag, self.offline_epochs, keep_going=self.context.ok)
        if code == 0:
            self.save_and_announce()
            drain(executor)  # a listening decision node receives the announcement
        return code

    def status(self) -> dict[str, Any]:
        return {
            "actors": {a.topic: a.counts() for a in self.actors.values()},
            "transitions": self.agent.step_count,
            "updates": self.intake.updates,
            "rejected": self.intake.rejected,
            "lost": self.intake.lost(),
            "refused_events": self.refused_events,
            "last_checkpoint_step": self.last_saved_step,
        }

    def close(self) -> None:
        # Checkpoints already written stay (each is a complete file under its own name); a final one keeps
        # what was learned since the last, unless nothing new was observed.
        if self.mode == "online" and self.agent.step_count > self.last_saved_step and self.intake.updates == 0:
            self.get_logger().warning(f"{self.agent.step_count} transitions made no update: no final checkpoint")
        elif self.mode == "online" and self.agent.step_count > self.last_saved_step:
            try:
                self.save_and_announce()
            except Exception as err:  # noqa: BLE001 - shutting down: report, do not mask the exit
                self.get_logger().error(f"final checkpoint not written: {err}")
        held = sum(len(signed.held) for signed in self.signed.values())
        if held:  # their episodes' end events never came: neither learned from nor rejected
            self.get_logger().warning(f"{held} transitions were still waiting for their HMACs")
        self.status_out.close()
        self.get_logger().info(f"per actor (received, lost, rejected): {self.status()['actors']}")


def _body(node: TrainerNode, executor: SingleThreadedExecutor) -> int:
    if node.mode == "offline":
        return node.run_offline(executor)
    while executor.context.ok() and not (node.exit_when_done and node.finished):
        executor.spin_once(timeout_sec=0.1)
    drain(executor)  # the final announcement reaches the decision nodes before this node goes
    return 0


def main(args: list[str] | None = None) -> int:
    return run_node(TrainerNode, args, body=_body)


if __name__ == "__main__":
    raise SystemExit(main())
