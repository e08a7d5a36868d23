"""Build the node's output messages from numpy results (poses, transforms, clouds, markers, diagnostics).

Conventions: every pose is T_target_source (a source point p maps to R p + t in the target frame), stamped with the
source cloud's time; covariances are 6x6 in ROS order (x, y, z, roll, pitch, yaw), row-major.
"""
from __future__ import annotations

from typing import Any, Iterable

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (Point, Pose, PoseStamped, PoseWithCovarianceStamped, Quaternion, Transform,
                               TransformStamped, Vector3)
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from flat_ros.geometry.transforms import apply_transform
from flat_ros.io import correspondence_cloud as correspondence_layout
from flat_ros.io.pointcloud2 import create_xyz_cloud
from flat_ros.registration.result import RegistrationResult


def to_time(stamp_ns: int) -> Time:
    """A builtin_interfaces/Time from integer nanoseconds."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def to_ns(stamp: Time) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(stamp_ns: int, frame_id: str) -> Header:
    """A std_msgs/Header."""
    return Header(stamp=to_time(stamp_ns), frame_id=frame_id)


def _quaternion(T: np.ndarray) -> Quaternion:
    x, y, z, w = Rotation.from_matrix(np.asarray(T, dtype=float)[:3, :3]).as_quat()
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def pose(T: np.ndarray) -> Pose:
    """A geometry_msgs/Pose from a 4x4 rigid transform."""
    t = np.asarray(T, dtype=float)[:3, 3]
    return Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])), orientation=_quaternion(T))


def pose_stamped(T: np.ndarray, stamp_ns: int, frame_id: str) -> PoseStamped:
    """T as a PoseStamped in ``frame_id``."""
    return PoseStamped(header=header(stamp_ns, frame_id), pose=pose(T))


def pose_with_covariance(T: np.ndarray, covariance: np.ndarray, stamp_ns: int,
                         frame_id: str) -> PoseWithCovarianceStamped:
    """T with its 6x6 covariance (ROS order x y z roll pitch yaw)."""
    msg = PoseWithCovarianceStamped(header=header(stamp_ns, frame_id))
    msg.pose.pose = pose(T)
    msg.pose.covariance = np.asarray(covariance, dtype=float).reshape(36).tolist()
    return msg


def transform_stamped(T: np.ndarray, stamp_ns: int, parent_frame: str, child_frame: str) -> TransformStamped:
    """T as the transform from ``child_frame`` into ``parent_frame`` (the tf convention)."""
    t = np.asarray(T, dtype=float)[:3, 3]
    return TransformStamped(header=header(stamp_ns, parent_frame), child_frame_id=child_frame,
                            transform=Transform(translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                                                rotation=_quaternion(T)))


def matrix_from_pose(msg: Pose) -> np.ndarray:
    """The 4x4 transform of a geometry_msgs/Pose (the inverse of :func:`pose`)."""
    q = msg.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [msg.position.x, msg.position.y, msg.position.z]
    return T


def correspondence_cloud(result: RegistrationResult, stamp_ns: int, target_frame: str) -> PointCloud2:
    """One point per correspondence (fields :data:`flat_ros.interface.CORRESPONDENCE_FIELDS`), in the target frame."""
    return correspondence_layout.correspondence_cloud(result.correspondences, result.inlier_mask,
                                                      frame_id=target_frame, stamp=int(stamp_ns))


def aligned_cloud(points: np.ndarray, T: np.ndarray, stamp_ns: int, target_frame: str) -> PointCloud2:
    """The source cloud moved into the target frame by T."""
    return create_xyz_cloud(apply_transform(np.asarray(T, dtype=float), points), target_frame, int(stamp_ns))


def correspondence_markers(result: RegistrationResult, T: np.ndarray, stamp_ns: int, target_frame: str,
                           max_lines: int) -> MarkerArray:
    """Lines from each moved source point to its target point, red (score 0) to green (score >= 1).

    At most ``max_lines`` lines, the highest-scored first; an empty result deletes the previous lines.
    """
    corr = result.correspondences
    marker = Marker(header=header(stamp_ns, target_frame), ns="correspondences", id=0, type=Marker.LINE_LIST)
    marker.pose.orientation.w = 1.0
    marker.scale.x = 0.01
    if len(corr) == 0 or max_lines == 0:
        marker.action = Marker.DELETE
        return MarkerArray(markers=[marker])
    order = np.argsort(-np.asarray(corr.scores, dtype=float))[:max_lines]
    starts = apply_transform(np.asarray(T, dtype=float), np.asarray(corr.source, dtype=float)[order])
    ends = np.asarray(corr.target, dtype=float)[order]
    shade = np.clip(np.asarray(corr.scores, dtype=float)[order], 0.0, 1.0)
    marker.action = Marker.ADD
    for start, end, s in zip(starts, ends, shade):
        colour = ColorRGBA(r=float(1.0 - s), g=float(s), b=0.0, a=1.0)
        marker.points.extend([Point(x=float(start[0]), y=float(start[1]), z=float(start[2])),
                              Point(x=float(end[0]), y=float(end[1]), z=float(end[2]))])
        marker.colors.extend([colour, colour])
    return MarkerArray(markers=[marker])


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        return ",".join(_text(v) for v in value)
    return str(value)


def diagnostic_status(name: str, hardware_id: str, level: bytes, message: str,
                      values: dict[str, Any]) -> DiagnosticStatus:
    """One DiagnosticStatus; ``values`` become key/value strings (floats to 6 significant digits)."""
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=str(k), value=_text(v)) for k, v in values.items()])


def diagnostic_array(stamp_ns: int, statuses: Iterable[DiagnosticStatus], frame_id: str = "") -> DiagnosticArray:
    """A DiagnosticArray stamped ``stamp_ns``."""
    return DiagnosticArray(header=header(stamp_ns, frame_id), status=list(statuses))


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    """The key/value pairs of a DiagnosticStatus as a dict (how a consumer reads them)."""
    return {kv.key: kv.value for kv in status.values}
