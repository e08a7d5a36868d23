"""Write a recorded sequence as a rosbag2 bag: clouds on one topic and, when known, world_T_sensor poses on another
(PoseStamped, Odometry or TF), so that ``bag-eval --gt-topic`` and ``adapt`` read them back.

Shared by ``make-bag`` (KITTI sequences, scan directories, the simulator) and the demo; lives here rather than in a
command module so that no lower layer imports a command.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from flat_ros.bags.writer import BagWriter

GT_TYPES = ("pose", "odometry", "tf")


@dataclass
class BagLayout:
    """Topic and frame names of a bag we write."""

    topic: str = "/points"
    gt_topic: str = "/ground_truth"
    gt_type: str = "pose"
    frame_id: str = "lidar"
    world_frame: str = "world"

    def __post_init__(self) -> None:
        if self.gt_type not in GT_TYPES:
            raise ValueError(f"unknown ground truth type '{self.gt_type}'; choose one of {', '.join(GT_TYPES)}")
        if self.topic == self.gt_topic:
            raise ValueError(f"the cloud topic and the ground truth topic must differ (both '{self.topic}')")


def write_ground_truth(bag: BagWriter, layout: BagLayout, stamp_ns: int, pose: np.ndarray) -> None:
    """One ground-truth pose of the sensor frame in the world frame, as the layout's message type."""
    if layout.gt_type == "pose":
        bag.write_pose(layout.gt_topic, stamp_ns, layout.world_frame, pose)
    elif layout.gt_type == "odometry":
        bag.write_odometry(layout.gt_topic, stamp_ns, layout.world_frame, layout.frame_id, pose)
    else:
        bag.write_tf(layout.gt_topic, stamp_ns, layout.world_frame, layout.frame_id, pose)


def write_sequence_bag(out: str | Path, clouds: Sequence[np.ndarray], stamps_ns: np.ndarray,
                       poses: np.ndarray | None, layout: BagLayout, storage: str, origin: str) -> int:
    """Clouds (and, when known, their world_T_sensor poses) at their stamps; returns the number of clouds."""
    if len(clouds) != len(stamps_ns) or (poses is not None and len(poses) != len(clouds)):
        raise ValueError(f"a sequence bag needs one stamp (and pose) per cloud, got {len(clouds)} clouds, "
                         f"{len(stamps_ns)} stamps and {'no' if poses is None else len(poses)} poses")
    with BagWriter(out, storage) as bag:
        bag.set_custom_data("flat_ros.origin", origin)
        for index, (points, stamp) in enumerate(zip(clouds, stamps_ns)):
            bag.write_cloud(layout.topic, int(stamp), layout.frame_id, points)
            if poses is not None:
                write_ground_truth(bag, layout, int(stamp), poses[index])
    return len(clouds)
