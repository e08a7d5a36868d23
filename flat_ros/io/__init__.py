"""Point cloud input/output: PointCloud2 messages <-> numpy, and point cloud files <-> numpy (no rclpy needed)."""
from flat_ros.io.files import load_cloud, save_cloud
from flat_ros.io.pointcloud2 import (TIME_FIELD_NAMES, create_cloud, create_xyz_cloud, point_dtype, read_point_times,
                                     read_points, read_xyz)

__all__ = ["TIME_FIELD_NAMES", "create_cloud", "create_xyz_cloud", "load_cloud", "point_dtype", "read_point_times",
           "read_points", "read_xyz", "save_cloud"]
