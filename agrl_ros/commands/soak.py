"""Fault-injection soak: the closed loop with an online trainer and a recorder, while nodes are killed and restarted.

``agrl soak --minutes 30 --json`` runs a lane-change bridge, a decision node, an online trainer (``resume``) and a
recorder in one namespace. At random times (``--kill-every`` seconds on average) one of the decision node, the
trainer and the recorder is killed with SIGKILL and restarted 0.5-2 s later (a recorder into a new bag), and
twice a second the bridge's observation topic gets a perturbed copy of the current one (malformed layout, a value
out of range, a duplicated header, an older header). It reports, as one JSON object with ``--json``:
decisions and timeouts, transitions published / received / rejected / lost (and published while no trainer ran),
checkpoints written and how many do not load, bag messages vs published, every process exit code, and

- ``signal_exits``: processes that ended by a signal they were not sent (target: none);
- ``persisted_lost``: transitions the trainer had saved (checkpoint + state + replay) before a kill that are not
  in its replay after the restart, same contents, with the same step count (target: 0);
- ``checkpoints_unloadable`` (target: 0) and ``stalled``: the loop stopped longer than the bridge's timeout, by
  the bridge's own clock (``step_period_max_s`` of its episodes: the longest time between two observations).
  ``max_step_gap_s`` is the same seen from this process, which also waits for the processes it kills.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import re
import signal
import tempfile
import time
from pathlib import Path
from typing import Any

from agrl_ros.commands._args import at_least


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=2.0, help="how long the loop runs under faults")
    parser.add_argument("--kill-every", type=float, default=20.0, help="mean seconds between kills")
    parser.add_argument(
        "--checkpoint-every",
        type=at_least(1),
        default=200,
        help="the trainer's checkpoint period in transitions (a short soak on a slow machine needs fewer)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the fault schedule")
    parser.add_argument("--out", default="", help="directory for logs, checkpoints and bags (default: a temp dir)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")


NS = "/agrl_soak"
TIMEOUT_S = 1.0  # the bridge's decision_timeout_s
STALL_SLACK_S = 0.5  # an env.step and its publishing on top of a timed-out wait: not a stall
SMALL = {"buffer_size": 100_000, "learning_starts": 64, "batch_size": 32, "train_every": 4}
VICTIMS = ("decision_node", "trainer_node", "recorder_node")


def main(args: argparse.Namespace) -> int:
    if args.minutes <= 0 or args.kill_every <= 0:
        raise ValueError("--minutes and --kill-every must be positive")
    from agrl_ros.nodes.processes import ensure_ros_env

    ensure_ros_env()
    root = Path(args.out or tempfile.mkdtemp(prefix="agrl-soak-"))
    report = Soak(root, args.seed, args.checkpoint_every).run(60.0 * args.minutes, args.kill_every)
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        for key, value in sorted(report.items()):
            print(f"{key}: {value}")
    bad = report["signal_exits"] or report["persisted_lost"] or report["checkpoints_unloadable"] or report["stalled"]
    return 1 if bad else 0


class Soak:
    def __init__(self, root: Path, seed: int, checkpoint_every: int = 200) -> None:
        self.root, self.rng, self.checkpoint_every = root, random.Random(seed), checkpoint_every
        self.checkpoints, self.bags = root / "checkpoints", 0
        self.sent: dict[str, list[int]] = {}  # label -> signals this soak sent it
        self.exits: dict[str, int | None] = {}
        self.incarnation = {name: 0 for name in VICTIMS}
        self.persisted_lost = 0
        self.resumes_unverified = 0  # restarts whose every incarnation was stopped while still starting
        self.resume_checks: list[dict[str, Any]] = []
        self.ends: list[dict[str, Any]] = []
        self.faults: list[tuple[float, str]] = []  # (when, which node was killed)
        self.loads: list[tuple[float, float]] = []  # (wall time, 1-minute load average)

    # ---------------------------------------------------------------------------------------------- processes
    def start(self, name: str) -> None:
        from agrl_ros.checkpoint import POLICY_DIR

        label = f"{name}.{self.incarnation[name]}"
        params: dict[str, Any] = {}
        if name == "decision_node":
            params = {"checkpoint_dirs": [str(POLICY_DIR), str(self.checkpoints)]}
        elif name == "trainer_node":
            params = {
                "checkpoint_dir": str(self.checkpoints),
                "checkpoint_every": self.checkpoint_every,
                "resume": True,
                "settings": json.dumps(SMALL),
            }
        elif name == "recorder_node":
            params = {"output": str(self.root / f"bag{self.bags}"), "topics": ["replay", "maneuver", "step"]}
            self.bags += 1
        self.procs.start(name, params, label=label, namespace=NS)
        self.sent[label] = []

    def label(self, name: str) -> str:
        return f"{name}.{self.incarnation[name]}"

    def kill(self, name: str) -> None:
        label = self.label(name)
        proc = self.procs.procs[label]
        if proc.poll() is None:
            self.sent[label].append(signal.SIGKILL)
            proc.send_signal(signal.SIGKILL)
        self.exits[label] = proc.wait(30)
        self.incarnation[name] += 1

    def stop(self, label: str) -> None:
        proc = self.procs.procs[label]
        if proc.poll() is None:
            self.sent[label].append(signal.SIGINT)
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except Exception:  # noqa: BLE001 - still running: make sure it ends, and say so in its exit code
                self.sent[label].append(signal.SIGKILL)
                proc.kill()
                proc.wait(10)
        self.exits[label] = proc.returncode

    # ---------------------------------------------------------------------------------------------- the run
    def run(self, seconds: float, kill_every: float) -> dict[str, Any]:
        from agrl_ros.nodes.client import AgrlClient
        from agrl_ros.nodes.common import publisher, subscription
        from agrl_ros.nodes.processes import NodeProcesses
        from msg_spec import TOPICS, ObservationCodec, SpecError, decode_header

        with AgrlClient(NS, name="agrl_soak") as client, NodeProcesses(self.root / "logs") as procs:
            self.procs = procs
            steps = client.collect("step")
            bridge_obs: list[Any] = []  # the bridge's latest observation (this client also publishes on the topic)
            codec = ObservationCodec(36)

            def on_observation(msg: Any) -> None:
                with contextlib.suppress(SpecError):
                    codec.decode(msg)
                    bridge_obs[:] = [msg]

            statuses, trainer_statuses = client.collect("status"), client.collect("trainer_status")
            self.trainer_statuses, self.trainer_down_at = trainer_statuses, None
            for name in VICTIMS:
                self.start(name)
            replay = TOPICS["replay"].name(NS)
            client.spin_until(lambda: client.node.count_subscribers(replay) >= 2, 120.0)  # trainer and recorder
            bridge_params = {
                "episodes": 0,
                "decision_timeout_s": TIMEOUT_S,
                "env": json.dumps({"road_engine": "fast", "duration": 40}),
                "wait_for_subscribers": ["replay:2", "step:2"],
            }
            procs.start("sim_bridge_node", bridge_params, label="sim_bridge_node", namespace=NS)
            self.sent["sim_bridge_node"] = []
            client.spin_until(lambda: bool(steps), 120.0)
            perturb = publisher(client.node, "observation")
            arrivals: list[float] = []
            without_trainer, per_trainer, seen_trainer_status = 0, {}, 0

            def on_step(_msg: Any) -> None:  # timed as it arrives, also while a fault is being injected
                nonlocal without_trainer
                # no trainer from its kill until its successor's first status (the graph keeps a killed
                # process's subscriptions until DDS notices, so it cannot tell)
                if self.trainer_down_at is not None and len(trainer_statuses) > self.trainer_down_at:
                    self.trainer_down_at = None
                arrivals.append(time.monotonic())
                without_trainer += self.trainer_down_at is not None

            subscription(client.node, "step", on_step)
            subscription(client.node, "observation", on_observation)
            end = time.monotonic() + seconds
            next_kill = time.monotonic() + self.rng.expovariate(1.0 / kill_every)
            next_perturb = time.monotonic() + 0.5
            next_load = 0.0
            while time.monotonic() < end:
                if time.monotonic() >= next_load:  # the machine's load, to set beside each slow step
                    self.loads.append((time.time(), os.getloadavg()[0]))
                    next_load = time.monotonic() + 5.0
                client.executor.spin_once(timeout_sec=0.02)
                now = time.monotonic()
                while seen_trainer_status < len(trainer_statuses):
                    per_trainer[self.label("trainer_node")] = json.loads(trainer_statuses[seen_trainer_status].data)
                    seen_trainer_status += 1
                if now >= next_perturb and bridge_obs:
                    perturb.publish(self.perturbed(bridge_obs[0]))
                    next_perturb = now + 0.5
                if now >= next_kill:
                    self.fault(self.rng.choice(VICTIMS), client)
                    next_kill = time.monotonic() + self.rng.expovariate(1.0 / kill_every)
            self.stop("sim_bridge_node")
            client.spin_until(lambda: False, 1.5)  # the last transitions reach the trainer
            for name in VICTIMS:
                self.stop(self.label(name))
            client.spin_until(lambda: False, 0.5)
            for status in trainer_statuses[seen_trainer_status:]:
                per_trainer[self.label("trainer_node")] = json.loads(status.data)
            self.check_resumes()
            decision = [json.loads(s.data) for s in statuses]
            self.ends = [e for e in client.events if e["event"] == "end"]
            published = len(steps)
            keys = {tuple(decode_header(m)[:2]) for m in steps}
        return self.report(arrivals, published, len(keys), without_trainer, per_trainer, decision)

    def perturbed(self, msg: Any) -> Any:
        """A copy of the bridge's latest observation, broken one way."""
        from std_msgs.msg import Float64MultiArray

        out = Float64MultiArray(layout=msg.layout, data=list(msg.data))
        kind = self.rng.choice(("malformed", "out_of_range", "duplicate", "reordered"))
        if kind == "malformed":
            out.data = out.data[:-3]
        elif kind == "out_of_range":
            out.data[4 + self.rng.randrange(len(out.data) - 4)] = 1.5
        elif kind == "reordered":
            out.data[1] = max(0.0, out.data[1] - 3)
        return out  # "duplicate": the same header again

    def fault(self, name: str, client: Any) -> None:
        self.faults.append((time.monotonic(), name))
        persisted = self.newest_complete() if name == "trainer_node" else None
        if name == "trainer_node":
            self.trainer_down_at = len(self.trainer_statuses)
        self.kill(name)
        client.spin_until(lambda: False, self.rng.uniform(0.5, 2.0))
        self.start(name)
        if persisted is not None:
            self.resume_checks.append({"label": self.label(name), "persisted": persisted})

    def newest_complete(self) -> Path | None:
        for path in sorted(self.checkpoints.glob("*.pt"), reverse=True):
            if path.name.endswith(".state.pt"):
                continue
            if path.with_suffix(".state.pt").is_file() and path.with_suffix(".replay.npz").is_file():
                return path
        return None

    def check_resumes(self) -> None:
        """Each restarted trainer resumed from (at least) what was persisted before its kill, with the same
        step count, and its replay starts with exactly those transitions."""
        import numpy as np

        from agrl_ros.checkpoint import load_checkpoint
        from agrl_ros.replay import ReplayBuffer

        for check in self.resume_checks:
            before = check["persisted"]
            old = ReplayBuffer.load(before.with_suffix(".replay.npz"))
            # the first incarnation from this one on that finished starting (one killed while starting did not)
            name, first = check["label"].rsplit(".", 1)
            logs = [self.procs.log(f"{name}.{i}") for i in range(int(first), self.incarnation[name] + 1)]
            resumed = [line for log in logs for line in log.splitlines() if "resumed from" in line][:1]
            after = self.newest_complete()
            check["resumed"] = resumed[0].split("resumed from ", 1)[1] if resumed else None
            failed = ("resume: no complete checkpoint", "Traceback", "[ERROR]")
            if not resumed and not any(mark in log for log in logs for mark in failed):
                self.resumes_unverified += 1  # every incarnation since was stopped before it had loaded anything
                continue
            if not resumed or after is None:
                self.persisted_lost += len(old)
                continue
            step = int(resumed[0].split("step ", 1)[1].split(",")[0])
            new = ReplayBuffer.load(after.with_suffix(".replay.npz"))
            n = len(old)
            same = (
                step >= load_checkpoint(before).extra["step_count"]
                and len(new) >= n
                and np.array_equal(old.obs[:n], new.obs[:n])
                and np.array_equal(old.reward[:n], new.reward[:n])
                and np.array_equal(old.action[:n], new.action[:n])
            )
            self.persisted_lost += 0 if same else n

    def slow_steps(self) -> list[dict[str, Any]]:
        """The bridge's steps that took longer than its timeout plus its SLOW_PERIOD_S, from its log (where the
        time went, and each publish of the step before; a step across a reset has only its period), each with the
        machine's 1-minute load average at the nearest sample."""
        pattern = re.compile(
            r"\[(\d+\.\d+)\].*?: episode \d+ step \d+: ([\d.]+) s between observations \(waiting for the maneuver "
            r"([\d.]+) s, env.step ([\d.]+) s, the last step's publishing ([\d.]+) s: ([^)]*)\)"
        )
        reset = re.compile(r"\[(\d+\.\d+)\].*?: episode \d+: ([\d.]+) s between observations \(across the reset\)")
        log = self.procs.log("sim_bridge_node")
        slow: list[dict[str, Any]] = []
        for match in pattern.finditer(log):
            at, period, wait, env, publishing = (float(x) for x in match.groups()[:5])
            slow.append({"period_s": period, "wait_s": wait, "env_step_s": env, "publishing_s": publishing})
            slow[-1].update({"publishes_s": match.group(6), "load": self.load_at(at)})
        for match in reset.finditer(log):
            at, period = (float(x) for x in match.groups())
            slow.append({"period_s": period, "across_reset": True, "load": self.load_at(at)})
        return slow

    def load_at(self, when: float) -> float | None:
        return min(self.loads, key=lambda sample: abs(sample[0] - when))[1] if self.loads else None

    def report(
        self,
        arrivals: list[float],
        published: int,
        distinct: int,
        without_trainer: int,
        per_trainer: dict[str, dict[str, Any]],
        decision: list[dict[str, Any]],
    ) -> dict[str, Any]:
        from agrl_ros.checkpoint import CheckpointError, load_checkpoint
        from agrl_ros.recording import RecordingError, read_bag

        gaps = [b - a for a, b in zip(arrivals, arrivals[1:], strict=False)]
        worst = max(range(len(gaps)), key=gaps.__getitem__) if gaps else None
        before = [(t, n) for t, n in self.faults if worst is not None and t <= arrivals[worst + 1]]
        worst_after = f"{before[-1][1]} killed {arrivals[worst] - before[-1][0]:.1f} s before" if before else None
        files = [p for p in self.checkpoints.glob("*.pt") if not p.name.endswith(".state.pt")]
        unloadable = 0
        for path in files:
            try:
                load_checkpoint(path)
            except CheckpointError:
                unloadable += 1
        bags, empty_bags = {}, []
        for i in range(self.bags):
            path = self.root / f"bag{i}"
            try:
                bags[path.name] = sum(1 for m in read_bag(path) if m.topic.endswith("/replay")) if path.exists() else 0
            except RecordingError:  # a recorder killed before it had written the MCAP header: an empty file
                bags[path.name] = 0
                empty_bags.append(path.name)
        signal_exits = [
            label
            for label, code in self.exits.items()
            if code is not None and code < 0 and -code not in self.sent[label]
        ]
        received = sum(sum(a["received"] for a in s["actors"].values()) for s in per_trainer.values())
        rejected = sum(s["rejected"] for s in per_trainer.values())
        lost = sum(s["lost"] for s in per_trainer.values())
        last_decision = decision[-1] if decision else {}
        period = max((e["step_period_max_s"] for e in self.ends), default=0.0)
        return {
            "root": str(self.root),
            "steps_published": published,
            "distinct_steps": distinct,
            "transitions_published_without_trainer": without_trainer,
            "transitions_received": received,
            "transitions_rejected": rejected,
            "transitions_lost": lost,
            "transitions_unaccounted": published - without_trainer - received - rejected - lost,
            "episodes_completed": len(self.ends),
            "decisions_answered": sum(e["steps"] - e["decision_timeouts"] for e in self.ends),
            "timeouts_answered_with_lane_keep": sum(e["decision_timeouts"] for e in self.ends),
            "rejected_maneuvers": sum(e["rejected_maneuvers"] for e in self.ends),
            "replay_backpressure_s_max": max((e["replay_backpressure_s"] for e in self.ends), default=0.0),
            "replay_queued_max": max((e["replay_queued_max"] for e in self.ends), default=0),
            "bridge_step_period_max_s": period,
            "episode_wall_s_max": max((e["wall_s"] for e in self.ends), default=0.0),
            "decision_status_last_incarnation": last_decision,
            "checkpoints_written": len(files),
            "checkpoints_unloadable": unloadable,
            "bag_replay_messages": bags,
            "bag_replay_total": sum(bags.values()),
            "bags_killed_before_their_header": empty_bags,
            "trainer_restarts_checked": len(self.resume_checks) - self.resumes_unverified,
            "trainer_restarts_unverified": self.resumes_unverified,
            "persisted_lost": self.persisted_lost,
            "exit_codes": self.exits,
            "signal_exits": signal_exits,
            "max_step_gap_s": max(gaps) if gaps else None,
            "max_step_gap_after": worst_after,
            "faults": len(self.faults),
            "stalled": period > TIMEOUT_S + STALL_SLACK_S,
            "slow_steps": self.slow_steps(),
            "load_1min_median": sorted(load for _, load in self.loads)[len(self.loads) // 2] if self.loads else None,
        }
