"""Issue 12 over real rclpy processes: the decision node survives any header and counts what it did not
decide, the offline trainer keeps what a damaged bag holds and refuses what does not fit, the demo ends with
a dead node's error, and a recording started beside the bridge misses nothing."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from types import SimpleNamespace

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

import msg_spec
from agrl_ros.checkpoint import load_checkpoint, save_checkpoint, shipped_policy_path
from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher
from agrl_ros.nodes.processes import NodeProcesses, ros_args
from agrl_ros.recording import BagWriter, read_bag
from msg_spec import (
    NO_KEY,
    SAFE_ACTION,
    TOPICS,
    ObservationCodec,
    StepKey,
    TransitionCodec,
    checkpoint_payload,
    decode_json,
    encode_json,
    spec_payload,
)

NS = "/t_hard"
FAST = {"road_engine": "fast", "duration": 6, "vehicles_count": 20}
SMALL = {"buffer_size": 2000, "learning_starts": 8, "batch_size": 8}
ZEROS = np.zeros(36)


def _raw(values, stride=36):
    msg = Float64MultiArray()
    msg.layout = MultiArrayLayout(dim=[MultiArrayDimension(label="feature", size=36, stride=stride)], data_offset=4)
    msg.data = [float(v) for v in values]
    return msg


def _spec(scenario):
    return spec_payload(scenario, msg_spec.feature_names(scenario), msg_spec.action_names(scenario))


@pytest.fixture(scope="module")
def decider():
    with AgrlClient(NS, name="t_hard_client") as client, NodeProcesses() as procs:
        maneuvers, statuses = client.collect("maneuver"), client.collect("status")
        # announced checkpoints are accepted from the test's temporary directories (checkpoint_dirs)
        proc = procs.start("decision_node", {"checkpoint_dirs": [tempfile.gettempdir()]}, namespace=NS)
        assert client.wait_for_publishers(["maneuver", "status"], 60.0), procs.log("decision_node")[-3000:]
        pub = publisher(client.node, "observation")
        client.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
        client.spin_until(lambda: False, 0.3)

        def ask(msg):
            before = len(maneuvers)
            pub.publish(msg)
            assert client.spin_until(lambda: len(maneuvers) > before, 10.0), procs.log("decision_node")[-2000:]
            d.answered += 1
            return [int(v) for v in maneuvers[-1].data]

        def status(done=lambda s: True):
            """The latest status once it counts every observation answered so far (it lags by up to 0.25 s)."""

            def fresh(s):
                return s["observations"] >= d.answered and done(s)

            client.spin_until(lambda: bool(statuses) and fresh(decode_json(statuses[-1])), 10.0)
            return decode_json(statuses[-1])

        d = SimpleNamespace(client=client, procs=procs, proc=proc, pub=pub, ask=ask, status=status, answered=0)
        yield d


def test_any_header_is_answered_and_the_node_lives(decider):
    """Item 1 (1e19 killed the node with OverflowError) and item 8 (out of range = the -1 answer; stride 0)."""
    before = decider.status()["reasons"].get("malformed observation", 0)
    for head in [(1e19, 0, 0, 0), (0, 1e300, 0, 0), (0, 0, 1e19, 0), (0, -1, 0, 0), (0, 2.5, 0, 0), (0, 0, 0, 1e9)]:
        assert decider.ask(_raw([*head, *ZEROS])) == [*NO_KEY, SAFE_ACTION, 0], head
    assert decider.ask(_raw([5, 0, 0, 0, *ZEROS], stride=0)) == [5, 0, 0, 0, SAFE_ACTION, 0]
    assert decider.proc.poll() is None, decider.procs.log("decision_node")[-2000:]
    assert decider.ask(ObservationCodec(36).encode(StepKey(5, 1, 0, 0), ZEROS))[:4] == [5, 1, 0, 0]  # decides again
    status = decider.status(lambda s: s["reasons"].get("malformed observation", 0) >= before + 7)
    assert status["reasons"]["malformed observation"] == before + 7 and status["decisions"] >= 1
    log = decider.procs.log("decision_node")
    assert "header out of range" in log and "strides [0]" in log


def test_a_burst_is_answered_in_part_and_the_drops_are_counted(decider):
    """Item 7: the depth-10 queue drops most of a burst; the node now logs and counts the drops."""
    start = decider.status()
    codec = ObservationCodec(36)
    for step in range(1000):
        decider.pub.publish(codec.encode(StepKey(40, step, step, 0), ZEROS))

    def settled(s):
        return s["observations"] - start["observations"] + s["dropped"] - start["dropped"] == 1000

    status = decider.status(settled)
    assert settled(status), (start, status)
    decider.answered = status["observations"]
    assert status["dropped"] > start["dropped"]
    assert "never reached this node" in decider.procs.log("decision_node")


def test_a_spec_of_another_task_makes_every_answer_a_counted_fallback(decider):
    """Item 11: merging has lane change's 36 features; only the scenario and the 5 actions tell it apart. An
    unreadable spec is answered the same way, and a fitting one lifts either."""
    spec = publisher(decider.client.node, "spec")
    before = decider.status()["reasons"].get("spec mismatch", 0)
    spec.publish(encode_json(_spec("merging")))
    assert decider.client.spin_until(lambda: "does not fit the policy" in decider.procs.log("decision_node"), 10.0)
    assert decider.ask(ObservationCodec(36).encode(StepKey(41, 0, 0, 0), ZEROS)) == [41, 0, 0, 0, SAFE_ACTION, 0]
    assert decider.status(lambda s: "spec mismatch" in s["reasons"])["reasons"]["spec mismatch"] == before + 1
    spec.publish(encode_json(_spec("lane-change")))
    decider.client.spin_until(lambda: False, 0.5)
    decider.ask(ObservationCodec(36).encode(StepKey(41, 1, 0, 0), ZEROS))
    assert decider.status()["reasons"]["spec mismatch"] == before + 1  # the matching spec lifts it
    # an unreadable spec (a range JSON allows but no float holds) leaves the bridge's contract unknown: lane keep
    spec.publish(
        String(data=json.dumps(_spec("lane-change"))[:-1] + ', "observation": {"x_range": 1' + "0" * 400 + "}}")
    )
    assert decider.client.spin_until(lambda: "spec is unreadable" in decider.procs.log("decision_node"), 10.0)
    assert decider.ask(ObservationCodec(36).encode(StepKey(41, 2, 0, 0), ZEROS)) == [41, 2, 0, 0, SAFE_ACTION, 0]
    assert (
        decider.status(lambda s: s["reasons"]["spec mismatch"] == before + 2)["reasons"]["spec mismatch"] == before + 2
    )
    spec.publish(encode_json(_spec("lane-change")))
    decider.client.spin_until(lambda: False, 0.5)
    decider.ask(ObservationCodec(36).encode(StepKey(41, 3, 0, 0), ZEROS))
    assert decider.status()["reasons"]["spec mismatch"] == before + 2
    decider.client.node.destroy_publisher(spec)


def test_a_checkpoint_for_another_scenario_is_not_swapped_in(decider, tmp_path):
    shipped = load_checkpoint(shipped_policy_path())
    other = save_checkpoint(
        tmp_path / "merging.pt",
        shipped.model,
        scenario="merging",
        feature_names=shipped.feature_names,
        action_names=shipped.action_names,
    )
    publisher(decider.client.node, "checkpoint").publish(
        encode_json(checkpoint_payload(str(other), 1, "merging", "agrl"))
    )
    assert decider.client.spin_until(lambda: "does not fit it" in decider.procs.log("decision_node"), 10.0)
    assert "reloaded policy" not in decider.procs.log("decision_node")


def test_a_policy_that_does_not_fit_the_scenario_is_refused_at_start():
    params = {"scenario": "merging", "checkpoint": str(shipped_policy_path())}
    proc = subprocess.run(
        [sys.executable, "-m", "agrl_ros.nodes.decision_node", *ros_args(params, "/t_hard_start")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "does not fit scenario merging" in proc.stderr and "3 vs 5 actions" in proc.stderr
    assert "Traceback" not in proc.stderr


# ---------------------------------------------------------------------------------------------------- offline trainer
REPLAY, SPEC = TOPICS["replay"].name(), TOPICS["spec"].name()
ROWS = TransitionCodec(36, 3)


def _row(step, terminated=0.0, truncated=0.0, episode=0):
    msg = ROWS.encode_transition(StepKey(0, step, step, 0), ZEROS, 1, 0.1, ZEROS, False, False)
    msg.data[0], msg.data[-2], msg.data[-1] = float(episode), terminated, truncated
    return serialize_message(msg)


def _bag(path, rows, bad=(), replay=REPLAY, spec="lane-change", cut=None):
    topics = {replay: "std_msgs/msg/Float64MultiArray", SPEC: "std_msgs/msg/String"}
    with BagWriter(path, topics) as writer:
        writer.write(SPEC, 1, serialize_message(encode_json(_spec(spec))))
        for i, data in enumerate([*bad, *(_row(s) for s in range(rows))]):
            writer.write(replay, 10 + i, data)
    if cut is not None:  # cut after closing: metadata.yaml stays, the MCAP loses its end
        mcap = next(path.glob("*.mcap"))
        mcap.write_bytes(mcap.read_bytes()[: int(cut * mcap.stat().st_size)])
    return path


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    """Four offline trainer runs at once (each is mostly the torch import)."""
    root = tmp_path_factory.mktemp("offline")
    bad = [_row(0, terminated=2.0), _row(0, truncated=-1.0), _row(0, episode=1e19), b"\x00\x01\x00\x00garbage"]
    bags = {
        "damaged": (_bag(root / "damaged", 120, bad=bad, cut=0.6), {}),
        "robot2": (_bag(root / "robot2", 40, replay="/robot2/agrl/replay"), {}),
        "few": (_bag(root / "few", 5), {}),
        "merging": (_bag(root / "merging", 40), {"scenario": "merging"}),
    }
    procs = {}
    for name, (bag, extra) in bags.items():
        params = {
            "mode": "offline",
            "bag": str(bag),
            "checkpoint_dir": str(root / f"out_{name}"),
            "settings": json.dumps(SMALL),
            **extra,
        }
        if name == "merging":
            params["method"] = "dueling"  # no prior needed: the refusal must come from the bag's spec
        cmd = [sys.executable, "-m", "agrl_ros.nodes.trainer_node", *ros_args(params, "/agrl")]
        procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = {name: (p.communicate(timeout=180)[0], p.returncode) for name, p in procs.items()}
    return root, out


def _checkpoints(directory):
    return [p for p in directory.glob("*.pt") if not p.name.endswith(".state.pt")] if directory.exists() else []


def test_damaged_bag_trains_on_what_it_holds(offline):
    """Items 2 (cut MCAP beside metadata.yaml), 3 (undecodable CDR), 5 (flags 2 / -1, header 1e19)."""
    root, out = offline
    log, code = out["damaged"]
    assert code == 0, log[-3000:]
    assert "Traceback" not in log and "cut short" in log
    assert "not 0 or 1" in log and "header out of range" in log and "undecodable" in log
    assert "4 transitions rejected" in log
    (checkpoint,) = _checkpoints(root / "out_damaged")
    held = sum(1 for m in read_bag(root / "damaged", [REPLAY])) - 4
    assert 30 <= load_checkpoint(checkpoint).extra["step_count"] == held < 120


def test_bag_without_the_replay_topic_is_refused_by_name(offline):
    """Item 4: the empty topic filter used to read every topic, and /robot2's replay was trained on."""
    root, out = offline
    log, code = out["robot2"]
    assert code == 1 and "holds no usable /agrl/replay" in log and "/robot2/agrl/replay" in log, log[-3000:]
    assert "namespace" in log and not _checkpoints(root / "out_robot2")


