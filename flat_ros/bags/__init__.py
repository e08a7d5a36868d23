"""rosbag2 bags without ROS: reading (sqlite3 and mcap), writing, ground-truth trajectories and pair policies."""
