"""Learning from transitions as the trainer node receives them, and from a recording: no rclpy here.

``TransitionIntake`` is what the trainer node does with each replay row, online or offline: decode and check it
(msg_spec), learn from it with the shared ``Agent`` (``observe`` then ``learn``), and count it per actor as
received, rejected (malformed, or from another task) or lost (never arrived: a gap in the actor's episode/step
sequence). A rejected row is never also counted lost. ``train_offline`` makes passes over the replay topics of
a rosbag2 recording (``agrl_ros.recording.read_bag``); a recording cut short trains on what it holds.

    intake = TransitionIntake(agent, "lane-change", features, actions, {"/agrl/replay": ActorStream("")}, log)
    code = train_offline(intake, "runs/bag1", epochs=2)   # 0: trained; 1: nothing usable (logged)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from msg_spec import GapCounter, SpecError, TransitionCodec, decode_header, decode_spec, spec_mismatch

LOGGED_REJECTIONS = 20  # one line each for the first malformed rows; after that they are counted, not logged
GAP_LOG_PERIOD_S = 1.0  # at most one "missing" line per actor this often (a burst of gaps must not flood the log)


class Log(Protocol):
    """What is logged to: an rclpy logger or a ``logging.Logger`` (``info``, ``warning``, ``error``)."""

    def info(self, message: str) -> Any: ...

    def warning(self, message: str) -> Any: ...

    def error(self, message: str) -> Any: ...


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
    last_gap_log: float = -GAP_LOG_PERIOD_S

    def counts(self) -> dict[str, int]:
        return {"received": self.received, "lost": self.gaps.lost, "rejected": self.rejected}

    def complete(self) -> bool:
        """Its bridge is done and every transition it published is accounted for (learned, rejected or lost)."""
        return self.done and self.received + self.rejected + self.gaps.lost >= self.published


class TransitionIntake:
    """Decode, check, count and learn from replay rows, per actor (see the module docstring)."""

    def __init__(
        self,
        agent: Any,
        scenario: str,
        features: tuple[str, ...],
        actions: tuple[str, ...],
        actors: dict[str, ActorStream],
        log: Log,
    ) -> None:
        self.agent, self.scenario, self.features, self.actions = agent, scenario, features, actions
        self.actors = actors  # by resolved replay topic
        self.log = log
        self.codec = TransitionCodec(len(features), len(actions))
        self.rejected = 0
        self.updates = 0
        self.last_loss: float | None = None

    def reject(self, actor: ActorStream, reason: str, msg: Any = None) -> None:
        """Count a row that arrived and is not learned from; its header, if readable, keeps the gap count right."""
        actor.rejected += 1
        self.rejected += 1
        try:
            key = decode_header(msg)
        except SpecError:
            actor.gaps.see_unplaced()
        else:
            self._see(actor, key.episode, key.step)
        if self.rejected <= LOGGED_REJECTIONS:
            more = "; further ones are counted, not logged" if self.rejected == LOGGED_REJECTIONS else ""
            self.log.error(f"rejected transition {self.rejected}: {reason}{more}")

    def learn_from(self, actor: ActorStream, msg: Any) -> bool:
        """Decode one transition and learn from it; False (logged, counted) if it is malformed or foreign."""
        if actor.spec_problem is not None:
            self.reject(actor, actor.spec_problem, msg)
            return False
        try:
            t = self.codec.decode_transition(msg)
        except SpecError as err:
            self.reject(actor, str(err), msg)
            return False
        actor.received += 1
        self._see(actor, t.key.episode, t.key.step)
        self.agent.observe(t.obs, t.action, t.reward, t.next_obs, t.terminated, t.truncated)
        stats = self.agent.learn()
        if stats is not None:
            self.updates += 1
            self.last_loss = stats.get("loss")
        return True

    def _see(self, actor: ActorStream, episode: int, step: int) -> None:
        lost = actor.gaps.see(episode, step)
        now = time.monotonic()
        if lost and now - actor.last_gap_log >= GAP_LOG_PERIOD_S:
            actor.last_gap_log = now
            self.log.warning(
                f"{lost} transitions before episode {episode} step {step} of {actor.topic} are missing "
                f"({actor.gaps.lost} in all)"
            )

    def check_spec(self, spec: dict[str, Any]) -> str | None:
        """Why transitions described by ``spec`` (a bridge's or a bag's) cannot train this agent, if they cannot."""
        problem = spec_mismatch(spec, self.scenario, self.features, self.actions)
        if problem is None:
            return None
        return (
            f"its transitions come from another task (theirs vs this trainer's: {problem}); scenario:="
            f"{spec.get('scenario')} would fit"
        )

    def lost(self) -> int:
        return sum(actor.gaps.lost for actor in self.actors.values())


def train_offline(
    intake: TransitionIntake, bag: str | Path, epochs: int = 1, keep_going: Callable[[], bool] = lambda: True
) -> int:
    """``epochs`` passes over the replay topics of ``bag`` (``intake.actors``' keys); 0 once something was learned
    (at least one update), 1 with the reason logged otherwise. ``keep_going`` is asked before each row: False
    stops early (a node being shut down), keeping what was learned. Writing the checkpoint is the caller's."""
    from agrl_ros.recording import RecordingError, bag_topics, read_bag

    log, topics = intake.log, list(intake.actors)
    started = time.perf_counter()
    try:
        problem = _bag_spec_problem(intake, read_bag(bag, [t.rsplit("/", 1)[0] + "/spec" for t in topics]), bag)
        if problem:
            log.error(f"{bag}: {problem}; nothing trained")
            return 1
        for epoch in range(epochs):
            count = 0
            for message in read_bag(bag, topics):
                if not keep_going():
                    log.warning(f"stopped during epoch {epoch + 1}: keeping what was learned")
                    break
                actor = intake.actors[message.topic]
                try:
                    msg = message.decode()
                except RecordingError as err:
                    intake.reject(actor, str(err))
                    continue
                count += intake.learn_from(actor, msg)
            log.info(
                f"epoch {epoch + 1}/{epochs}: {count} transitions from {bag}, "
                f"{intake.rejected} rejected so far, {intake.lost()} missing"
            )
            if count == 0 and keep_going():
                others = sorted(bag_topics(bag))
                hint = [t for t in others if t.endswith("/replay")]
                log.error(
                    f"{bag} holds no usable {', '.join(topics)} transitions ({intake.rejected} "
                    f"rejected); its topics: {others}"
                    + (
                        f" (start the trainer in the namespace of one of {hint} with -r __ns:=..., or "
                        "list them in actors:=[...])"
                        if hint
                        else ""
                    )
                )
                return 1
            if not keep_going():
                break
    except (RecordingError, OSError) as err:
        log.error(f"cannot read the recording: {err}")
        return 1
    agent = intake.agent
    if intake.updates == 0:
        log.error(
            f"{agent.step_count} transitions made no update (learning starts after "
            f"{max(agent.config.learning_starts, agent.config.batch_size)}): no checkpoint written"
        )
        return 1
    log.info(
        f"trained offline in {time.perf_counter() - started:.1f} s: {intake.updates} updates, "
        f"{intake.rejected} transitions rejected, {intake.lost()} missing from the recording"
    )
    return 0


def _bag_spec_problem(intake: TransitionIntake, messages: Any, bag: str | Path) -> str | None:
    """Why the bag's ``spec`` rules it out for this trainer, if it does; a bag without one only warns."""
    from agrl_ros.recording import RecordingError

    seen = 0
    for message in messages:
        try:
            problem = intake.check_spec(decode_spec(message.decode()))
        except (RecordingError, SpecError) as err:
            return f"unreadable spec: {err}"
        if problem is not None:
            return problem
        seen += 1
    if not seen:
        intake.log.warning(f"{bag} has no spec topic: its scenario cannot be checked, only the row width")
    return None
