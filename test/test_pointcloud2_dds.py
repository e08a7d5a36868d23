"""A real rclpy round trip: publish clouds over Fast DDS in-process, receive them, decode, compare.

Each test runs on its own DDS domain (the ``ros_context`` fixture) with discovery limited to localhost.
"""
from __future__ import annotations

import array
import time

import numpy as np
import pytest

from flat_ros.io.pointcloud2 import create_cloud, read_point_times, read_points, read_xyz

pytestmark = pytest.mark.ros
RECEIVE_TIMEOUT_S = 20.0


def exchange(context, msg):
    """Publish ``msg`` from one node until a second node, on the same context, has received it; return that copy."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    talker = rclpy.create_node("cloud_talker", context=context)
    listener = rclpy.create_node("cloud_listener", context=context)
    received = []
    listener.create_subscription(PointCloud2, "cloud", received.append, qos)
    publisher = talker.create_publisher(PointCloud2, "cloud", qos)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)
    try:
        deadline = time.monotonic() + RECEIVE_TIMEOUT_S
        while not received and time.monotonic() < deadline:
            if publisher.get_subscription_count():
                publisher.publish(msg)
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        talker.destroy_node()
        listener.destroy_node()
    assert received, f"no cloud arrived over DDS within {RECEIVE_TIMEOUT_S} s"
    return received[0]


def test_written_cloud_with_extra_fields_arrives_intact(ros_context):
    rng = np.random.default_rng(3)
    n = 20_000
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    xyz[rng.choice(n, 500, replace=False), rng.integers(0, 3, 500)] = np.nan
    columns = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
               "intensity": rng.random(n, dtype=np.float32),
               "ring": rng.integers(0, 128, n).astype(np.uint16),
               "t": rng.integers(0, 100_000_000, n).astype(np.uint32)}
    sent = create_cloud(columns, frame_id="os_lidar", stamp=1_700_000_000_123_456_789)
    received = exchange(ros_context, sent)

    assert received.header.frame_id == "os_lidar"
    assert (received.header.stamp.sec, received.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert not received.is_dense
    keep = np.isfinite(xyz).all(axis=1)
    decoded = read_points(received)
    for name, column in columns.items():
        np.testing.assert_array_equal(decoded[name], column[keep])
    np.testing.assert_array_equal(read_xyz(received), xyz[keep].astype(np.float64))
    times = columns["t"][keep].astype(np.float64)
    np.testing.assert_allclose(read_point_times(decoded), (times - times.min()) * 1e-9, rtol=0, atol=1e-12)


def test_organised_big_endian_padded_cloud_arrives_intact(ros_context):
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    height, width = 4, 64
    layout = {"names": ["x", "y", "z", "range"], "formats": [">f8", ">f8", ">f8", ">u4"], "offsets": [0, 8, 16, 28],
              "itemsize": 40}  # 4 bytes of padding between z and range, 8 after range
    records = np.zeros(height * width, dtype=layout)
    grid = np.arange(height * width, dtype=np.float64)
    records["x"], records["y"], records["z"], records["range"] = grid, -grid, 0.5 * grid, grid.astype(np.uint32) * 3
    records["x"][::7] = np.inf
    sent = PointCloud2(header=Header(frame_id="camera"), height=height, width=width, is_bigendian=True,
                       point_step=40, row_step=40 * width, is_dense=False, data=array.array("B", records.tobytes()),
                       fields=[PointField(name="x", offset=0, datatype=PointField.FLOAT64, count=1),
                               PointField(name="y", offset=8, datatype=PointField.FLOAT64, count=1),
                               PointField(name="z", offset=16, datatype=PointField.FLOAT64, count=1),
                               PointField(name="range", offset=28, datatype=PointField.UINT32, count=1)])
    received = exchange(ros_context, sent)

    keep = np.isfinite(records["x"])
    decoded = read_points(received)
    np.testing.assert_array_equal(decoded["range"], grid[keep].astype(np.uint32) * 3)
    np.testing.assert_array_equal(read_xyz(received), np.stack([grid, -grid, 0.5 * grid], axis=1)[keep])
