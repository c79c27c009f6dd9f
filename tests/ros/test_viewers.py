"""The viewer streams: the renderer against a per-cell loop, its fixed scale, the scene's geometry on real
observations, the hand-written CDR against rclpy's, and over real processes the decision node's image and
markers (sizes, frame, colours), `publish_viewers:=false`, a recording of them and `agrl render` of it."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from agrl_ros import viewers
from agrl_ros.nodes.client import AgrlClient
from agrl_ros.nodes.processes import NodeProcesses
from agrl_ros.nodes.viewer_cdr import image_cdr, marker_array_cdr
from agrl_ros.nodes.viewer_msgs import frame_id, image_message, marker_array
from agrl_ros.recording import read_bag
from agrl_ros.viewers import relevance_image, scene
from msg_spec import (
    DEFAULT_NAMESPACE,
    TOPICS,
    ManeuverCodec,
    ObservationCodec,
    StepKey,
    decode_supervisor,
    message_class,
    per_action_codec,
    qos_profile,
)
from msg_spec import relevance_codec as make_relevance_codec

ACTIONS = ("lane_left", "lane_keep", "lane_right")


def _slow_colour(r: float) -> tuple[int, int, int]:
    """The documented scale, one scalar at a time."""
    v = math.copysign(math.log1p(abs(r) / 0.01) / math.log1p(10.0 / 0.01), r) if r else 0.0
    v = max(-1.0, min(1.0, v))
    end = (178, 24, 43) if v >= 0 else (33, 102, 172)
    return tuple(int(np.rint(255 + abs(v) * (e - 255))) for e in end)


def _slow_image(relevance: np.ndarray, chosen: int, cell: int = 12) -> np.ndarray:
    """Pixel by pixel from the layout's description: a 4-px strip (black on the chosen row), cells of
    cell × cell, a 2-px grey gap after every 6 features."""
    n_actions, n_features = relevance.shape
    slots = n_features // 6
    image = np.full((n_actions * cell, 4 + n_features * cell + (slots - 1) * 2, 3), 128, dtype=np.uint8)
    for a in range(n_actions):
        image[a * cell : (a + 1) * cell, :4] = 0 if a == chosen else 255
        for f in range(n_features):
            left = 4 + f * cell + (f // 6) * 2
            for y in range(a * cell, (a + 1) * cell):
                for x in range(left, left + cell):
                    image[y, x] = _slow_colour(float(relevance[a, f]))
    return image


def _cell(image: np.ndarray, a: int, f: int) -> np.ndarray:
    return image[a * 12 + 6, 4 + f * 12 + (f // 6) * 2 + 6]


@pytest.mark.parametrize(("n_actions", "n_features"), [(3, 36), (5, 42)])
def test_image_matches_a_per_cell_loop(n_actions, n_features):
    rng = np.random.default_rng(n_features)
    relevance = rng.standard_normal((n_actions, n_features)) * 10.0 ** rng.uniform(-3, 1.5, (n_actions, n_features))
    relevance[0, :3] = (0.0, 1e4, -1e4)
    image = relevance_image(relevance, chosen=n_actions - 1)
    width = 4 + n_features * 12 + (n_features // 6 - 1) * 2
    assert image.dtype == np.uint8 and image.shape == (n_actions * 12, width, 3)
    np.testing.assert_array_equal(image, _slow_image(relevance, n_actions - 1))


def test_the_scale_is_fixed_between_frames():
    quiet = np.full((3, 36), 0.05)
    loud = np.random.default_rng(0).standard_normal((3, 36)) * 40.0
    loud[1, 7] = 0.05
    # the same relevance gets the same colour whatever else the frame holds: no per-frame normalisation
    np.testing.assert_array_equal(_cell(relevance_image(quiet), 1, 7), _cell(relevance_image(loud), 1, 7))
    assert tuple(_cell(relevance_image(quiet), 1, 7)) == _slow_colour(0.05)
    np.testing.assert_array_equal(viewers.relevance_colour(0.0), (255, 255, 255))
    np.testing.assert_array_equal(viewers.relevance_colour([10.0, 1e6]), [viewers.POSITIVE_RGB] * 2)
    np.testing.assert_array_equal(viewers.relevance_colour([-10.0, -1e6]), [viewers.NEGATIVE_RGB] * 2)
    r = np.geomspace(1e-4, 10.0, 50)
    v = viewers.scale(r)
    assert (np.diff(v) > 0).all() and np.allclose(viewers.scale(-r), -v)
    np.testing.assert_allclose(viewers.scale([0.01, 0.1, 1.0]), [0.100, 0.347, 0.668], atol=5e-4)  # docs/ros.md


def _real_observations(n: int) -> list[np.ndarray]:
    import sim_bridge

    env = sim_bridge.make("lane-change", road_engine="fast", duration=n)
    obs, _ = env.reset(seed=3)
    out = [obs]
    for _ in range(n - 1):
        obs, *_ = env.step(0)  # lane_left: the ego crosses lanes, so slots on both sides fill
        out.append(obs)
    env.close()
    return out


def test_scene_geometry_on_real_observations():
    from msg_spec import observation as spec
    from sim_bridge.config import OBSERVATION
    from sim_bridge.observation import decode

    assert spec.OBSERVATION == OBSERVATION  # msg_spec holds the simulator's ranges without importing highway-env
    rng = np.random.default_rng(1)
    seen = set()
    for obs in _real_observations(12):
        np.testing.assert_allclose(spec.decode(obs), decode(obs, OBSERVATION))
        rows = decode(obs, OBSERVATION)
        relevance = rng.standard_normal((3, 36))
        boxes, labels = scene(obs, relevance, np.array([0.1, -0.2, 0.3]), 2, ACTIONS)
        by_name = {b.name: b for b in boxes}
        present = {viewers.SLOTS[i] for i in range(6) if rows[i, 0] == 1.0}
        assert set(by_name) == present | {"left_edge", "right_edge"}
        assert by_name["ego"].x == by_name["ego"].y == 0.0
        for name in present - {"ego"}:
            box, row = by_name[name], rows[viewers.SLOTS.index(name)]
            assert (box.x, box.y) == (pytest.approx(row[1]), pytest.approx(-row[2]))  # y to the left (REP 103)
            assert (box.y > 1.0) if name.startswith("left") else (box.y < -1.0) if name.startswith("right") else True
            assert (box.x > 0) if name.endswith("leader") else (box.x <= 0)
            seen.add(name)
        assert by_name["left_edge"].y == pytest.approx(rows[0, 1])
        assert by_name["right_edge"].y == pytest.approx(-rows[0, 2])
        texts = ["lane_left  Q +0.100", "lane_keep  Q -0.200", "> lane_right  Q +0.300", "lane_right"]
        assert [lb.text for lb in labels] == [*texts, "relevance: lrp"]
        _, labels = scene(obs, relevance, np.array([0.1, -0.2, 0.3]), 2, ACTIONS, rule="lrp-ref")
        assert labels[-1].text == "relevance: lrp-ref"  # the viewer says which rule the colours follow
        _, labels = scene(obs, relevance, np.array([0.1, -0.2, 0.3]), 2, ACTIONS, veto=("target_rear_gap", 1))
        assert labels[-2].text == "lane_right  vetoed: target_rear_gap, sent lane_keep"  # enforce replaced it
        wide = {**OBSERVATION, "x_range": 200.0}  # the bridge's spec may scale x by 200 m: boxes twice as far
        boxes_wide = {b.name: b for b in scene(obs, relevance, np.array([0.1, -0.2, 0.3]), 2, ACTIONS, ranges=wide)[0]}
        for name in present - {"ego"}:
            assert boxes_wide[name].x == pytest.approx(2 * by_name[name].x)
    assert {"leader", "left_leader", "left_follower"} <= seen


def test_cdr_bytes_are_what_rclpy_writes():
    rng = np.random.default_rng(2)
    for obs, frame in zip(_real_observations(4), ("agrl/ego", "ego", "car12/ego", "a/b/ego"), strict=True):
        relevance = rng.standard_normal((3, 36)) * 3
        q = rng.standard_normal(3)
        stamp = (int(rng.integers(0, 10_000)), int(rng.integers(0, 10**9)))
        header = Header(frame_id=frame)
        header.stamp.sec, header.stamp.nanosec = stamp
        boxes, labels = scene(obs, relevance, q, 1, ACTIONS, explored=True)
        reference = serialize_message(marker_array(boxes, labels, header))
        ours = marker_array_cdr(boxes, labels, stamp, frame)
        assert len(ours) == len(reference)  # the padding bytes rclpy leaves uninitialised: compare decoded
        assert deserialize_message(ours, MarkerArray) == deserialize_message(reference, MarkerArray)
        pixels = relevance_image(relevance, 1)
        reference = serialize_message(image_message(pixels, header))
        assert deserialize_message(image_cdr(pixels, stamp, frame), Image) == deserialize_message(reference, Image)


def test_frame_ids():
    assert [frame_id(ns) for ns in ("/", "", "/agrl", "/car1/", "/fleet/car1")] == [
        "ego",
        "ego",
        "agrl/ego",
        "car1/ego",
        "fleet/car1/ego",
    ]


def test_unwatched_streams_are_not_rendered():
    from agrl_ros.exploration import Decision
    from agrl_ros.nodes.viewer_msgs import ViewerPublisher

    rng = np.random.default_rng(3)
    decision = Decision(2, False, 0.0, rng.standard_normal(3), rng.standard_normal((3, 36)), None, None)
    state = np.zeros(36)
    state[0] = 1.0
    with AgrlClient("/t_lazy", name="t_lazy") as client:
        viewer = ViewerPublisher(client.node)
        assert viewer.frame == "t_lazy/ego"
        assert not viewer.publish(StepKey(0, 1, 1, 0), state, decision, ACTIONS)  # nobody watches: nothing built
        images = client.collect("image")
        assert client.spin_until(lambda: viewer.pub_image.get_subscription_count() == 1, 10.0)
        assert client.spin_until(lambda: viewer.publish(StepKey(0, 2, 2, 0), state, decision, ACTIONS) and images, 10.0)
        np.testing.assert_array_equal(
            np.frombuffer(bytes(images[0].data), np.uint8).reshape(36, 446, 3), relevance_image(decision.relevance, 2)
        )


def test_shipped_layouts_name_the_topics_and_frame():
    import yaml

    root = Path(__file__).resolve().parents[2]
    layout = json.loads((root / "config" / "agrl_foxglove.json").read_text())
    panels = layout["configById"]
    assert panels["Image!agrl_attribution"]["imageMode"]["imageTopic"] == TOPICS["image"].name()
    assert list(panels["3D!agrl_scene"]["topics"]) == [TOPICS["markers"].name()]
    assert panels["3D!agrl_scene"]["followTf"] == frame_id(DEFAULT_NAMESPACE)
    plotted = [p["value"] for key in ("Plot!agrl_q", "Plot!agrl_sensitivity") for p in panels[key]["paths"]]
    assert plotted == [f"{TOPICS[k].name()}.data[{4 + a}]" for k in ("q_values", "sensitivity") for a in range(3)]
    rviz = yaml.safe_load((root / "config" / "agrl.rviz").read_text())["Visualization Manager"]
    assert rviz["Global Options"]["Fixed Frame"] == frame_id(DEFAULT_NAMESPACE)
    topics = {d["Class"]: d["Topic"] for d in rviz["Displays"] if "Topic" in d}
    assert topics["rviz_default_plugins/MarkerArray"]["Value"] == TOPICS["markers"].name()
    assert topics["rviz_default_plugins/Image"]["Value"] == TOPICS["image"].name()
    assert {t["Reliability Policy"] for t in topics.values()} == {"Best Effort"}
    assert "config/*.json" in (root / "setup.py").read_text()  # installed to share/agrl_ros/config


# ------------------------------------------------------------------------------------------------------------
# over real processes

NS, NS_OFF = "/t_view", "/t_view_off"
FAST = {"road_engine": "fast", "duration": 8, "vehicles_count": 20}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewers")
    with AgrlClient(NS, name="t_view_client") as client, NodeProcesses() as procs:
        topics = ("image", "markers", "relevance", "q_values", "maneuver", "observation", "supervisor")
        store = {k: client.collect(k) for k in topics}
        procs.start("decision_node", namespace=NS)
        procs.start("decision_node", {"publish_viewers": False}, label="decision_off", namespace=NS_OFF)
        assert client.wait_for_publishers(("image", "markers", "relevance", "maneuver"), 60.0), procs.log(
            "decision_node"
        )[-3000:]
        with open(root / "record.log", "wb") as log:
            cli = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "agrl_ros.cli",
                    "record",
                    str(root / "bag"),
                    "--namespace",
                    NS,
                    "--until-done",
                    "--topics",
                    "image",
                    "markers",
                    "relevance",
                    "maneuver",
                    "episode",
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=dict(os.environ),
            )
        procs.procs["agrl_record"] = cli
        bridge = procs.start(
            "sim_bridge_node",
            {
                "episodes": 1,
                "env": json.dumps(FAST),
                "seed": 3,
                "wait_for_recorder": True,
                "wait_for_subscribers": ["episode:2", "observation:2"],
            },
            namespace=NS,
        )
        ends = client.wait_done(120.0, alive=lambda: bridge.poll() is None)
        assert cli.wait(30) == 0, (root / "record.log").read_text()[-2000:]
        client.spin_until(lambda: False, 0.3)  # the last viewer messages
        assert ends and bridge.wait(10) == 0, procs.log("sim_bridge_node")[-3000:]
        yield {"root": root, "client": client, "procs": procs, "steps": ends[-1]["steps"], **store}


def _stamp(msg) -> tuple[int, int]:
    return (msg.header.stamp.sec, msg.header.stamp.nanosec)


def test_decision_node_publishes_image_and_markers(run):
    relevance = {(k.sec, k.nanosec): r for k, r in (make_relevance_codec(3, 36).decode(m) for m in run["relevance"])}
    q = {(k.sec, k.nanosec): v for k, v in (per_action_codec(3).decode(m) for m in run["q_values"])}
    chosen = {(k.sec, k.nanosec): a for k, a, _ in (ManeuverCodec(3).decode(m) for m in run["maneuver"])}
    observed = {(k.sec, k.nanosec): s for k, s in (ObservationCodec(36).decode(m) for m in run["observation"])}
    vetoes = {(k.sec, k.nanosec): v for k, v in (decode_supervisor(m, 3) for m in run["supervisor"])}
    assert len(relevance) == run["steps"] and len(chosen) == run["steps"]
    # best effort on loopback, a lightly loaded lock step: expect nearly every frame, require half
    assert run["steps"] // 2 <= len(run["image"]) <= run["steps"] and run["steps"] // 2 <= len(run["markers"])
    for msg in run["image"]:
        assert (msg.encoding, msg.height, msg.width, msg.step) == ("rgb8", 36, 446, 3 * 446)
        assert msg.header.frame_id == "t_view/ego" and len(msg.data) == 36 * 3 * 446
        stamp = _stamp(msg)
        pixels = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(36, 446, 3)
        np.testing.assert_array_equal(pixels, relevance_image(relevance[stamp], chosen[stamp]))
    colours = {"red": 0, "blue": 0}
    for msg in run["markers"]:
        markers = msg.markers
        assert markers[0].action == Marker.DELETEALL and all(m.header.frame_id == "t_view/ego" for m in markers)
        stamp = _stamp(markers[0])
        action, state = chosen[stamp], observed[stamp]
        cubes = {m.ns: m for m in markers if m.type == Marker.CUBE and not m.ns.endswith("_edge")}
        assert set(cubes) == {viewers.SLOTS[i] for i in range(6) if state[6 * i] == 1.0}
        per_slot = relevance[stamp][action].reshape(6, 6).sum(axis=1)
        for name, cube in cubes.items():
            total = per_slot[viewers.SLOTS.index(name)]
            if abs(total) > 0.01:  # colour follows the sign of the vehicle's summed relevance for the maneuver
                assert (cube.color.r > cube.color.b) == (total > 0), (name, total, cube.color)
                colours["red" if total > 0 else "blue"] += 1
        texts = {m.ns: m.text for m in markers if m.type == Marker.TEXT_VIEW_FACING}
        veto = vetoes.get(stamp)  # monitor (the node's default): the policy's maneuver is sent, the veto shown
        shown = ACTIONS[action] + (f"  vetoed: {veto['rule']}, sent {veto['sent_name']}" if veto else "")
        assert texts["maneuver"] == shown
        for a, name in enumerate(ACTIONS):
            assert texts[f"q/{name}"] == f"{'> ' if a == action else ''}{name}  Q {q[stamp][a]:+.3f}"
    assert colours["red"] and colours["blue"], colours  # both signs occur in a real episode


def test_publish_viewers_false_publishes_none(run):
    client, procs = run["client"], run["procs"]
    node = client.node
    maneuvers, images = [], []
    topic = TOPICS["observation"]
    pub = node.create_publisher(message_class(topic.msg_type), topic.name(NS_OFF), qos_profile(topic.qos))
    for key, store in (("maneuver", maneuvers), ("image", images), ("markers", images)):
        t = TOPICS[key]
        node.create_subscription(message_class(t.msg_type), t.name(NS_OFF), store.append, qos_profile(t.qos))

    def matched() -> bool:
        return node.count_publishers(TOPICS["maneuver"].name(NS_OFF)) == 1 and pub.get_subscription_count() == 1

    assert client.spin_until(matched, 30.0), procs.log("decision_off")[-2000:]
    state = np.zeros(36)
    state[::6] = 1.0
    for step in range(3):
        before = len(maneuvers)
        pub.publish(ObservationCodec(36).encode(StepKey(0, step, step, 0), state))
        assert client.spin_until(lambda b=before: len(maneuvers) > b, 10.0), procs.log("decision_off")[-2000:]
    client.spin_until(lambda: False, 0.3)
    assert images == []
    assert node.count_publishers(TOPICS["image"].name(NS_OFF)) == 0
    assert node.count_publishers(TOPICS["markers"].name(NS_OFF)) == 0
    assert node.count_publishers(TOPICS["image"].name(NS)) == 1  # the other node's, for contrast


def test_recorded_viewers_render_to_a_png(run, tmp_path):
    import matplotlib.image

    from agrl_ros.cli import main as agrl
    from agrl_ros.commands.render import read_frames

    bag = run["root"] / "bag"
    types = {m.topic: m.msgtype for m in read_bag(bag)}
    assert types[TOPICS["image"].name(NS)] == "sensor_msgs/msg/Image"
    assert types[TOPICS["markers"].name(NS)] == "visualization_msgs/msg/MarkerArray"
    recorded = {}
    for m in read_bag(bag, [TOPICS["relevance"].name(NS), TOPICS["maneuver"].name(NS)]):
        key, value = (
            make_relevance_codec(3, 36).decode(m.decode())
            if m.msgtype.endswith("Float64MultiArray")
            else ManeuverCodec(3).decode(m.decode())[:2]
        )
        recorded.setdefault((key.sec, key.nanosec), {})["relevance" if isinstance(value, np.ndarray) else "a"] = value
    frames = read_frames(bag, NS)
    assert len(frames) >= run["steps"] // 2
    for frame in frames:  # decoded back to the pixels that were published
        r = recorded[frame.stamp]
        np.testing.assert_array_equal(frame.pixels, relevance_image(r["relevance"], r["a"]))
    out = tmp_path / "figure.png"
    assert agrl(["render", str(bag), "--out", str(out), "--namespace", NS, "--frames", "3"]) == 0
    png = matplotlib.image.imread(out)
    assert png.shape[0] > 300 and png.shape[1] > 1000 and png[..., :3].std() > 0.05
    assert agrl(["render", str(bag), "--out", str(out), "--namespace", "/elsewhere"]) == 2  # nothing recorded there


def test_bench_viewers_json():
    """`agrl bench viewers`, shrunk: it ends with the JSON its docs/ros.md table is read from (figures are not
    asserted: speed is measured by the benchmark, not by timed tests)."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "agrl_ros.cli",
            "bench",
            "viewers",
            "--states",
            "60",
            "--passes",
            "1",
            "--gap-ms",
            "1",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["watched"] and result["states"] == 60
    for kind in ("paced", "back_to_back", "unwatched_paced"):
        assert result[kind]["on_p50_ms"] > 0 and result[kind]["off_p50_ms"] > 0
