"""Correspondences as a PointCloud2 (the node's ``~/correspondences``, bag-eval's output bags) and back, without ROS.

One point per correspondence with the fields of :data:`flat_ros.interface.CORRESPONDENCE_FIELDS`: x, y, z is the
target point (the cloud is stamped in the target frame so that it overlays the target scan), source_x, source_y,
source_z the matched source point in the source frame, score (float32) and inlier (uint8, 1 or 0). The node, the
bag writer and bag-play all build or parse these clouds here, so the layout is defined once.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from flat_ros.interface import CORRESPONDENCE_FIELDS
from flat_ros.io.pointcloud2 import create_cloud, read_points
from flat_ros.registration.result import Correspondences

AXES = ("x", "y", "z")


def correspondence_cloud(matches: Correspondences, inlier_mask: np.ndarray, **cloud_options: Any) -> Any:
    """Build the PointCloud2 of ``matches`` with their ``inlier_mask`` (one entry per correspondence).

    ``cloud_options`` go to :func:`flat_ros.io.pointcloud2.create_cloud` (``header`` or ``frame_id``/``stamp``,
    and ``message_class`` for a rosbags cloud); the frame must be the target's.
    """
    source = np.asarray(matches.source, dtype=np.float32).reshape(-1, 3)
    target = np.asarray(matches.target, dtype=np.float32).reshape(-1, 3)
    scores = np.asarray(matches.scores, dtype=np.float32).reshape(-1)
    inliers = np.asarray(inlier_mask, dtype=np.uint8).reshape(-1)
    if not len(source) == len(target) == len(scores):
        raise ValueError(f"correspondences need as many source points, target points and scores, got "
                         f"{len(source)}, {len(target)} and {len(scores)}")
    if len(inliers) != len(source):
        raise ValueError(f"inlier mask has {len(inliers)} entries for {len(source)} correspondences")
    columns = {axis: target[:, k] for k, axis in enumerate(AXES)}
    columns.update({f"source_{axis}": source[:, k] for k, axis in enumerate(AXES)})
    columns["score"], columns["inlier"] = scores, inliers
    return create_cloud({name: columns[name] for name in CORRESPONDENCE_FIELDS}, **cloud_options)


def read_correspondence_cloud(message: Any) -> tuple[Correspondences, np.ndarray]:
    """The correspondences (float64) and the boolean inlier mask of a cloud built by :func:`correspondence_cloud`."""
    columns = read_points(message)
    missing = [name for name in CORRESPONDENCE_FIELDS if name not in columns]
    if missing:
        raise ValueError(f"the correspondence cloud lacks the field(s) {missing}")
    target = np.stack([columns[axis] for axis in AXES], axis=1).astype(float)
    source = np.stack([columns[f"source_{axis}"] for axis in AXES], axis=1).astype(float)
    matches = Correspondences(source, target, np.asarray(columns["score"], dtype=float))
    return matches, np.asarray(columns["inlier"]).astype(bool)
