"""A simulator of your own beside agrl's decision node: std_msgs only (docs/own_simulator.md explains each line).

ros2 run agrl_ros decision_node --ros-args -r __ns:=/agrl      # shell 1 (or: python -m agrl_ros.nodes.decision_node)
python own_simulator.py --ros-args -r __ns:=/agrl              # shell 2
"""

import sys

import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, MultiArrayLayout

PERIOD_S = 1.0  # one decision per simulated second
ACTIONS = ("lane_left", "lane_keep", "lane_right")  # lane change; yielding and merging add accelerate, decelerate


def features(t: float) -> list[float]:
    """36 values in [-1, 1]: 6 slots (ego, leader, left_leader, left_follower, right_leader, right_follower) x
    (presence, x, y, vx, vy, ax). Replace with your simulator's state, scaled as in docs/own_simulator.md."""
    ego = [1.0, 6.0 / 24, 6.0 / 24, 25.0 / 40, 0.0, 0.0]  # middle of 3 lanes at 25 m/s
    leader = [1.0, (40.0 - 3.0 * t) / 100, 0.0, -3.0 / 20, 0.0, 0.0]  # 40 m ahead, 3 m/s slower
    return ego + leader + [0.0] * 24  # nobody else around


rclpy.init(args=sys.argv)
node = Node("own_simulator")
pub = node.create_publisher(Float64MultiArray, "observation", 10)  # reliable, volatile, depth 10
answers = []
sub = node.create_subscription(Int64MultiArray, "maneuver", answers.append, 10)
while pub.get_subscription_count() == 0 or sub.get_publisher_count() == 0:  # discovery first: nothing is lost
    rclpy.spin_once(node, timeout_sec=0.1)
for step in range(5):
    t = step * PERIOD_S
    header = [0, step, int(t), int((t % 1) * 1e9)]  # episode, step, stamp sec, stamp nanosec
    layout = MultiArrayLayout(dim=[MultiArrayDimension(label="feature", size=36, stride=36)], data_offset=4)
    pub.publish(Float64MultiArray(layout=layout, data=[float(v) for v in header + features(t)]))
    while not any(list(m.data[:4]) == header for m in answers):  # the answer carries the same header
        rclpy.spin_once(node, timeout_sec=PERIOD_S)
    action = next(m for m in answers if list(m.data[:4]) == header).data[4]
    print(f"step {step}: {ACTIONS[action]}")  # apply it in your simulator, advance PERIOD_S, repeat
node.destroy_node()
rclpy.shutdown()
