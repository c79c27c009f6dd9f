"""Node parameters from a user's side (issue 22): a typo is warned about by name with a suggestion, and the
observation's QoS can be overridden with ROS's standard qos_overrides parameters, so a best-effort
(sensor-data) publisher is answered."""

from __future__ import annotations

from rclpy.qos import qos_profile_sensor_data
from std_msgs.msg import Float64MultiArray

from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.common import subscription
from agrl_ros.nodes.processes import NodeProcesses
from msg_spec import ObservationCodec, StepKey, decode_header


def test_a_typo_is_warned_and_a_sensor_data_publisher_is_answered():
    overridden = "qos_overrides./t_qos/observation.subscription.reliability"
    with AgrlClient("/", name="t_qos_client") as client, NodeProcesses() as procs:
        procs.start("decision_node", {"metirc": "cosine", overridden: "best_effort"}, namespace="/t_qos", label="a")
        procs.start("decision_node", namespace="/t_qos_plain", label="b")
        pubs = {
            ns: client.node.create_publisher(Float64MultiArray, f"{ns}/observation", qos_profile_sensor_data)
            for ns in ("/t_qos", "/t_qos_plain")
        }
        got = []
        subscription(client.node, "maneuver", lambda m: got.append(decode_header(m)), under="/t_qos")
        answered = client.spin_until(lambda: pubs["/t_qos"].get_subscription_count() > 0, 60.0)
        assert answered, procs.log("a")[-2000:]
        assert client.spin_until(lambda: "ready" in procs.log("b"), 60.0)
        client.spin_until(lambda: False, 1.0)
        assert pubs["/t_qos_plain"].get_subscription_count() == 0  # reliable subscription, best-effort writer
        key = StepKey(0, 0, 0, 0)
        for _ in range(20):  # best effort: a sample may be lost, so ask until one is answered
            pubs["/t_qos"].publish(ObservationCodec(36).encode(key, [0.0] * 36, fresh=True))
            if client.spin_until(lambda: key in got, 0.5):
                break
        assert key in got, procs.log("a")[-2000:]
        log = procs.log("a")
    assert "unknown parameter 'metirc' is ignored; did you mean metric?" in log
    assert "unknown parameter" not in procs.log("b")