def test_no_update_means_no_checkpoint(offline):
    """Item 11: 5 transitions with learning_starts 8 used to write and announce a checkpoint."""
    root, out = offline
    log, code = out["few"]
    assert code == 1 and "made no update" in log, log[-3000:]
    assert not _checkpoints(root / "out_few")


def test_bag_of_another_scenario_is_refused(offline):
    """Item 11: scenario:=merging on a lane-change bag silently wrote a merging checkpoint."""
    root, out = offline
    log, code = out["merging"]
    assert code == 1 and "scenario 'lane-change' vs 'merging'" in log and "scenario:=lane-change" in log, log[-3000:]
    assert not _checkpoints(root / "out_merging")


# ---------------------------------------------------------------------------------------------------- demo
def _demo(*args, timeout=90):
    return subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", "demo", "--episodes", "1", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_demo_ends_with_the_dead_decision_nodes_error():
    """Item 10: the demo used to wait on a dead decision node, 1 s per step."""
    proc = _demo("--checkpoint", "/nonexistent.pt")
    assert proc.returncode == 1
    assert "decision_node exited with status 1" in proc.stderr and "/nonexistent.pt: no such checkpoint" in proc.stderr


def test_demo_fails_on_a_policy_that_does_not_fit():
    """Item 9: 42-feature observations all answered with lane keep used to print "success rate 1.00"."""
    proc = _demo("--scenario", "yielding", "--checkpoint", str(shipped_policy_path()))
    assert proc.returncode == 1 and "36 vs 42 features" in proc.stderr, proc.stderr[-2000:]
    assert "success rate" not in proc.stdout


