"""flat_ros: FLAT point cloud registration for ROS 2 (the core imports without rclpy)."""
