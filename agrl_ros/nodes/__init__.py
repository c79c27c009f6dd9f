"""ROS 2 nodes: thin rclpy adapters over the learning core. Only this package imports rclpy."""
