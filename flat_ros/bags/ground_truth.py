"""Ground-truth trajectories for bag evaluation: from a bag topic, a TUM / KITTI poses file, or KISS-ICP odometry.

A trajectory holds world_T_sensor poses at stamps; clouds are given poses by interpolating it at their stamps
(linear in translation, spherical in rotation). Poses of a body other than the sensor are moved onto the sensor with
an extrinsic body_T_sensor. KISS-ICP odometry is marked ``pseudo``: it is accurate between nearby scans but drifts,
and every report says so.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from flat_ros.bags.reader import BagReader, SkippedMessage, stamp_to_ns
from flat_ros.geometry.transforms import GT_RIGIDITY_TOLERANCE, invert_transform, is_rigid

#: How far from orthonormal a pose's rotation may be: published ground truth is often orthonormal to only ~1e-3
#: (3DMatch's gt.log); such rotations are accepted and re-orthonormalised where quaternions are formed.
RIGID_TOLERANCE = GT_RIGIDITY_TOLERANCE

POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry", "geometry_msgs/msg/TransformStamped", "tf2_msgs/msg/TFMessage")


@dataclass
class Trajectory:
    """world_T_sensor poses (M, 4, 4) at strictly increasing stamps (M,) in ns; ``source`` says where they came from
    and ``skipped`` how many of its messages could not be decoded."""

    stamps_ns: np.ndarray
    poses: np.ndarray
    source: str
    pseudo: bool = False
    skipped: int = 0

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, dtype=np.int64)
        self.poses = np.asarray(self.poses, dtype=float)
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4) or len(self.poses) != len(self.stamps_ns):
            raise ValueError(f"{self.source}: need M stamps and M 4x4 poses, got {self.stamps_ns.shape} stamps and "
                             f"poses of shape {self.poses.shape}")
        if len(self.poses) == 0:
            raise ValueError(f"{self.source}: the trajectory has no poses")
        if np.any(np.diff(self.stamps_ns) <= 0):
            raise ValueError(f"{self.source}: pose stamps must be strictly increasing")
        bad = [i for i, T in enumerate(self.poses) if not is_rigid(T, tol=RIGID_TOLERANCE)]
        if bad:
            raise ValueError(f"{self.source}: {len(bad)} poses are not rigid transforms (first at index {bad[0]})")

    @property
    def label(self) -> str:
        """The source, marked as pseudo ground truth where it is."""
        return f"{self.source} (pseudo ground truth)" if self.pseudo else self.source

    def with_extrinsic(self, body_T_sensor: np.ndarray) -> "Trajectory":
        """The same trajectory moved from the body onto a sensor mounted at ``body_T_sensor``."""
        if not is_rigid(body_T_sensor, tol=RIGID_TOLERANCE):
            raise ValueError("the extrinsic must be a 4x4 rigid transform")
        return Trajectory(self.stamps_ns, self.poses @ body_T_sensor, self.source, self.pseudo, self.skipped)

    def poses_at(self, stamps_ns: Sequence[int], tolerance_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated poses at ``stamps_ns`` and a mask of the stamps the trajectory covers.

        A stamp is covered when it lies within the trajectory's time span, widened by ``tolerance_ns`` (the nearest
        end pose is used there). Uncovered stamps get the identity and ``False``.
        """
        query = np.asarray(stamps_ns, dtype=np.int64)
        first, last = self.stamps_ns[0], self.stamps_ns[-1]
        valid = (query >= first - tolerance_ns) & (query <= last + tolerance_ns)
        out = np.tile(np.eye(4), (len(query), 1, 1))
        if not valid.any():
            return out, valid
        clamped = np.clip(query[valid], first, last)
        if len(self.stamps_ns) == 1:
            out[valid] = self.poses[0]
            return out, valid
        times = (self.stamps_ns - first).astype(float)
        at = (clamped - first).astype(float)
        out[valid, :3, :3] = Slerp(times, Rotation.from_matrix(self.poses[:, :3, :3]))(at).as_matrix()
        for axis in range(3):
            out[valid, axis, 3] = np.interp(at, times, self.poses[:, axis, 3])
        return out, valid


def relative_transform(world_T_target: np.ndarray, world_T_source: np.ndarray) -> np.ndarray:
    """T_target_source between two poses of a trajectory."""
    return invert_transform(world_T_target) @ world_T_source


def pose_to_matrix(pose: Any) -> np.ndarray:
    """A geometry_msgs/Pose (position + orientation) as a 4x4 matrix."""
    return _matrix(pose.position, pose.orientation)


