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


def test_the_old_parameter_names_warn_and_work_and_both_at_once_are_refused():
    """sim_bridge_node's env and trainer_node's settings (the CLI's --env and --set) replaced scenario_config and
    agent_overrides: the old names still work with one warning naming the new one; both at once is one line."""
    import json

    typo = json.dumps({"durationn": 3})
    with NodeProcesses() as procs:
        procs.start("trainer_node", {"agent_overrides": json.dumps({"buffer_sizee": 5})}, label="old_settings")
        procs.start("sim_bridge_node", {"scenario_config": typo}, label="old_env")
        procs.start("sim_bridge_node", {"env": typo}, label="new_env")
        procs.start("sim_bridge_node", {"env": "{}", "scenario_config": "{}"}, label="both")
        # a nested key's typo: highway-env takes it, but the spec every reader checks would not be readable
        procs.start("sim_bridge_node", {"env": json.dumps({"observation": {"x_rang": 50}})}, label="range_typo")
        labels = ("old_settings", "old_env", "new_env", "both", "range_typo")
        codes = {label: procs.wait(label, 120.0) for label in labels}
        logs = {label: procs.log(label) for label in codes}
    assert codes == dict.fromkeys(codes, 2), (codes, logs)
    # the old names' values were used: their typos are what the nodes refused
    assert "parameter agent_overrides is deprecated: use settings" in logs["old_settings"]
    assert "buffer_sizee" in logs["old_settings"]
    assert "parameter scenario_config is deprecated: use env" in logs["old_env"]
    assert "durationn are not lane-change config keys" in logs["old_env"]
    assert "deprecated" not in logs["new_env"] and "parameter env: durationn" in logs["new_env"]
    assert "parameter env: spec observation has unknown ranges ['x_rang']" in logs["range_typo"], logs["range_typo"]
    both = [line for line in logs["both"].splitlines() if "ERROR" in line]
    assert both == [
        "[ERROR] sim_bridge_node: parameters scenario_config and env are both given: scenario_config is the old name "
        "of env; give only env"
    ], logs["both"]
    assert "unknown parameter" not in "".join(logs.values())
