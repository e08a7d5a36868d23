"""Helpers for the node tests and the node benchmark: a furnished-room scene, and a live node with a probe node.

The scene is a real mesh (walls, floor, ceiling, a table, a cabinet, a crate, a pillar and a ball, built with
open3d primitives) sampled uniformly by area, so registrations run on real geometry. The harness starts a
:class:`RegistrationNode` and a probe node on one multi-threaded executor in the test's own rclpy context; the
probe publishes PointCloud2 inputs and records every output, all over Fast DDS.
"""
from __future__ import annotations

import threading
import time
from collections import defaultdict
from typing import Any, Callable, Iterator

import numpy as np
import open3d as o3d

from flat_ros.geometry.transforms import (apply_transform, axis_angle_to_matrix, invert_transform, make_transform,
                                          rotation_error_deg, translation_error)

# FPFH+RANSAC on this room lands within about 3 degrees and 10 cm; a wrong convention (the inverse transform,
# another pair's pose) misses by tens of degrees or centimetres.
MAX_ROTATION_DEG = 5.0
MAX_TRANSLATION_M = 0.15
#: Voxel size that registers the room reliably with fpfh_ransac in well under a second on a 2-core CPU.
ROOM_VOXEL = 0.15
ROOM_POINTS = 20000


def room_mesh() -> o3d.geometry.TriangleMesh:
    """A 3 m x 2.5 m x 2.2 m room with asymmetric furniture (no rotational symmetry for a registrar to confuse)."""
    parts = []

    def box(size: tuple[float, float, float], corner: tuple[float, float, float]) -> None:
        mesh = o3d.geometry.TriangleMesh.create_box(*size)
        parts.append(mesh.translate(corner))

    width, depth, height, wall = 3.0, 2.5, 2.2, 0.05
    box((width, depth, wall), (0, 0, -wall))
    box((width, depth, wall), (0, 0, height))
    box((wall, depth, height), (-wall, 0, 0))
    box((wall, depth, height), (width, 0, 0))
    box((width, wall, height), (0, -wall, 0))
    box((width, wall, height), (0, depth, 0))
    box((1.2, 0.6, 0.75), (0.2, 0.2, 0.0))
    box((0.4, 1.0, 1.8), (2.5, 1.3, 0.0))
    box((0.5, 0.5, 0.45), (1.6, 1.6, 0.0))
    parts.append(o3d.geometry.TriangleMesh.create_cylinder(0.15, 1.0).translate((0.6, 1.9, 0.5)))
    parts.append(o3d.geometry.TriangleMesh.create_sphere(0.2).translate((0.5, 0.5, 0.95)))
    mesh = parts[0]
    for part in parts[1:]:
        mesh += part
    return mesh


class Room:
    """Area-uniform point samples of :func:`room_mesh`, deterministic from a seed."""

    def __init__(self) -> None:
        mesh = room_mesh()
        vertices = np.asarray(mesh.vertices)
        triangles = np.asarray(mesh.triangles)
        self._a, self._b, self._c = (vertices[triangles[:, k]] for k in range(3))
        area = 0.5 * np.linalg.norm(np.cross(self._b - self._a, self._c - self._a), axis=1)
        self._p = area / area.sum()

    def sample(self, n: int, seed: int) -> np.ndarray:
        """``n`` points on the room's surfaces, in the room frame."""
        rng = np.random.default_rng(seed)
        idx = rng.choice(len(self._p), size=n, p=self._p)
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        a = self._a[idx]
        return a + u[:, None] * (self._b[idx] - a) + v[:, None] * (self._c[idx] - a)

    def seen_from(self, world_T_sensor: np.ndarray, n: int, seed: int) -> np.ndarray:
        """A sample expressed in the frame of a sensor at ``world_T_sensor``."""
        return apply_transform(invert_transform(world_T_sensor), self.sample(n, seed))


