"""The registration node's public ROS interface as plain names: node name, topics and correspondence fields.

The node (``flat_ros.ros``, which needs rclpy) and the tools that talk to it from outside (bag-play, which imports
without ROS) both read these names here, so the two cannot drift apart.
"""
from __future__ import annotations

#: The node's default name.
NODE_NAME = "flat_registration_node"
#: The global diagnostics topic the node publishes its health on.
DIAGNOSTICS_TOPIC = "/diagnostics"
#: The node's private output topics (``~/<name>``).
POSE = "pose"
POSE_WITH_COVARIANCE = "pose_with_covariance"
TRANSFORM = "transform"
CORRESPONDENCES = "correspondences"
ALIGNED = "aligned"
MARKERS = "markers"
QUALITY = "quality"
ACCUMULATED_POSE = "accumulated_pose"
#: The node's private service (``~/reset``, std_srvs/Trigger) that settles waiting inputs and restarts stamps and
#: odometry.
RESET = "reset"
#: Fields of ~/correspondences: x, y, z is the target point (target frame, the header's, so RViz draws it),
#: source_x/y/z the matched source point in the source cloud's own frame, score the match score, inlier 0/1.
CORRESPONDENCE_FIELDS = ("x", "y", "z", "source_x", "source_y", "source_z", "score", "inlier")
