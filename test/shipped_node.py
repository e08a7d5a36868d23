"""The node as shipped in its own process, and a publisher with Fast DDS's defaults: real-size DDS tests, benchmark.

:class:`ShippedNode` starts ``flat_registration_node`` from its console entry point (``mode:=pair``,
``preset:=outdoor``, the entry point's Fast DDS profile) with the caller's environment minus any Fast DDS profile,
and a probe node in this process that publishes clouds like a LiDAR driver (no profile: shared memory and UDP) and
records the node's verdicts, poses and diagnostics.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

NAMESPACE = "/real_size"
BASE = f"{NAMESPACE}/flat_registration_node"
#: Best effort loses whole clouds when a 12 MB burst overflows the receive buffer (this VM caps it at 4 MiB), most
#: often while the node is still converting the cloud before, so each cloud of a pair is published again (same
#: stamp) until the node has it; observed on an idle 2-core VM: 3-19 clouds sent for a 12 MB pair.
ATTEMPTS = 30
#: After a cloud arrived, before the next is sent: the node converts (and caps) one cloud at a time, as two sensors.
SETTLE_S = 2.0
ARRIVAL_TIMEOUT_S = 4.0
RESULT_TIMEOUT_S = 120.0
OUSTER_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                         "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
                         "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})


def densified(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``points`` repeated with 1 cm jitter up to ``n`` points (a denser scan of the same scene)."""
    rng = np.random.default_rng(seed)
    picks = np.concatenate([np.arange(len(points)), rng.integers(0, len(points), max(0, n - len(points)))])[:n]
    return points[picks] + rng.normal(scale=0.01, size=(n, 3))


