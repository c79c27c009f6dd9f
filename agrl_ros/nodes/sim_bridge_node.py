"""sim_bridge_node: runs an AGRL scenario and exchanges observations and maneuvers over ROS 2.

Lock-step mode (the default, like carla-ros-bridge's synchronous mode): publish the observation, wait for
the maneuver that answers it (same episode, step and stamp) up to ``decision_timeout_s``; on timeout log it,
apply lane keep and go on. A stale or mismatched maneuver is logged and not applied. Free-running mode steps
at ``rate_hz`` and applies the answer that arrived in time, lane keep otherwise.

Publishes observations, per-step rewards and info, episode events with the paper's metrics, ``clock`` in
simulation time, the spec of its layout (latched), and transitions on the replay topic for the trainer, all
under the node's namespace. Transitions go out through an ``Outbox`` thread, so the loop never waits for a
replay reader (a killed one holds the writer up until its lease ends); "done" follows the last of them. The
loop makes no DDS call of its own while it runs: observations, steps, clock and events go out, in order, through
a second Outbox, and maneuvers are taken (and the executor served) by a receiver thread that hands the answer
over on an Event, so the loop's wait ends at its deadline whatever a DDS call does. A Fast DDS publish or wait
can hold for seconds after a peer was SIGKILLed (measured in ``agrl soak``: a step publish of 2.0 s, maneuver
waits 0.5-1.1 s past their deadline, while the killed decision node was still matched). With
``fleet_key_file`` every transition is signed (its HMAC in the episode's "end" event) and so is every event.
Simulation time runs on over the whole run: an episode starts one decision period after the last one ended, so
a ``use_sim_time`` node never sees time go back (the headers name the episode).

    ros2 run agrl_ros sim_bridge_node --ros-args -r __ns:=/agrl -p scenario:=lane-change -p episodes:=3 \
        -p env:='"{\"duration\": 30}"'
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from agrl_ros.nodes.common import (
    LockstepWait,
    Outbox,
    ParameterError,
    StartupError,
    declare,
    declare_fleet_key,
    declare_json_object,
    drain,
    publisher,
    run_node,
    subscription,
    transition_hmac,
)
from agrl_ros.nodes.recorder_node import RECORDER_NODE, RecorderWatch
from msg_spec import (
    SAFE_ACTION,
    SCENARIOS,
    ManeuverCodec,
    ObservationCodec,
    SpecError,
    StepCodec,
    StepKey,
    TransitionCodec,
    action_names,
    announcement_hmac,
    check_answer,
    decode_header,
    decode_spec,
    encode_json,
    feature_names,
    spec_mismatch,
    spec_payload,
)

# Transitions the replay Outbox may hold before the loop waits for room: a reader that was killed pins the
# writer's history (5,000) until its lease ends (20 s by default), and the Outbox holds what the loop makes
# meanwhile; only a learner that stays behind for longer slows the loop (backpressure).
REPLAY_OUTBOX = 20_000
LOOP_OUTBOX = 1_000  # observations, steps, clock and events queued for their thread (a few unless DDS holds it)
RECEIVER_POLL_S = 0.05  # the receiver's longest wait: how soon it serves the executor and sees a request to stop
FLUSH_S = 60.0  # before "done": how long the rest of the replay may take to go out
SLOW_PERIOD_S = 0.5  # a step longer than the decision timeout by this much is logged with where its time went


class SimBridgeNode(Node):
    def __init__(self, **node_options: Any) -> None:
        """``node_options`` go to ``rclpy.node.Node`` (e.g. ``parameter_overrides`` for an in-process bridge)."""
        super().__init__("sim_bridge_node", **node_options)
        self.scenario = declare(self, "scenario", "lane-change", "scenario to run", choices=SCENARIOS)
        overrides = declare_json_object(
            self,
            "env",
            "JSON object of scenario config overrides, as agrl's --env K=V "
            '(e.g. {"duration": 30, "road_engine": "fast"})',
            deprecated_name="scenario_config",
        )
        self.seed = declare(self, "seed", 0, "seed of the first episode; episode i uses seed + i", minimum=0)
        self.episodes = declare(self, "episodes", 0, "episodes to run, then exit (0 = run until stopped)", minimum=0)
        self.mode = declare(
            self, "mode", "lockstep", "wait for each maneuver, or step at rate_hz", choices=("lockstep", "free")
        )
        self.rate_hz = declare(self, "rate_hz", 10.0, "free-running mode: steps per second", minimum=0.01)
        self.timeout_s = declare(
            self,
            "decision_timeout_s",
            1.0,
            "lock-step mode: wait this long for the maneuver, then apply lane keep",
            minimum=0.0,
        )
        self.wait_for_decider_s = declare(
            self,
            "wait_for_decider_s",
            30.0,
            "before the first step, wait this long for a decision node to connect",
            minimum=0.0,
        )
        self.max_steps = declare(
            self,
            "max_steps",
            0,
            "stop after the episode in which the run reaches this many steps (0 = no limit)",
            minimum=0,
        )
        self.wait_for = declare(
            self,
            "wait_for_subscribers",
            [""],
            'before the first step, also wait for matched subscribers: topic keys, "key" or "key:count" '
            '(e.g. ["episode", "replay:2"]); bounded by wait_for_decider_s',
        )
        self.wait_for_recorder = declare(
            self,
            "wait_for_recorder",
            False,
            f"before the first step, wait for a {RECORDER_NODE} (agrl record) to appear and be ready, bounded by "
            "wait_for_decider_s; one already running is always waited for until it is ready (recorder/status)",
        )
        self.busy_wait_s = declare(
            self,
            "busy_wait_s",
            0.002,
            "lock-step mode: poll for the maneuver this long before blocking (0 = block at once); about one "
            "round trip keeps the core from idling between env.steps (docs/ros.md, Lock-step timing)",
            minimum=0.0,
        )
        self.publish_replay = declare(self, "publish_replay", True, "publish transitions on the replay topic")
        self.fleet_key = declare_fleet_key(self)  # signs each transition; the HMACs go out in the "end" event

        import sim_bridge  # lazy: highway-env is slow to import, and parameters are checked first
        from sim_bridge.config import default_config

        unknown = sorted(set(overrides) - set(default_config(self.scenario)))
        if unknown:  # a typo would otherwise be ignored silently
            raise ParameterError(
                f"sim_bridge_node: parameter env: {', '.join(unknown)} are not "
                f"{self.scenario} config keys (docs/scenarios.md lists them)"
            )
        try:
            self.env = sim_bridge.make(self.scenario, **overrides)
        except Exception as err:  # noqa: BLE001 - a bad override is a start-up error, not a traceback
            raise ParameterError(
                f"sim_bridge_node: parameter env: cannot build {self.scenario} with {overrides}: {err}"
            ) from None
        from sim_bridge.metrics import EpisodeMetrics

        self.metrics_class = EpisodeMetrics
        env = self.env.unwrapped
        self.feature_names, self.action_names = tuple(env.feature_names), tuple(env.action_names)
        # msg_spec is the contract the other nodes read: an env that drifted from it must not start
        drift = spec_mismatch(
            spec_payload(self.scenario, self.feature_names, self.action_names),
            self.scenario,
            feature_names(self.scenario),
            action_names(self.scenario),
        )
        if drift:
            raise StartupError(
                f"sim_bridge_node: {self.scenario} env does not follow msg_spec (env vs msg_spec: {drift})"
            )
        n_f, n_a = len(self.feature_names), len(self.action_names)
        self.obs_codec, self.maneuver_codec = ObservationCodec(n_f), ManeuverCodec(n_a)
        self.step_codec, self.transition_codec = StepCodec(), TransitionCodec(n_f, n_a)
        self.pub_obs = publisher(self, "observation")
        self.pub_step = publisher(self, "step")
        self.pub_replay = publisher(self, "replay")
        self.replay_out = Outbox(self, self.pub_replay, REPLAY_OUTBOX, "the learner is behind")
        # the loop's own topics, in the order they were put: no publish call on the loop's path
        self.loop_out = Outbox(self, self.pub_obs, LOOP_OUTBOX, "DDS holds the bridge's writers")
        self.pub_episode = publisher(self, "episode")
        self.pub_spec = publisher(self, "spec")
        self.pub_clock = publisher(self, "clock")
        self.sub_maneuver = subscription(self, "maneuver", self.on_maneuver)
        self.maneuver_wait = LockstepWait(self, self.sub_maneuver, gil_free_take=True)  # its receiver's
        self.recorders = RecorderWatch(self)
        self.receiver = ManeuverReceiver(self, self.maneuver_wait)
        self.lock = threading.Lock()  # pending, answer and rejected: the loop's and the receiver's
        self.answered = threading.Event()  # set by the receiver once the pending step has its answer
        spec = encode_json(
            spec_payload(
                self.scenario,
                self.feature_names,
                self.action_names,
                env.config["observation"],
                env.config["lanes_count"],
            )
        )
        try:  # what every reader will check: a bad observation range in env must stop here, not downstream
            decode_spec(spec)
        except SpecError as err:
            raise ParameterError(f"sim_bridge_node: parameter env: {err}") from None
        self.pub_spec.publish(spec)
        self.clock_msg = Clock()
        self.episode_start_time = 0.0  # simulation time at this episode's reset
        self.decision_period = 1.0 / float(env.config["policy_frequency"])
        self.pending: StepKey | None = None
        self.answer: tuple[int, bool] | None = None
        self.rejected = 0
        self.last_sent: float | None = None  # when the last observation went out, over episodes
        self.longest_period = 0.0  # the longest time between two observations since the last "end"
        self.publishing: dict[str, float] = {}  # seconds each publish of the last step took (slow steps' log)

    # ------------------------------------------------------------------------------------------------
    def on_maneuver(self, msg: Any) -> None:
        """The maneuver subscription's callback (the receiver's thread): the answer to the pending step, if it is."""
        try:
            key, action, explored = self.maneuver_codec.decode(msg)
        except SpecError as err:
            # A malformed answer to the pending step is still an answer: apply lane keep rather than wait.
            try:
                header = decode_header(msg)
            except SpecError:
                header = None
            with self.lock:
                self.rejected += 1
                answered = header is not None and header == self.pending
                if answered and self.answer is None:
                    self.answer = (SAFE_ACTION, False)
                    self.answered.set()
            self.get_logger().error(f"malformed maneuver: {err}; " + ("applying lane keep" if answered else "ignored"))
            return
        with self.lock:
            reason = check_answer(self.pending, key)
            if reason is not None:
                self.rejected += 1
            elif self.answer is None:
                self.answer = (action, explored)
                self.answered.set()
        if reason is not None:
            self.get_logger().warning(f"not applied: {reason}")

    def publish_event(self, event: dict[str, Any]) -> None:
        """An episode event; with a fleet key signed like a checkpoint announcement (its "hmac"), so that a trainer
        takes no "end" (its count, its replay HMACs) or "done" from anyone else."""
        if self.fleet_key is not None:
            event["hmac"] = announcement_hmac(event, self.fleet_key)
        self.loop_out.put(encode_json(event), self.pub_episode)

    def sim_time(self) -> float:
        """Simulation time of the run: the episode's start plus the env's own time, which restarts at 0."""
        return self.episode_start_time + float(self.env.unwrapped.time)

    def publish_clock(self) -> None:
        sim_time = self.sim_time()
        sec = int(sim_time)
        self.clock_msg.clock.sec, self.clock_msg.clock.nanosec = (
            sec,
            min(int(round((sim_time - sec) * 1e9)), 999_999_999),
        )
        self.loop_out.put(self.clock_msg, self.pub_clock)

    def wait_for_decider(self, executor: SingleThreadedExecutor) -> None:
        """Wait until a decision node's subscription and publisher are matched: a reliable, volatile topic
        drops what is published before the match, which would cost the first step a timeout."""
        publishers = {
            "observation": self.pub_obs,
            "step": self.pub_step,
            "replay": self.pub_replay,
            "episode": self.pub_episode,
            "spec": self.pub_spec,
            "clock": self.pub_clock,
        }
        wanted = []
        for item in (w for w in self.wait_for if w):
            key, _, count = item.partition(":")
            if key not in publishers:
                self.get_logger().error(f"wait_for_subscribers: {key!r} is not one of {sorted(publishers)}")
                continue
            wanted.append((publishers[key], int(count or 1)))
        deadline = time.monotonic() + self.wait_for_decider_s
        while time.monotonic() < deadline:
            others = all(pub.get_subscription_count() >= n for pub, n in wanted)
            decider = self.pub_obs.get_subscription_count() > 0 and self.sub_maneuver.get_publisher_count() > 0
            if others and decider and self.recorders.ready(publishers.values(), self.wait_for_recorder):
                executor.spin_once(timeout_sec=0.2)  # let the other side see the match too
                return
            executor.spin_once(timeout_sec=0.05)
        self.get_logger().warning(
            f"no decision node{' or recorder' if self.wait_for_recorder else ''} (or "
            f"wait_for_subscribers) after {self.wait_for_decider_s} s; starting anyway"
        )

    def await_answer(self, deadline: float) -> tuple[int, bool] | None:
        """The pending step's answer, or None at ``deadline`` (monotonic): the receiver hands it over on an Event,
        so the wait ends on time whatever a DDS call in another thread does. The first ``busy_wait_s`` poll,
        yielding the GIL to the receiver, to keep the core warm (docs/ros.md, Lock-step timing)."""
        busy_end = time.perf_counter() + min(self.busy_wait_s, max(0.0, deadline - time.monotonic()))
        while not self.answered.is_set() and time.perf_counter() < busy_end:
            time.sleep(0)
        self.answered.wait(max(0.0, deadline - time.monotonic()))
        self.receiver.check()
        with self.lock:
            answer, self.pending = self.answer, None
        return answer

    def send_observation(self, episode: int, step: int, obs: np.ndarray) -> tuple[StepKey, float]:
        """Queue the observation of ``step`` and make it the one a maneuver must answer."""
        key = StepKey.at(episode, step, self.sim_time())
        with self.lock:
            self.pending, self.answer = key, None
            self.answered.clear()
            if self.receiver.error is not None:  # it ended (Ctrl-C) before this clear: the wait must not block
                self.answered.set()
        sent = time.perf_counter()
        if self.last_sent is not None:
            self.longest_period = max(self.longest_period, sent - self.last_sent)
            if step == 0 and sent - self.last_sent > self.timeout_s + SLOW_PERIOD_S:
                self.get_logger().warning(
                    f"episode {episode}: {sent - self.last_sent:.3f} s between observations (across the reset)"
                )
        self.last_sent = sent
        self.loop_out.put(self.obs_codec.encode(key, obs))
        self.publishing["observation"] = time.perf_counter() - sent
        return key, sent

    # ------------------------------------------------------------------------------------------------
    def run(self, executor: SingleThreadedExecutor) -> int:
        if self.mode == "lockstep" or self.wait_for_decider_s > 0:
            self.wait_for_decider(executor)
        period = 1.0 / self.rate_hz
        episode = 0
        total = 0
        try:
            while (self.episodes == 0 or episode < self.episodes) and (self.max_steps == 0 or total < self.max_steps):
                total += self.run_episode(executor, episode, period)["steps"]
                episode += 1
        finally:
            self.receiver.stop()  # before run_node destroys the wait set the receiver waits on
        # "done" says every transition is out: a trainer counts the run complete on it
        deadline = time.monotonic() + FLUSH_S
        while not self.replay_out.flush(0.05) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0)
        if self.replay_out.pending():
            self.get_logger().error(
                f"{self.replay_out.pending()} transitions still unpublished after {FLUSH_S:.0f} s: a replay reader "
                "holds the writer up"
            )
        self.publish_event({"event": "done", "episodes": episode, "scenario": self.scenario})
        while not self.loop_out.flush(0.05) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0)
        drain(executor)
        return 0

    def run_episode(self, executor: SingleThreadedExecutor, episode: int, period: float) -> dict[str, Any]:
        """One episode over ROS; its summary, also published as the "end" event."""
        env, log = self.env, self.get_logger()
        self.receiver.start(executor)  # no-op while it runs (a bench calls run_episode without run)
        if episode > 0:  # the clock runs on: this episode starts one decision period after the last one ended
            self.episode_start_time = self.sim_time() + self.decision_period
        obs, _ = env.reset(seed=self.seed + episode)
        metrics = self.metrics_class()
        latencies: list[float] = []
        timeouts, rejected_before = 0, self.rejected
        env_time = 0.0  # wall time inside env.step: the rest of wall_s is ROS and waiting
        backpressure_s = 0.0  # wall time waiting for room in the replay Outbox: 0 unless a learner stayed behind
        signatures: list[str] = []  # with a fleet key: each published transition's HMAC, in step order
        started = time.perf_counter()
        self.publish_event(
            {"event": "start", "episode": episode, "scenario": self.scenario, "seed": self.seed + episode}
        )
        step, done = 0, False
        next_tick = time.monotonic()
        self.publishing = {}
        key, sent = self.send_observation(episode, step, obs)
        self.publish_clock()
        while not done:
            waited = time.perf_counter()
            if self.mode == "lockstep":
                answer = self.await_answer(time.monotonic() + self.timeout_s)
            else:
                next_tick += period
                answer = self.await_answer(next_tick)
                time.sleep(max(0.0, next_tick - time.monotonic()))  # free-running: keep the rate after an answer
            if answer is None:
                timeouts += 1
                action = SAFE_ACTION
                log.warning(
                    f"episode {episode} step {step}: no maneuver within "
                    f"{self.timeout_s if self.mode == 'lockstep' else period:.3f} s; applying lane keep"
                )
            else:
                latencies.append(time.perf_counter() - sent)
                action = answer[0]
            stepped = time.perf_counter()
            next_obs, reward, terminated, truncated, info = env.step(action)
            env_time += time.perf_counter() - stepped
            done = bool(terminated or truncated)
            acted, previous, published = key, sent, dict(self.publishing)
            if not done:
                # The next observation goes out before this step's bookkeeping: the decision node starts
                # on it while the step, replay and clock messages are encoded and published.
                key, sent = self.send_observation(episode, step + 1, next_obs)
                if sent - previous > self.timeout_s + SLOW_PERIOD_S:  # where a long step went, for a soak
                    log.warning(
                        f"episode {episode} step {step}: {sent - previous:.3f} s between observations (waiting "
                        f"for the maneuver {stepped - waited:.3f} s, env.step {sent - stepped:.3f} s, "
                        f"the last step's publishing {waited - previous:.3f} s: "
                        + ", ".join(f"{name} {seconds:.3f}" for name, seconds in published.items())
                        + ")"
                    )
            metrics.add(reward, info)
            started_publishing = time.perf_counter()
            self.loop_out.put(
                self.step_codec.encode_step(acted, reward, info, terminated, truncated, action), self.pub_step
            )
            self.publishing["step"] = time.perf_counter() - started_publishing
            if self.publish_replay:
                transition = self.transition_codec.encode_transition(
                    acted, obs, action, reward, next_obs, terminated, truncated
                )
                if self.fleet_key is not None:
                    signatures.append(transition_hmac(self.fleet_key, transition))
                backpressure_s += self.replay_out.put(transition)
            started_publishing = time.perf_counter()
            self.publish_clock()
            self.publishing["clock"] = time.perf_counter() - started_publishing
            obs, step = next_obs, step + 1
        wall = time.perf_counter() - started
        self.longest_period, period_max = 0.0, self.longest_period
        lat = np.asarray(latencies) * 1e3
        summary = {
            "event": "end",
            "episode": episode,
            "scenario": self.scenario,
            **metrics.summary(),
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "wall_s": wall,
            "steps_per_s": step / wall if wall > 0 else 0.0,
            "env_step_s": env_time,
            "replay_backpressure_s": backpressure_s,
            "replay_queued_max": self.replay_out.take_most_queued(),
            "step_period_max_s": period_max,
            "decision_timeouts": timeouts,
            "rejected_maneuvers": self.rejected - rejected_before,
            "decision_latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
            "decision_latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
            "decision_latency_ms": [round(float(x), 4) for x in lat],
            **({"replay_hmac": signatures} if self.fleet_key is not None and self.publish_replay else {}),
        }
        self.publish_event(summary)
        log.info(
            f"episode {episode}: return {summary['return']:.2f}, success {summary['success']}, collision "
            f"{summary['collision']}, {step} steps, {summary['steps_per_s']:.1f} steps/s, decision latency "
            f"p50 {summary['decision_latency_p50_ms'] or float('nan'):.2f} ms, {timeouts} timeouts"
        )
        return summary

    def close(self) -> None:
        self.receiver.stop()
        if self.context.ok():  # after a shutdown signal nothing can be published
            self.loop_out.flush(1.0)
        self.loop_out.close()
        unpublished = self.replay_out.close()
        if unpublished:  # stopped while a replay reader held the writer up: never sent, so never received
            self.get_logger().warning(f"{unpublished} transitions were not published: the node stopped first")
        self.maneuver_wait.destroy()
        self.env.close()


class ManeuverReceiver:
    """A thread that takes the bridge's maneuvers (its callback hands the answer to the loop) and serves the
    executor (parameter services, recorder status) while an episode runs, so that the loop itself never waits
    inside DDS. Started by the first episode; ``stop`` joins it. Ctrl-C (the context's shutdown) ends it and
    wakes the loop, which raises ``ExternalShutdownException`` from ``check``."""

    def __init__(self, node: SimBridgeNode, wait: LockstepWait) -> None:
        self.node, self.wait = node, wait
        self.thread: threading.Thread | None = None
        self.stopping = threading.Event()
        self.error: BaseException | None = None

    def start(self, executor: SingleThreadedExecutor) -> None:
        if self.thread is None:
            self.stopping.clear()
            self.thread = threading.Thread(target=self._run, args=(executor,), name="maneuvers", daemon=True)
            self.thread.start()

    def stop(self) -> None:
        if self.thread is not None:
            self.stopping.set()
            self.thread.join()
            self.thread = None

    def check(self) -> None:
        """Raise in the loop what ended the receiver (a shutdown: ``ExternalShutdownException``)."""
        if self.error is not None:
            raise self.error

    def _run(self, executor: SingleThreadedExecutor) -> None:
        try:
            while not self.stopping.is_set():
                self.wait.spin_once(RECEIVER_POLL_S)
                executor.spin_once(timeout_sec=0)
        except BaseException as err:  # noqa: BLE001 - handed to the loop, which raises it
            self.error = (
                err
                if isinstance(err, ExternalShutdownException) or self.node.context.ok()
                else (ExternalShutdownException())
            )
            self.node.answered.set()


def main(args: list[str] | None = None) -> int:
    return run_node(SimBridgeNode, args, body=lambda node, executor: node.run(executor))


if __name__ == "__main__":
    raise SystemExit(main())
