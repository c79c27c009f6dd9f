"""AGRL: Attribution-Guided Reinforcement Learning (PAE-KAN, LRP-KAN, attribution-sensitivity exploration).

The learning core in this package is plain PyTorch/NumPy and never imports rclpy; the ROS nodes
live in ``agrl_ros.nodes`` and are thin adapters over it.
"""

__version__ = "0.1.0"