def test_demo_success_path_reports_its_counts():
    proc = _demo("--env", "duration=4", "--json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.splitlines()[-1])
    assert summary["fallbacks"] == 0 and summary["dropped_observations"] == 0 and summary["steps"] > 0
    assert "0 lane-keep fallbacks" in proc.stdout


def test_demo_ctrl_c_is_one_line():
    """Item 10: Ctrl-C used to print an ExternalShutdownException traceback."""
    with subprocess.Popen(
        [sys.executable, "-m", "agrl_ros.cli", "demo", "--episodes", "1", "--env", "duration=60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as proc:
        assert "episodes over ROS 2" in proc.stderr.readline()  # both nodes started
        time.sleep(3.0)  # the loop is running
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err, err[-3000:]


# ---------------------------------------------------------------------------------------------------- recorder
def _record_after_the_bridge(tmp_path):
    """A recorder started after the bridge (which waits for it) and the decision node: (steps, bag topics)."""
    ns = "/t_hard_rec"
    with AgrlClient(ns, name="t_hard_rec_client") as client, NodeProcesses() as procs:
        client.collect("observation")
        procs.start("decision_node", namespace=ns)
        maneuver = TOPICS["maneuver"].name(ns)  # the recorder matches the publishers in the graph when it starts
        assert client.spin_until(lambda: client.node.count_publishers(maneuver) > 0, 60.0), procs.log("decision_node")
        bridge = procs.start(
            "sim_bridge_node",
            {"episodes": 1, "wait_for_recorder": True, "env": json.dumps(FAST)},
            namespace=ns,
        )
        assert client.wait_for_publishers(["observation"], 60.0), procs.log("sim_bridge_node")[-2000:]
        client.spin_until(lambda: False, 1.0)  # without the wait the bridge would be stepping by now
        recorder = procs.start("recorder_node", {"output": str(tmp_path / "bag"), "until_done": True}, namespace=ns)
        ends = client.wait_done(120.0, alive=lambda: bridge.poll() is None)
        assert recorder.wait(30) == 0, procs.log("recorder_node")[-2000:]
    steps = sum(e["steps"] for e in ends)
    assert steps > 0 and len(ends) == 1
    return ns, steps, [m.topic for m in read_bag(tmp_path / "bag")]


def test_bridge_waits_for_a_recorder_started_after_it(tmp_path):
    """Item 6: a recorder started next to the nodes missed the start of the run."""
    ns, steps, topics = _record_after_the_bridge(tmp_path)
    for key in ("observation", "step", "replay"):
        assert topics.count(TOPICS[key].name(ns)) == steps, (key, topics.count(TOPICS[key].name(ns)), steps)
    assert topics.count(TOPICS["episode"].name(ns)) == 3  # start, end, done


def test_recorder_also_records_every_maneuver(tmp_path):
    """The recorder used to start recording before the decision node's publishers had matched it (1 run in 4:
    no maneuver in the bag); it now waits for the node's latched policy, which proves the match."""
    ns, steps, topics = _record_after_the_bridge(tmp_path)
    assert topics.count(TOPICS["maneuver"].name(ns)) == steps


def test_online_trainer_rejects_another_task_and_announces_no_untrained_policy(tmp_path):
    """Item 11, online: the bridge's spec is checked too (a merging bridge cannot feed a lane-change trainer),
    and no checkpoint is written before the first update."""
    ns = "/t_hard_train"
    with AgrlClient(ns, name="t_hard_train_client") as client, NodeProcesses() as procs:
        trainer = procs.start(
            "trainer_node", {"checkpoint_dir": str(tmp_path), "settings": json.dumps(SMALL)}, namespace=ns
        )
        publisher(client.node, "spec").publish(encode_json(_spec("merging")))
        replay = publisher(client.node, "replay")
        assert client.spin_until(lambda: replay.get_subscription_count() > 0, 60.0), procs.log("trainer_node")
        assert client.spin_until(lambda: "they are rejected" in procs.log("trainer_node"), 10.0)
        for step in range(3):
            replay.publish(ROWS.encode_transition(StepKey(0, step, step, 0), ZEROS, 1, 0.1, ZEROS, False, False))
        assert client.spin_until(lambda: "rejected transition 3" in procs.log("trainer_node"), 10.0)
        unreadable = json.dumps(_spec("lane-change"))[:-1] + ', "lanes_count": 0}'
        publisher(client.node, "spec").publish(String(data=unreadable))  # rejected as well: its task is unknown
        assert client.spin_until(lambda: "unreadable spec" in procs.log("trainer_node"), 10.0)
        replay.publish(ROWS.encode_transition(StepKey(0, 3, 3, 0), ZEROS, 1, 0.1, ZEROS, False, False))
        assert client.spin_until(lambda: "rejected transition 4" in procs.log("trainer_node"), 10.0)
        publisher(client.node, "spec").publish(encode_json(_spec("lane-change")))  # now it fits
        client.spin_until(lambda: False, 0.5)
        for step in range(4, 7):  # accepted, but fewer than learning_starts (8): no update
            replay.publish(ROWS.encode_transition(StepKey(0, step, step, 0), ZEROS, 1, 0.1, ZEROS, False, False))
        client.spin_until(lambda: False, 0.5)
        assert procs.stop("trainer_node") == 0 and trainer.returncode == 0
    log = procs.log("trainer_node")
    assert "scenario 'merging' vs 'lane-change', 5 vs 3 actions" in log and "rejected transition 5" not in log
    assert "3 transitions made no update: no final checkpoint" in log  # an untrained policy is not announced
    assert not _checkpoints(tmp_path)


def test_bad_node_parameters_are_one_line_and_exit_2():
    """Issue 12 item 12 (node side): these were 16-line tracebacks."""
    cases = {
        ("decision_node", "metric:=foo"): "metric='foo': choose from euclidean",
        ("decision_node", "epsilon_start:=2.0"): "epsilon_start out of range",
        ("decision_node", "seed:=abc"): "'seed' to 'abc'",
        ("sim_bridge_node", "episodes:=-1"): "episodes out of range",
        ("sim_bridge_node", "scenario:=highway"): "scenario='highway': choose from lane-change",
        ("trainer_node", "actors:=['car 1']"): "parameter actors: 'car 1' is not a namespace",
    }
    procs = {
        case: subprocess.Popen(
            [sys.executable, "-m", f"agrl_ros.nodes.{case[0]}", "--ros-args", "-p", case[1]],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for case in cases
    }
    for case, expected in cases.items():
        out = procs[case].communicate(timeout=60)[0]
        assert procs[case].returncode == 2 and expected in out, (case, out)
        assert len(out.strip().splitlines()) == 1 and out.startswith("[ERROR]"), (case, out)