def motion(yaw: float, tx: float, ty: float, tz: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """A rigid motion from a yaw (and small roll) in radians and a translation in metres."""
    return make_transform(axis_angle_to_matrix(np.array([roll, 0.0, yaw])), np.array([tx, ty, tz]))


def assert_close(T: np.ndarray, truth: np.ndarray) -> None:
    """Assert that an estimated transform is within the registrar's accuracy of the ground truth."""
    rotation, translation = rotation_error_deg(T[:3, :3], truth[:3, :3]), translation_error(T[:3, 3], truth[:3, 3])
    assert rotation < MAX_ROTATION_DEG and translation < MAX_TRANSLATION_M, (rotation, translation)


def wait_for(predicate: Callable[[], Any], timeout: float, period: float = 0.02) -> bool:
    """Poll ``predicate`` until it is truthy or ``timeout`` seconds pass; return whether it became truthy."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())


class NodeHarness:
    """A live registration node plus a probe that feeds it and records its outputs.

    ``overrides`` are node parameters (qos_overrides included, by their full names); ``input_qos`` is the QoS
    profile of the probe's publishers (reliable, depth 50 unless given); ``record`` names the outputs to subscribe
    to and keep, ``diagnostics`` included (all unless given).
    """

    NAMESPACE = "/test"

    def __init__(self, context: Any, overrides: dict[str, Any], registrar: Any = None,
                 input_qos: Any = None, record: tuple[str, ...] | None = None) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        from flat_ros.ros.node import RegistrationNode

        params = {"method": "fpfh_ransac", "voxel_size": ROOM_VOXEL, "diagnostics_period": 0.2, **overrides}
        self.node = RegistrationNode(context=context, namespace=self.NAMESPACE, registrar=registrar,
                                     parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        self.base = f"{self.NAMESPACE}/{self.node.get_name()}"
        self.probe = rclpy.create_node("probe", context=context, namespace=self.NAMESPACE)
        self._lock = threading.Lock()
        self.received: dict[str, list[Any]] = defaultdict(list)
        self.arrivals_ns: dict[str, list[int]] = defaultdict(list)  # wall-clock arrival time of each message
        outputs = {"pose": PoseStamped, "pose_with_covariance": PoseWithCovarianceStamped,
                   "transform": TransformStamped, "correspondences": PointCloud2, "quality": DiagnosticArray,
                   "accumulated_pose": PoseStamped}
        self._output_subscriptions = [
            self.probe.create_subscription(msg_type, f"{self.base}/{name}", self._recorder(name), 50)
            for name, msg_type in outputs.items() if record is None or name in record
            if name != "accumulated_pose" or self.node.pub_accumulated is not None]
        if record is None or "diagnostics" in record:
            self.probe.create_subscription(DiagnosticArray, "/diagnostics", self._recorder("diagnostics"), 50)
        qos = input_qos or QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.publishers = {role: self.probe.create_publisher(PointCloud2, f"{self.base}/{role}", qos)
                           for role in self.node.engine.roles()}
        self.executor = MultiThreadedExecutor(num_threads=5, context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def _recorder(self, name: str) -> Callable[[Any], None]:
        def record(msg: Any) -> None:
            arrived_ns = time.time_ns()
            with self._lock:
                self.received[name].append(msg)
                self.arrivals_ns[name].append(arrived_ns)
        return record

    def messages(self, name: str) -> list[Any]:
        """What the probe received on output ``name`` so far."""
        with self._lock:
            return list(self.received[name])

    def wait_connected(self, timeout: float = 10.0) -> None:
        """Block until the node subscribes to every probe publisher and the probe to every recorded output."""
        ok = wait_for(lambda: all(p.get_subscription_count() > 0 for p in self.publishers.values())
                      and all(s.get_publisher_count() > 0 for s in self._output_subscriptions), timeout)
        assert ok, "DDS discovery between the probe and the node did not complete"

    def send(self, role: str, msg: Any, timeout: float = 10.0) -> None:
        """Publish ``msg`` on the node's ``role`` input and wait until the node has counted it."""
        before = self.node.engine.accounting().received.get(role, 0)
        self.publishers[role].publish(msg)
        ok = wait_for(lambda: self.node.engine.accounting().received.get(role, 0) > before, timeout)
        assert ok, f"the node never received the {role} message"

    def send_points(self, role: str, points: np.ndarray, stamp_ns: int, frame_id: str) -> None:
        """Publish an (N, 3) cloud as float32 x, y, z and wait until the node has counted it."""
        from flat_ros.io.pointcloud2 import create_xyz_cloud
        self.send(role, create_xyz_cloud(points, frame_id, int(stamp_ns)))

    def diagnostics(self, suffix: str) -> dict[str, str]:
        """Key/values of the newest /diagnostics status whose name ends with ``suffix`` (empty when none yet)."""
        for array in reversed(self.messages("diagnostics")):
            for status in array.status:
                if status.name.endswith(suffix) and status.name.startswith(self.node.get_name()):
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def quality(self, source_stamp_ns: int) -> dict[str, str]:
        """Key/values of the ~/quality verdict on the source stamped ``source_stamp_ns``."""
        from flat_ros.ros.messages import status_values, to_ns
        for array in self.messages("quality"):
            if to_ns(array.header.stamp) == source_stamp_ns:
                return status_values(array.status[0])
        raise AssertionError(f"no quality verdict for the source stamped {source_stamp_ns}")

    def close(self) -> None:
        """Stop spinning and destroy both nodes."""
        self.executor.shutdown(timeout_sec=5.0)
        self._thread.join(timeout=30.0)
        self.probe.destroy_node()
        self.node.destroy_node()


def harnesses(ros_context: Any) -> Iterator[Callable[..., NodeHarness]]:
    """Body of a ``harness_factory`` fixture: yields ``make(registrar=None, input_qos=None, connect=True,
    **parameters)``, which starts a (connected) harness in the test's context; all are closed afterwards."""
    made: list[NodeHarness] = []

    def make(registrar: Any = None, input_qos: Any = None, connect: bool = True, **overrides: Any) -> NodeHarness:
        harness = NodeHarness(ros_context, overrides, registrar=registrar, input_qos=input_qos)
        made.append(harness)
        if connect:
            harness.wait_connected()
        return harness

    yield make
    for harness in made:
        harness.close()


def stamp(seconds: float) -> int:
    """Seconds to integer nanoseconds."""
    return int(round(seconds * 1e9))
