"""Namespaces and simulation time (issue 13 §1): two closed loops side by side, in real processes, never
hear each other; each bridge's clock runs on across episodes; the one private rclpy API still works."""

from __future__ import annotations

import json

import pytest
from std_msgs.msg import Float64MultiArray

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import LockstepWait, publisher, subscription
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import TOPICS, StepKey, decode_header, decode_json

FAST = {"road_engine": "fast", "duration": 5, "vehicles_count": 15}
CARS = {"/t_ns/car1": 3, "/t_ns/car2": 5}  # seeds: different traffic, so crossed answers could not match


@pytest.fixture(scope="module")
def two_loops():
    clients = {ns: AgrlClient(ns, name="t_ns_client") for ns in CARS}
    try:
        with NodeProcesses() as procs:
            seen = {ns: {k: c.collect(k) for k in ("clock", "observation", "status")} for ns, c in clients.items()}
            for ns in CARS:
                procs.start("decision_node", label=f"decision{ns[-1]}", namespace=ns)
            for ns, client in clients.items():
                assert client.wait_for_publishers(["status"], 60.0), procs.log(f"decision{ns[-1]}")[-2000:]
            bridges = {
                ns: procs.start(
                    "sim_bridge_node",
                    {
                        "episodes": 2,
                        "seed": seed,
                        "env": json.dumps(FAST),
                        "wait_for_subscribers": ["episode", "clock", "observation:2"],
                    },
                    label=f"bridge{ns[-1]}",
                    namespace=ns,
                )
                for ns, seed in CARS.items()
            }
            ends = {}
            for ns, client in clients.items():
                ends[ns] = client.wait_done(120.0, alive=lambda b=bridges[ns]: b.poll() is None)
            for client in clients.values():
                client.spin_until(lambda: False, 0.5)  # the last status and clock messages
            yield {"procs": procs, "ends": ends, "seen": seen}
    finally:
        for client in reversed(list(clients.values())):
            client.close()


def test_two_namespaced_loops_do_not_cross(two_loops):
    for ns, ends in two_loops["ends"].items():
        assert len(ends) == 2, (ns, two_loops["procs"].log(f"bridge{ns[-1]}")[-2000:])
        steps = sum(e["steps"] for e in ends)
        # every step answered by its own decision node, nothing stale or foreign arrived
        assert all(e["decision_timeouts"] == 0 and e["rejected_maneuvers"] == 0 for e in ends), ends
        status = decode_json(two_loops["seen"][ns]["status"][-1])
        # a decision node hearing both bridges would have answered the other's observations too
        assert status["observations"] == status["decisions"] == steps, (ns, status, steps)
        assert len(two_loops["seen"][ns]["observation"]) == steps


def test_each_bridge_clock_runs_on_across_episodes(two_loops):
    for ns, seen in two_loops["seen"].items():
        times = [m.clock.sec + 1e-9 * m.clock.nanosec for m in seen["clock"]]
        assert len(times) >= 4 and all(b >= a for a, b in zip(times, times[1:], strict=False)), (ns, times)
        stamps = [decode_header(m) for m in seen["observation"]]
        first_of_second = next(k for k in stamps if k.episode == 1)
        last_of_first = [k for k in stamps if k.episode == 0][-1]
        # one decision period (1 s) after the first episode's last observation and its final step
        assert first_of_second.sec >= last_of_first.sec + 2, (last_of_first, first_of_second)
        assert TOPICS["clock"].name(ns) == f"{ns}/clock"


def test_lockstep_wait_still_works_on_this_rclpy():
    """`one_subscription_wait_set` is rclpy's private WaitSet: if rclpy changes it, this fails."""
    with AgrlClient("/t_ns/wait", name="t_ns_wait") as client:
        got = []
        sub = subscription(client.node, "observation", got.append)
        pub = publisher(client.node, "observation")
        assert client.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
        wait = LockstepWait(client.node, sub)
        try:
            assert not wait.spin_once(0.01)  # nothing sent: times out, takes nothing
            msg = Float64MultiArray()
            msg.layout.data_offset = 4
            msg.data = [0.0, 7.0, 0.0, 0.0]
            pub.publish(msg)
            assert wait.spin_once(5.0) and len(got) == 1 and decode_header(got[0]) == StepKey(0, 7, 0, 0)
        finally:
            wait.destroy()
