"""Real-size clouds over real Fast DDS: the node as shipped, in its own process, receives and registers them.

The node runs from its console entry point with the shipped defaults (``mode:=pair``, ``preset:=outdoor``; the
entry point applies config/fastdds*.xml). The publisher is this test process, with Fast DDS's own defaults (shared
memory and UDP, no profile), as a LiDAR driver would be: clouds of 2 MB (x y z intensity, the size of a KITTI
HDL-64E sweep) and 12.6 MB (an Ouster OS1-128 frame, 48-byte points), best effort and reliable, and a real KITTI
pair when ../shared is present. Best-effort delivery has no retransmission: each cloud of a pair is sent
again (same stamp) until the node has it, up to ``shipped_node.ATTEMPTS`` times, and the test says how many clouds
it took.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from shipped_node import ShippedNode, densified, ouster_cloud, xyzi_cloud

from flat_ros.geometry.transforms import rotation_error_deg, translation_error

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]
KITTI_SCANS = REPO.parent / "shared" / "data" / "real_lidar" / "sequences" / "kitti_00" / "scans"


@pytest.fixture(scope="module")
def lidar_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A simulated HDL-64E pair a few metres apart: (source, target, T_target_source)."""
    from flat_ros.data.simulator import simulate_pair

    pair = simulate_pair("outdoor", 3, (0.5, 0.9), separation_range_m=(2.0, 8.0), sensor="hdl64e")
    return pair.source.astype(np.float64), pair.target.astype(np.float64), pair.T_target_source


@pytest.fixture(scope="module")
def shipped_node() -> Iterator[ShippedNode]:
    pytest.importorskip("rclpy")
    node = ShippedNode(domain_id=150 + os.getpid() % 50)  # outside the 1..100 of the other ROS tests
    yield node
    node.close()


def assert_registered(node: ShippedNode, stamp_ns: int, verdict: dict[str, str], truth: np.ndarray) -> None:
    """The pair was registered, accepted and its pose is within 5 degrees and 0.5 m of the truth."""
    assert verdict.get("accepted") == "True", verdict
    assert node.spin_until(lambda: stamp_ns in node.poses, 10.0), "no pose for an accepted pair"
    T = node.poses[stamp_ns]
    assert rotation_error_deg(T[:3, :3], truth[:3, :3]) < 5.0 and translation_error(T[:3, 3], truth[:3, 3]) < 0.5


@pytest.mark.parametrize("reliability", ["best_effort", "reliable"])
def test_2_mb_clouds_from_another_process_are_registered(shipped_node, lidar_pair, reliability):
    source, target, truth = lidar_pair
    clouds = {"source": densified(source, 125_000, 1), "target": densified(target, 125_000, 2)}
    make = lambda role, stamp_ns: xyzi_cloud(clouds[role], "lidar", stamp_ns)  # noqa: E731
    assert len(make("source", 0).data) == 2_000_000
    stamp_ns, verdict, publications = shipped_node.register(make, reliability)
    assert_registered(shipped_node, stamp_ns, verdict, truth)
    print(f"2 MB {reliability}: registered after {publications} clouds sent")


@pytest.mark.parametrize("reliability", ["best_effort", "reliable"])
def test_12_mb_ouster_clouds_from_another_process_are_registered(shipped_node, lidar_pair, reliability):
    source, target, truth = lidar_pair
    clouds = {"source": densified(source, 262_144, 3), "target": densified(target, 262_144, 4)}
    make = lambda role, stamp_ns: ouster_cloud(clouds[role], "os_lidar", stamp_ns)  # noqa: E731
    assert len(make("source", 0).data) == 12_582_912
    stamp_ns, verdict, publications = shipped_node.register(make, reliability)
    assert_registered(shipped_node, stamp_ns, verdict, truth)
    assert int(shipped_node.pipeline["capped_inputs"]) >= 2  # above max_input_points: subsampled and counted
    print(f"12 MB {reliability}: registered after {publications} clouds sent")


def test_real_kitti_scans_from_another_process_are_registered(shipped_node):
    if not (KITTI_SCANS / "000001.npy").is_file():
        pytest.skip("../shared/data/real_lidar is not present")
    scans = {"target": np.load(KITTI_SCANS / "000000.npy"), "source": np.load(KITTI_SCANS / "000001.npy")}
    make = lambda role, stamp_ns: xyzi_cloud(scans[role].astype(np.float64), "velodyne", stamp_ns)  # noqa: E731
    stamp_ns, verdict, publications = shipped_node.register(make, "best_effort")
    assert verdict.get("accepted") == "True", verdict
    assert shipped_node.spin_until(lambda: stamp_ns in shipped_node.poses, 10.0)
    # the README of the data: the scans register 0.68 m apart along the drive (x forward)
    forward = abs(shipped_node.poses[stamp_ns][0, 3])
    assert 0.4 < forward < 1.0, shipped_node.poses[stamp_ns]