def xyzi_cloud(points: np.ndarray, frame: str, stamp_ns: int) -> Any:
    """x y z intensity float32 (16 bytes a point)."""
    from flat_ros.io.pointcloud2 import create_cloud

    xyz = points.astype(np.float32)
    intensity = np.linalg.norm(xyz, axis=1).astype(np.float32)
    return create_cloud({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": intensity},
                        frame_id=frame, stamp=stamp_ns)


def ouster_cloud(points: np.ndarray, frame: str, stamp_ns: int) -> Any:
    """An organised 128 x 2048 cloud in the Ouster driver's 48-byte point layout."""
    from sensor_msgs.msg import PointCloud2, PointField

    from flat_ros.ros.messages import to_time

    height, width = 128, 2048
    records = np.zeros(height * width, dtype=OUSTER_DTYPE)
    records["x"], records["y"], records["z"] = points[:, 0], points[:, 1], points[:, 2]
    records["range"] = (np.linalg.norm(points, axis=1) * 1000).astype(np.uint32)
    records["ring"] = np.repeat(np.arange(height, dtype=np.uint16), width)
    kinds = {"<f4": PointField.FLOAT32, "<u4": PointField.UINT32, "<u2": PointField.UINT16}
    fields = [PointField(name=name, offset=OUSTER_DTYPE.fields[name][1],
                         datatype=kinds[OUSTER_DTYPE.fields[name][0].str], count=1) for name in OUSTER_DTYPE.names]
    msg = PointCloud2(height=height, width=width, fields=fields, is_bigendian=False, point_step=48,
                      row_step=48 * width, is_dense=True)
    msg.header.frame_id, msg.header.stamp = frame, to_time(stamp_ns)
    msg.data = records.tobytes()
    return msg


class ShippedNode:
    """flat_registration_node in its own process (shipped defaults) and a default-Fast-DDS publisher here."""

    def __init__(self, domain_id: int, extra_ros_args: tuple[str, ...] = ()) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor

        env = {k: v for k, v in os.environ.items()
               if k not in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")}
        env["ROS_DOMAIN_ID"] = str(domain_id)
        exe = Path(sys.executable).with_name("flat_registration_node")
        self.log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"flat_real_size_node_{os.getpid()}.log"
        self._log = self.log_path.open("w")
        self.process = subprocess.Popen(
            [str(exe), "--ros-args", "-r", f"__ns:={NAMESPACE}", "-p", "mode:=pair", "-p", "preset:=outdoor",
             "-p", "diagnostics_period:=0.5", *extra_ros_args], env=env, stdout=self._log, stderr=subprocess.STDOUT)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.probe = rclpy.create_node("real_size_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.probe)
        self.verdicts: dict[int, dict[str, str]] = {}
        self.poses: dict[int, np.ndarray] = {}
        self.pose_arrivals_ns: dict[int, int] = {}
        self.pipeline: dict[str, str] = {}
        self.resources: dict[str, str] = {}
        self.probe.create_subscription(DiagnosticArray, f"{BASE}/quality", self._on_quality, 10)
        self.probe.create_subscription(PoseStamped, f"{BASE}/pose", self._on_pose, 10)
        self.probe.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self.publishers: dict[tuple[str, str], Any] = {}

    def _on_quality(self, msg: Any) -> None:
        from flat_ros.ros.messages import status_values, to_ns
        self.verdicts[to_ns(msg.header.stamp)] = status_values(msg.status[0])

    def _on_pose(self, msg: Any) -> None:
        from flat_ros.ros.messages import matrix_from_pose, to_ns
        self.poses[to_ns(msg.header.stamp)] = matrix_from_pose(msg.pose)
        self.pose_arrivals_ns[to_ns(msg.header.stamp)] = time.time_ns()

    def _on_diagnostics(self, msg: Any) -> None:
        for status in msg.status:
            if status.name.endswith(": pipeline"):
                self.pipeline = {kv.key: kv.value for kv in status.values}
            elif status.name.endswith(": resources"):
                self.resources = {kv.key: kv.value for kv in status.values}

    def spin_until(self, predicate: Any, timeout: float) -> bool:
        """Spin the probe until ``predicate()`` holds or ``timeout`` s pass (failing early if the node died)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            assert self.process.poll() is None, f"the node exited: {self.log_path.read_text()[-3000:]}"
            self.executor.spin_once(timeout_sec=0.05)
        return bool(predicate())

    def publisher(self, role: str, reliability: str) -> Any:
        """A depth-5 publisher on the node's ``role`` input (best_effort or reliable), matched to the node."""
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        key = (role, reliability)
        if key not in self.publishers:
            policy = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
            self.publishers[key] = self.probe.create_publisher(PointCloud2, f"{BASE}/{role}",
                                                               QoSProfile(depth=5, reliability=policy))
        publisher = self.publishers[key]
        assert self.spin_until(lambda: publisher.get_subscription_count() > 0, 120.0), "the node never matched"
        return publisher

    def received(self, role: str) -> int:
        return int(self.pipeline.get(f"{role}_received", 0))

    def register(self, make: Any, reliability: str) -> tuple[int, dict[str, str], int]:
        """Deliver the target, then the source, made by ``make(role, stamp_ns)`` with one stamp; wait for the verdict.

        Each cloud is published again until the node counts it received (a lost copy is never counted, so the
        stamp stays new to the node), then the node is given :data:`SETTLE_S` to convert it. Returns (source
        stamp, verdict, publications of the two clouds together).
        """
        publishers = {role: self.publisher(role, reliability) for role in ("target", "source")}
        assert self.spin_until(lambda: bool(self.pipeline), 30.0), "no /diagnostics from the node"
        stamp_ns = time.time_ns()
        publications = 0
        for role, publisher in publishers.items():
            for _ in range(ATTEMPTS):
                before = self.received(role)
                publisher.publish(make(role, stamp_ns))
                publications += 1
                if self.spin_until(lambda: self.received(role) > before, ARRIVAL_TIMEOUT_S):
                    break
            else:
                raise AssertionError(f"the node received no {role} cloud in {ATTEMPTS} tries: {self.pipeline}")
            self.spin_until(lambda: False, SETTLE_S)
        assert self.spin_until(lambda: stamp_ns in self.verdicts, RESULT_TIMEOUT_S), (
            f"no verdict on the pair stamped {stamp_ns}: {self.pipeline}")
        return stamp_ns, self.verdicts[stamp_ns], publications

    def close(self) -> None:
        self.executor.shutdown()
        self.probe.destroy_node()
        self.context.try_shutdown()
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self._log.close()
