"""Stopping a node by a signal ends it with status 0, never by a signal of its own (issue 23, defect 3)."""

from __future__ import annotations

import random
import signal
import time

from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import publisher
from agrl_ros.nodes.processes import NodeProcesses

NODES = 2  # at once: two teardowns racing their signal threads
BURST = 300


def _fuzzed(rng: random.Random, step: int) -> Float64MultiArray:
    """An observation-shaped message with a random mix of bad layout, header and values."""
    n = rng.choice([36, 36, 36, 0, 5, 37])
    msg = Float64MultiArray()
    msg.layout = MultiArrayLayout(
        dim=[MultiArrayDimension(label=rng.choice(["feature", "x"]), size=n, stride=rng.choice([n, n, 0]))],
        data_offset=rng.choice([4, 4, 4, 0, 3]),
    )
    head = [rng.choice([0, 1, 2.5, -1, 1e19, 2**53]), step, rng.choice([0, 1e300]), 0]
    body = [rng.choice([0.0, 0.5, -1.0, float("nan"), float("inf"), 1.0000000000000002, 3.0]) for _ in range(n)]
    msg.data = [float(v) for v in head + body]
    return msg


def test_sigint_after_a_fuzzed_burst_exits_0():
    """rclpy's signal thread used to trigger a Ctrl-C guard condition that teardown had already freed: exit -11
    in 3 of 11 runs; a second SIGINT during teardown raised KeyboardInterrupt there. Each node gets a burst of
    fuzzed observations and SIGINT twice while it works through them."""
    rng = random.Random(23)
    namespaces = [f"/t_sig{i}" for i in range(NODES)]
    with AgrlClient("/", name="t_sig_client") as client, NodeProcesses() as procs:
        nodes = {ns: procs.start("decision_node", namespace=ns, label=ns.strip("/")) for ns in namespaces}
        pubs = [publisher(client.node, "observation", under=ns) for ns in namespaces]
        for pub, ns in zip(pubs, namespaces, strict=True):
            assert client.spin_until(lambda p=pub: p.get_subscription_count() > 0, 120.0), procs.log(ns.strip("/"))
        for step in range(BURST):
            for pub in pubs:
                pub.publish(_fuzzed(rng, step))
        for proc in nodes.values():
            proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
        for proc in nodes.values():  # a second Ctrl-C lands in the teardown the first one started
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        codes = {ns: proc.wait(30) for ns, proc in nodes.items()}
    failed = {ns: (code, procs.log(ns.strip("/"))[-1500:]) for ns, code in codes.items() if code}
    assert not failed, failed
