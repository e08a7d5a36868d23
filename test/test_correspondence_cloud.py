"""The correspondence PointCloud2 layout shared by the node, the bag writer and bag-play: round trip and bad input."""
from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from flat_ros.interface import CORRESPONDENCE_FIELDS
from flat_ros.io.correspondence_cloud import correspondence_cloud, read_correspondence_cloud
from flat_ros.io.pointcloud2 import create_xyz_cloud
from flat_ros.registration.result import Correspondences

CLOUD = get_typestore(Stores.ROS2_JAZZY).types["sensor_msgs/msg/PointCloud2"]


def matches(count: int, seed: int = 0) -> Correspondences:
    rng = np.random.default_rng(seed)
    return Correspondences(rng.normal(size=(count, 3)), rng.normal(size=(count, 3)), rng.uniform(size=count))


def test_round_trip_keeps_points_scores_and_inliers() -> None:
    original, inliers = matches(7), np.array([1, 0, 1, 1, 0, 0, 1], dtype=bool)
    message = correspondence_cloud(original, inliers, frame_id="map", stamp=1_500_000_000, message_class=CLOUD)
    assert tuple(field.name for field in message.fields) == CORRESPONDENCE_FIELDS
    assert (message.header.frame_id, message.header.stamp.sec, message.header.stamp.nanosec) == ("map", 1, 500_000_000)
    parsed, parsed_inliers = read_correspondence_cloud(message)
    # Stored as float32: equal to the float32 rounding of the input.
    np.testing.assert_array_equal(parsed.source, original.source.astype(np.float32))
    np.testing.assert_array_equal(parsed.target, original.target.astype(np.float32))
    np.testing.assert_array_equal(parsed.scores, original.scores.astype(np.float32))
    np.testing.assert_array_equal(parsed_inliers, inliers)


def test_empty_correspondences_give_an_empty_cloud() -> None:
    message = correspondence_cloud(Correspondences.empty(), np.zeros(0, dtype=bool), message_class=CLOUD)
    parsed, inliers = read_correspondence_cloud(message)
    assert message.width == 0 and len(parsed) == 0 and inliers.shape == (0,)


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="inlier mask has 2 entries for 3 correspondences"):
        correspondence_cloud(matches(3), np.ones(2, dtype=bool), message_class=CLOUD)
    uneven = Correspondences(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="as many source points, target points and scores"):
        correspondence_cloud(uneven, np.ones(3, dtype=bool), message_class=CLOUD)
    with pytest.raises(ValueError, match=r"lacks the field\(s\) \['source_x'"):
        read_correspondence_cloud(create_xyz_cloud(np.zeros((4, 3)), "map", message_class=CLOUD))
