"""Write rosbag2 bags (sqlite3 or mcap) without ROS: clouds, poses, odometry, TF and correspondence clouds.

Used by ``make-bag`` (data sets and the simulator as bags) and by ``bag-eval`` (its output bag, to be inspected in
Foxglove or RViz). Messages are built from the rosbags typestore, so the bags are readable by ``ros2 bag``.
"""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from scipy.spatial.transform import Rotation

from flat_ros.bags.ground_truth import RIGID_TOLERANCE
from flat_ros.bags.reader import POINTCLOUD2, default_typestore
from flat_ros.geometry.transforms import is_rigid
from flat_ros.io.correspondence_cloud import correspondence_cloud
from flat_ros.io.pointcloud2 import create_cloud
from flat_ros.registration.result import Correspondences

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


class BagWriter:
    """A new rosbag2 bag; one connection per topic, created on the first message. Use as a context manager.

    Bag time of every message is its header stamp, so replay order equals stamp order.
    """

    def __init__(self, path: str | Path, storage: str = "sqlite3", typestore: Any | None = None) -> None:
        if storage not in STORAGES:
            raise ValueError(f"unknown bag storage '{storage}'; choose one of {', '.join(STORAGES)}")
        self.path = Path(path)
        if self.path.exists():
            raise ValueError(f"'{self.path}' already exists; a bag is never written over another")
        self.storage = storage
        self.typestore = typestore or default_typestore()
        self.types = self.typestore.types
        self._writer = Writer(self.path, version=Writer.VERSION_LATEST, storage_plugin=STORAGES[storage])
        self._connections: dict[str, Any] = {}
        self._writer.open()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Finish the bag (writes metadata.yaml); safe to call twice."""
        if self._writer.storage is not None:
            self._writer.close()

    def abort(self) -> None:
        """Drop the unfinished bag: a half-written bag without metadata would only mislead whoever finds it.

        The directory is ours to remove: the constructor refuses paths that already exist.
        """
        self._writer.abort()
        shutil.rmtree(self.path, ignore_errors=True)

    def set_custom_data(self, key: str, value: str) -> None:
        """Store a string in the bag's metadata (e.g. where the data came from)."""
        self._writer.set_custom_data(key, value)

    def write(self, topic: str, msgtype: str, stamp_ns: int, message: Any) -> None:
        """Serialise ``message`` and append it to ``topic`` at bag time ``stamp_ns``."""
        connection = self._connections.get(topic)
        if connection is None:
            try:
                connection = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            except WriterError as error:
                raise ValueError(f"cannot add topic '{topic}': {error}") from error
            self._connections[topic] = connection
        elif connection.msgtype != msgtype:
            raise ValueError(f"topic '{topic}' already carries {connection.msgtype}, not {msgtype}")
        self._writer.write(connection, int(stamp_ns), self.typestore.serialize_cdr(message, msgtype))

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        """A std_msgs/Header for ``stamp_ns`` (must be non-negative)."""
        if stamp_ns < 0:
            raise ValueError(f"stamps must be non-negative, got {stamp_ns} ns")
        seconds, nanoseconds = divmod(int(stamp_ns), 1_000_000_000)
        stamp = self.types["builtin_interfaces/msg/Time"](sec=seconds, nanosec=nanoseconds)
        return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def write_cloud(self, topic: str, stamp_ns: int, frame_id: str, points: np.ndarray,
                    extra_fields: dict[str, np.ndarray] | None = None) -> None:
        """An (N, 3) cloud as float32 x, y, z (plus any extra per-point fields, e.g. intensity)."""
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"a cloud must be an (N, 3) array, got shape {points.shape}")
        fields = {"x": points[:, 0].astype(np.float32), "y": points[:, 1].astype(np.float32),
                  "z": points[:, 2].astype(np.float32)}
        fields.update(extra_fields or {})
        message = create_cloud(fields, header=self.header(stamp_ns, frame_id), message_class=self.types[POINTCLOUD2])
        self.write(topic, POINTCLOUD2, stamp_ns, message)

    def write_correspondences(self, topic: str, stamp_ns: int, frame_id: str, matches: Correspondences,
                              inlier_mask: np.ndarray) -> None:
        """Matched pairs, one point per correspondence, in the target frame ``frame_id`` (so the cloud overlays the
        target scan); the layout is :func:`flat_ros.io.correspondence_cloud.correspondence_cloud`'s."""
        message = correspondence_cloud(matches, inlier_mask, header=self.header(stamp_ns, frame_id),
                                       message_class=self.types[POINTCLOUD2])
        self.write(topic, POINTCLOUD2, stamp_ns, message)

    def pose(self, T: np.ndarray) -> Any:
        """A geometry_msgs/Pose from a 4x4 rigid transform (nearly orthonormal rotations are re-orthonormalised;
        anything else is rejected)."""
        T = np.asarray(T, dtype=float)
        if not is_rigid(T, tol=RIGID_TOLERANCE):
            raise ValueError("a pose must be a finite 4x4 rigid transform")
        qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
        point = self.types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
        quat = self.types["geometry_msgs/msg/Quaternion"](x=float(qx), y=float(qy), z=float(qz), w=float(qw))
        return self.types["geometry_msgs/msg/Pose"](position=point, orientation=quat)

    def write_pose(self, topic: str, stamp_ns: int, frame_id: str, T: np.ndarray) -> None:
        """geometry_msgs/PoseStamped: the pose T of something in ``frame_id``."""
        message = self.types[POSE_STAMPED](header=self.header(stamp_ns, frame_id), pose=self.pose(T))
        self.write(topic, POSE_STAMPED, stamp_ns, message)

    def write_odometry(self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str, T: np.ndarray) -> None:
        """nav_msgs/Odometry with pose T of ``child_frame_id`` in ``frame_id`` (covariance and twist left zero)."""
        types = self.types
        pose = types["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(T), covariance=np.zeros(36))
        zero = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        still = types["geometry_msgs/msg/Twist"](linear=zero, angular=zero)
        twist = types["geometry_msgs/msg/TwistWithCovariance"](twist=still, covariance=np.zeros(36))
        message = types[ODOMETRY](header=self.header(stamp_ns, frame_id), child_frame_id=child_frame_id,
                                  pose=pose, twist=twist)
        self.write(topic, ODOMETRY, stamp_ns, message)

    def write_tf(self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str, T: np.ndarray) -> None:
        """tf2_msgs/TFMessage with one transform: child_frame_id's pose T in frame_id."""
        types = self.types
        pose = self.pose(T)
        transform = types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=pose.position.x, y=pose.position.y, z=pose.position.z),
            rotation=pose.orientation)
        stamped = types["geometry_msgs/msg/TransformStamped"](header=self.header(stamp_ns, frame_id),
                                                              child_frame_id=child_frame_id, transform=transform)
        self.write(topic, TF_MESSAGE, stamp_ns, types[TF_MESSAGE](transforms=[stamped]))