def _matrix(translation: Any, quaternion: Any) -> np.ndarray:
    q = np.array([quaternion.x, quaternion.y, quaternion.z, quaternion.w], dtype=float)
    norm = np.linalg.norm(q)
    if not np.isfinite(q).all() or norm < 1e-9:
        raise ValueError(f"invalid quaternion {q.tolist()}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def _stamped_poses(message: Any, msgtype: str, child_frame: str | None) -> list[tuple[int, np.ndarray]]:
    """The (stamp, pose) pairs one message contributes."""
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return [(stamp_to_ns(message.header.stamp), pose_to_matrix(message.pose))]
    if msgtype in ("geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry"):
        return [(stamp_to_ns(message.header.stamp), pose_to_matrix(message.pose.pose))]
    stamped = message.transforms if msgtype == "tf2_msgs/msg/TFMessage" else [message]
    return [(stamp_to_ns(t.header.stamp), _matrix(t.transform.translation, t.transform.rotation))
            for t in stamped if child_frame is None or t.child_frame_id == child_frame]


def trajectory_from_bag(bag: BagReader, topic: str, child_frame: str | None = None) -> Trajectory:
    """Poses from a PoseStamped / PoseWithCovarianceStamped / Odometry / TransformStamped / TFMessage topic.

    For TF topics ``child_frame`` selects the transforms to use (required when the topic holds several children);
    TF trees are not chained: pick the transform that carries the body's pose, and add the mounting with an
    extrinsic.
    """
    msgtype = bag.require_topic(topic, POSE_TYPES)
    skipped: list[SkippedMessage] = []
    messages = [item.message for item in bag.messages([topic], skipped)]
    if msgtype == "tf2_msgs/msg/TFMessage" and child_frame is None:
        children = {t.child_frame_id for message in messages for t in message.transforms}
        if len(children) != 1:
            raise ValueError(f"TF topic '{topic}' carries frames {sorted(children)}; choose one with --gt-child-frame")
    poses: dict[int, np.ndarray] = {}
    for message in messages:
        for stamp, T in _stamped_poses(message, msgtype, child_frame):
            poses[stamp] = T
    if not poses:
        raise ValueError(f"topic '{topic}' holds no poses" + (f" of frame '{child_frame}'" if child_frame else ""))
    stamps = sorted(poses)
    return Trajectory(np.array(stamps), np.stack([poses[s] for s in stamps]), f"topic {topic}",
                      skipped=len(skipped))


def trajectory_from_tum(path: str | Path) -> Trajectory:
    """A TUM file: one pose a line, 'stamp_s tx ty tz qx qy qz qw'; '#' starts a comment."""
    rows = _numeric_rows(path, 8)
    stamps = np.round(rows[:, 0] * 1e9).astype(np.int64)
    order = np.argsort(stamps, kind="stable")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    quat = rows[:, 4:8]
    norms = np.linalg.norm(quat, axis=1, keepdims=True)
    if np.any(norms < 1e-9):
        raise ValueError(f"{path}: a pose has a zero quaternion")
    poses[:, :3, :3] = Rotation.from_quat(quat / norms).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return Trajectory(stamps[order], poses[order], f"TUM file {Path(path).name}")


def trajectory_from_kitti(path: str | Path, stamps_ns: Sequence[int]) -> Trajectory:
    """A KITTI poses file (12 numbers a line, a 3x4 matrix row by row), one pose per cloud, in cloud order.

    KITTI files carry no stamps, so the clouds' stamps are attached to them; the counts must agree.
    """
    poses = read_kitti_poses(path)
    if len(poses) != len(stamps_ns):
        raise ValueError(f"{path}: {len(poses)} poses for {len(stamps_ns)} clouds; a KITTI poses file needs one "
                         "pose per cloud")
    return Trajectory(np.asarray(stamps_ns), poses, f"KITTI file {Path(path).name}")


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """The (M, 4, 4) poses of a KITTI poses file."""
    return kitti_rows_to_poses(_numeric_rows(path, 12))


def kitti_rows_to_poses(rows: np.ndarray) -> np.ndarray:
    """(M, 12) KITTI rows to (M, 4, 4) matrices."""
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.asarray(rows, dtype=float).reshape(-1, 3, 4)
    return poses


def _numeric_rows(path: str | Path, width: int) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"poses file '{path}' does not exist")
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            values = [float(v) for v in text.replace(",", " ").split()]
        except ValueError as error:
            raise ValueError(f"{path}:{number}: not a number ({error})") from error
        if len(values) != width or not np.isfinite(values).all():
            raise ValueError(f"{path}:{number}: expected {width} finite numbers, got {len(values)}")
        rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no poses")
    return np.array(rows)


