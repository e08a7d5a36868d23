"""The live node in each pairing mode, over Fast DDS: poses against ground truth, stamps, frames, correspondences."""
from __future__ import annotations

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import Marker, MarkerArray

from flat_ros.geometry.transforms import apply_transform, invert_transform
from flat_ros.io.pointcloud2 import read_points, read_xyz
from flat_ros.interface import CORRESPONDENCE_FIELDS
from flat_ros.ros.messages import matrix_from_pose, to_ns
from node_harness import ROOM_POINTS, ROOM_VOXEL, Room, assert_close, motion, stamp, wait_for

pytestmark = pytest.mark.ros


def test_pair_mode(harness_factory, room: Room) -> None:
    harness = harness_factory(mode="pair", sync_tolerance=0.05)
    truth = motion(0.5, 0.3, -0.2, 0.05, roll=0.05)
    harness.send_points("target", room.sample(ROOM_POINTS, 1), stamp(100.0), "map")
    harness.send_points("source", room.seen_from(truth, ROOM_POINTS, 2), stamp(100.02), "lidar")
    assert wait_for(lambda: harness.messages("pose") and harness.messages("correspondences")
                    and harness.messages("transform") and harness.messages("pose_with_covariance"), 20.0)
    pose = harness.messages("pose")[0]
    assert to_ns(pose.header.stamp) == stamp(100.02) and pose.header.frame_id == "map"
    T = matrix_from_pose(pose.pose)
    assert_close(T, truth)

    with_cov = harness.messages("pose_with_covariance")[0]
    assert np.allclose(matrix_from_pose(with_cov.pose.pose), T)
    cov = np.array(with_cov.pose.covariance).reshape(6, 6)
    assert np.isfinite(cov).all() and np.all(np.diag(cov) > 0)
    transform = harness.messages("transform")[0]
    assert (transform.header.frame_id, transform.child_frame_id) == ("map", "lidar")
    assert to_ns(transform.header.stamp) == stamp(100.02)

    cloud = harness.messages("correspondences")[0]
    assert tuple(f.name for f in cloud.fields) == CORRESPONDENCE_FIELDS
    assert cloud.header.frame_id == "map" and to_ns(cloud.header.stamp) == stamp(100.02)
    columns = read_points(cloud)
    inlier = columns["inlier"].astype(bool)
    verdict = harness.quality(stamp(100.02))
    assert verdict["accepted"] == "True"
    assert int(verdict["inliers"]) == int(inlier.sum()) > 100
    # Inliers agree with the published pose: the moved source point lies next to its target point.
    source = np.c_[columns["source_x"], columns["source_y"], columns["source_z"]].astype(float)
    target = np.c_[columns["x"], columns["y"], columns["z"]].astype(float)
    residual = np.linalg.norm(apply_transform(T, source[inlier]) - target[inlier], axis=1)
    assert np.median(residual) < ROOM_VOXEL
    assert np.all((columns["score"] >= 0) & np.isfinite(columns["score"]))

    counts = harness.node.engine.accounting()
    assert counts.outcomes == {"source": {"registered": 1}, "target": {"registered": 1}} and counts.balanced


def test_latest_target_mode(harness_factory, room: Room) -> None:
    harness = harness_factory(mode="latest_target")
    harness.send_points("target", room.sample(ROOM_POINTS, 1), stamp(50.0), "submap")
    truths = {stamp(60.0): motion(0.3, 0.4, 0.1), stamp(61.5): motion(-0.6, -0.3, 0.2, 0.1)}
    for k, (source_stamp, truth) in enumerate(truths.items()):
        harness.send_points("source", room.seen_from(truth, ROOM_POINTS, 10 + k), source_stamp, "lidar")
    assert wait_for(lambda: len(harness.messages("pose")) == 2, 30.0)
    for pose in harness.messages("pose"):
        assert pose.header.frame_id == "submap"
        assert_close(matrix_from_pose(pose.pose), truths[to_ns(pose.header.stamp)])
    counts = harness.node.engine.accounting()
    assert counts.outcomes["source"] == {"registered": 2}
    assert counts.pending == {"source": 0, "target": 1}  # the submap stays current for later sources


