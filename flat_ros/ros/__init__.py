"""The ROS 2 side of flat_ros: the registration node, its parameters and its message builders (needs rclpy)."""