def parse_extrinsic(values: Sequence[float]) -> np.ndarray:
    """An extrinsic body_T_sensor from 16 numbers (4x4 row-major), 12 (3x4) or 7 (tx ty tz qx qy qz qw)."""
    values = np.asarray(values, dtype=float)
    if values.size in (12, 16):
        T = np.eye(4)
        T[: values.size // 4] = values.reshape(-1, 4)
    elif values.size == 7:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(values[3:] / np.linalg.norm(values[3:])).as_matrix()
        T[:3, 3] = values[:3]
    else:
        raise ValueError(f"an extrinsic takes 16, 12 or 7 numbers, got {values.size}")
    if not is_rigid(T, tol=RIGID_TOLERANCE):
        raise ValueError("the extrinsic is not a rigid transform")
    return T


def kiss_icp_trajectory(clouds: Sequence[np.ndarray], stamps_ns: Sequence[int], max_range: float = 100.0,
                        voxel_size: float | None = None) -> Trajectory:
    """LiDAR odometry over the clouds (KISS-ICP, no deskewing): pseudo ground truth with the first scan as world."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    if len(clouds) != len(stamps_ns) or not len(clouds):
        raise ValueError(f"KISS-ICP needs one stamp per cloud, got {len(clouds)} clouds and {len(stamps_ns)} stamps")
    config = KISSConfig()
    config.data.max_range = float(max_range)
    config.data.deskew = False
    config.mapping.voxel_size = float(voxel_size) if voxel_size else max_range / 100.0
    odometry = KissICP(config)
    poses = []
    for points in clouds:
        frame = np.asarray(points, dtype=np.float64)
        odometry.register_frame(frame, np.zeros(len(frame)))
        poses.append(odometry.last_pose.copy())
    return Trajectory(np.asarray(stamps_ns), np.stack(poses), "KISS-ICP odometry", pseudo=True)


def trajectory_from_file(path: str | Path, stamps_ns: Sequence[int]) -> Trajectory:
    """A TUM or a KITTI poses file, told apart by the number of columns (8 or 12)."""
    columns = _column_count(path)
    if columns == 8:
        return trajectory_from_tum(path)
    if columns == 12:
        return trajectory_from_kitti(path, stamps_ns)
    raise ValueError(f"{path}: {columns} numbers a line; a TUM file has 8, a KITTI poses file 12")


def _column_count(path: str | Path) -> int:
    """The number of columns of the first data line of a poses file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"poses file '{path}' does not exist")
    with open(path, encoding="utf-8") as handle:
        for line in handle:
            text = line.split("#", 1)[0].strip()
            if text:
                return len(text.replace(",", " ").split())
    raise ValueError(f"{path}: no poses")


@dataclass
class GroundTruthSpec:
    """Where ground truth comes from: exactly one of a bag topic, a poses file, or KISS-ICP over the clouds."""

    topic: str | None = None
    file: str | None = None
    kiss_icp: bool = False
    child_frame: str | None = None
    extrinsic: np.ndarray | None = None
    kiss_max_range: float = 100.0
    kiss_voxel_size: float | None = None

    def __post_init__(self) -> None:
        chosen = [name for name, on in (("a topic", self.topic), ("a file", self.file), ("KISS-ICP", self.kiss_icp))
                  if on]
        if len(chosen) != 1:
            raise ValueError("choose exactly one ground truth source (--gt-topic, --gt-file or --gt-kiss-icp), got "
                             + (", ".join(chosen) or "none"))
        if self.kiss_icp and self.extrinsic is not None:
            raise ValueError("KISS-ICP tracks the sensor itself; an extrinsic applies to a topic or a file only")


def load_ground_truth(spec: GroundTruthSpec, bag: BagReader, clouds: Sequence[np.ndarray],
                      stamps_ns: Sequence[int]) -> Trajectory:
    """The sensor trajectory ``spec`` asks for; ``clouds``/``stamps_ns`` are the sensor's scans (for KITTI files and
    KISS-ICP). The extrinsic, when given, moves body poses onto the sensor."""
    if spec.kiss_icp:
        return kiss_icp_trajectory(clouds, stamps_ns, spec.kiss_max_range, spec.kiss_voxel_size)
    if spec.topic:
        trajectory = trajectory_from_bag(bag, spec.topic, spec.child_frame)
    else:
        trajectory = trajectory_from_file(str(spec.file), stamps_ns)
    return trajectory.with_extrinsic(spec.extrinsic) if spec.extrinsic is not None else trajectory