def test_sequential_mode_keyframes_and_accumulated_pose(harness_factory, room: Room) -> None:
    # Keyframe after 0.5 m: scan 1 (0.3 m) registers against scan 0, scan 2 (0.65 m) too and becomes the
    # keyframe, scan 3 registers against scan 2.
    harness = harness_factory(mode="sequential", keyframe_distance=0.5, keyframe_angle_deg=0.0, keyframe_count=0,
                              odom_frame="odom")
    world = [motion(0.0, 0.0, 0.0), motion(0.15, 0.3, 0.0), motion(0.3, 0.65, 0.05), motion(0.4, 0.9, 0.1)]
    stamps = [stamp(10.0 + 0.1 * k) for k in range(4)]
    for k, (world_T_scan, scan_stamp) in enumerate(zip(world, stamps)):
        harness.send_points("source", room.seen_from(world_T_scan, ROOM_POINTS, 30 + k), scan_stamp, "velodyne")
    assert wait_for(lambda: len(harness.messages("accumulated_pose")) == 3 and len(harness.messages("pose")) == 3,
                    30.0)
    keyframe_of = {stamps[1]: 0, stamps[2]: 0, stamps[3]: 2}
    for pose in harness.messages("pose"):
        scan = stamps.index(to_ns(pose.header.stamp))
        assert pose.header.frame_id == "velodyne"
        assert_close(matrix_from_pose(pose.pose), invert_transform(world[keyframe_of[stamps[scan]]]) @ world[scan])
    for pose in harness.messages("accumulated_pose"):
        scan = stamps.index(to_ns(pose.header.stamp))
        assert pose.header.frame_id == "odom"
        assert_close(matrix_from_pose(pose.pose), world[scan])
    transform = harness.messages("transform")[-1]
    assert (transform.header.frame_id, transform.child_frame_id) == ("odom", "velodyne")
    counts = harness.node.engine.accounting()
    assert counts.outcomes["source"] == {"keyframe": 1, "registered": 3}


def test_aligned_cloud_and_markers_for_subscribers(harness_factory, room: Room) -> None:
    harness = harness_factory(mode="pair", max_marker_lines=50)
    received: dict[str, list] = {"aligned": [], "markers": []}
    harness.probe.create_subscription(PointCloud2, f"{harness.base}/aligned", received["aligned"].append, 10)
    harness.probe.create_subscription(MarkerArray, f"{harness.base}/markers", received["markers"].append, 10)
    assert wait_for(lambda: harness.node.pub_aligned.get_subscription_count() > 0
                    and harness.node.pub_markers.get_subscription_count() > 0, 10.0)
    truth = motion(0.4, -0.3, 0.2)
    target = room.sample(ROOM_POINTS, 1)
    source = room.seen_from(truth, 5000, 2)
    harness.send_points("target", target, stamp(3.0), "map")
    harness.send_points("source", source, stamp(3.0), "lidar")
    assert wait_for(lambda: received["aligned"] and received["markers"], 20.0)
    aligned = received["aligned"][0]
    assert aligned.header.frame_id == "map" and to_ns(aligned.header.stamp) == stamp(3.0)
    # The aligned source lies on the room: its points match the moved source by the pose the node published.
    T = matrix_from_pose(harness.messages("pose")[0].pose)
    np.testing.assert_allclose(read_xyz(aligned), apply_transform(T, source), atol=1e-5)
    assert np.median(np.linalg.norm(read_xyz(aligned) - apply_transform(truth, source), axis=1)) < 0.15
    marker = received["markers"][0].markers[0]
    assert marker.type == Marker.LINE_LIST and marker.header.frame_id == "map"
    assert len(marker.points) == 2 * 50 and len(marker.colors) == 2 * 50
