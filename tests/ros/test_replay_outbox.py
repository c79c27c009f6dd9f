"""The bridge's replay Outbox (issue 23, the soak's stall): a replay reader that takes nothing (a SIGKILLed one
stays matched until its lease runs out; a SIGSTOPped one here, so that it can go on afterwards) pins the keep-all
writer's history, and then every publish blocks; the caller of ``Outbox.put`` must not wait for it, and nothing
may be lost. The reader is a real recorder_node process; its bag must hold every message, in order."""

from __future__ import annotations

import signal
import time

import pytest
from std_msgs.msg import Float64MultiArray

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import Outbox, publisher
from agrl_ros.nodes.processes import NodeProcesses
from agrl_ros.recording import read_bag

NS = "/t_outbox"
N = 6000  # more than the writer's history holds (5000) for a reader that acknowledges nothing


def test_a_reader_that_takes_nothing_never_holds_up_the_caller_and_loses_nothing(tmp_path):
    bag = tmp_path / "bag"
    with AgrlClient(NS, name="t_outbox_client") as client, NodeProcesses(tmp_path / "logs") as procs:
        recorder = procs.start("recorder_node", {"output": str(bag), "topics": ["replay"]}, namespace=NS)
        pub = publisher(client.node, "replay")
        assert client.spin_until(lambda: pub.get_subscription_count() > 0, 60.0), procs.log("recorder_node")
        assert client.spin_until(lambda: "recording" in procs.log("recorder_node"), 30.0)
        client.spin_until(lambda: False, 0.5)  # both sides matched
        outbox = Outbox(client.node, pub, capacity=100_000, why="test")
        recorder.send_signal(signal.SIGSTOP)
        try:
            waited = [outbox.put(Float64MultiArray(data=[float(i), 1.0, 2.0])) for i in range(N)]
            # the writer really is held up: the thread published what the history holds, and no more ...
            left: list[int] = []

            def settled() -> bool:  # nothing published for ~1 s
                left.append(outbox.pending())
                return len(left) > 20 and left[-1] == left[-21]

            client.spin_until(settled, 30.0)
            assert outbox.pending() >= N - 5000, outbox.pending()
            # ... and a publish on it now fails: the bridge's loop retried it (publish_waiting) until the reader
            # took something or went (a killed one: at its lease's end)
            with pytest.raises(Exception, match="cannot publish data"):
                pub.publish(Float64MultiArray(data=[-1.0]))
            # the caller never waited for it: thousands of puts cost what a few publishes do
            assert sum(waited) < 2.0, sum(waited)
        finally:
            recorder.send_signal(signal.SIGCONT)
        assert outbox.flush(120.0), outbox.take_most_queued()
        assert outbox.close() == 0

        def recorded() -> list[float]:  # the bag is flushed message by message: readable while it grows
            return [m.decode().data[0] for m in read_bag(bag) if m.topic == f"{NS}/replay"]

        deadline = time.monotonic() + 120.0
        while len(recorded()) < N and time.monotonic() < deadline:
            client.spin_until(lambda: False, 1.0)
        procs.stop("recorder_node")
    assert recorded() == [float(i) for i in range(N)]
