"""Bags: round trips in both storages, deterministic order, ground truth from topics and files, pair policies,
clear errors for bad bags, and make-bag from a KITTI-layout directory and a pairs directory written here."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, Writer
from scipy.spatial.transform import Rotation

from flat_ros.bags.ground_truth import (GroundTruthSpec, Trajectory, kiss_icp_trajectory, load_ground_truth,
                                        parse_extrinsic, relative_transform, trajectory_from_bag,
                                        trajectory_from_file)
from flat_ros.bags.pair_policies import (build_pairs, consecutive, every_kth, keyframes_by_distance,
                                         loop_candidates, synchronized)
from flat_ros.bags.reader import BagReader, default_typestore
from flat_ros.bags.writer import BagWriter
from flat_ros.cli import main
from flat_ros.geometry.transforms import axis_angle_to_matrix, invert_transform, make_transform
from flat_ros.io.files import save_cloud
from flat_ros.registration.result import Correspondences

STORAGES = ("sqlite3", "mcap")
SECOND = 1_000_000_000


def _pose(yaw_deg: float, x: float, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    return make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, math.radians(yaw_deg)])), np.array([x, y, z]))


def _drive_poses(count: int) -> list[np.ndarray]:
    """A sensor turning 10 degrees and moving 1 m per step."""
    return [_pose(10.0 * i, float(i), 0.5 * i, 0.1 * i) for i in range(count)]


def _write_sample_bag(path, storage: str, clouds: list[np.ndarray], poses: list[np.ndarray]) -> None:
    with BagWriter(path, storage) as bag:
        for i, (points, pose) in enumerate(zip(clouds, poses)):
            stamp = i * SECOND // 10
            intensity = np.arange(len(points), dtype=np.float32)
            bag.write_cloud("/points", stamp, "lidar", points, extra_fields={"intensity": intensity})
            bag.write_pose("/gt/pose", stamp, "world", pose)
            bag.write_odometry("/gt/odom", stamp, "world", "lidar", pose)
            bag.write_tf("/tf", stamp, "world", "lidar", pose)


@pytest.mark.parametrize("storage", STORAGES)
def test_round_trip_clouds_and_every_pose_type(tmp_path, storage):
    rng = np.random.default_rng(0)
    clouds = [rng.normal(scale=10.0, size=(300 + 10 * i, 3)).astype(np.float32) for i in range(4)]
    poses = _drive_poses(4)
    _write_sample_bag(tmp_path / "bag", storage, clouds, poses)
    with BagReader(tmp_path / "bag") as bag:
        assert bag.storage == storage
        assert bag.topics == {"/gt/odom": "nav_msgs/msg/Odometry", "/gt/pose": "geometry_msgs/msg/PoseStamped",
                              "/points": "sensor_msgs/msg/PointCloud2", "/tf": "tf2_msgs/msg/TFMessage"}
        assert bag.message_count == 16
        sequence = bag.read_clouds()
        assert sequence.topic == "/points" and not sequence.skipped
        assert list(sequence.stamps_ns) == [i * SECOND // 10 for i in range(4)]
        for frame, points in zip(sequence.frames, clouds):
            assert frame.frame_id == "lidar"
            np.testing.assert_array_equal(frame.points, points)
        for topic in ("/gt/pose", "/gt/odom", "/tf"):
            trajectory = trajectory_from_bag(bag, topic)
            np.testing.assert_allclose(trajectory.poses, np.stack(poses), atol=1e-9)


@pytest.mark.parametrize("storage", STORAGES)
def test_correspondence_cloud_fields(tmp_path, storage):
    from flat_ros.io.pointcloud2 import read_points

    matches = Correspondences(np.arange(12.0).reshape(4, 3), -np.arange(12.0).reshape(4, 3), np.linspace(0, 1, 4))
    with BagWriter(tmp_path / "bag", storage) as bag:
        bag.write_correspondences("/corr", 5, "target_frame", matches, np.array([True, False, True, True]))
    with BagReader(tmp_path / "bag") as bag:
        (item,) = list(bag.messages(None, []))
    fields = read_points(item.message)
    np.testing.assert_allclose(np.stack([fields["x"], fields["y"], fields["z"]], 1), matches.target)
    np.testing.assert_allclose(np.stack([fields["source_x"], fields["source_y"], fields["source_z"]], 1),
                               matches.source)
    np.testing.assert_allclose(fields["score"], matches.scores, atol=1e-7)
    assert fields["inlier"].tolist() == [1, 0, 1, 1] and item.message.header.frame_id == "target_frame"


def test_messages_order_is_deterministic_and_the_same_in_both_storages(tmp_path):
    """Equal bag times are ordered by topic name, whatever order they were written in."""
    orders = []
    for storage in STORAGES:
        with BagWriter(tmp_path / storage, storage) as bag:
            for stamp in (3, 1, 2):
                for topic in ("/z", "/a", "/m"):
                    bag.write_pose(topic, stamp, "world", _pose(stamp, stamp))
        with BagReader(tmp_path / storage) as bag:
            orders.append([(m.bag_time_ns, m.topic) for m in bag.messages(None, [])])
    expected = [(t, topic) for t in (1, 2, 3) for topic in ("/a", "/m", "/z")]
    assert orders[0] == expected and orders[1] == expected


def test_interpolation_is_linear_in_translation_and_spherical_in_rotation():
    trajectory = Trajectory(np.array([0, 2 * SECOND]), np.stack([_pose(0.0, 0.0), _pose(90.0, 4.0, 2.0)]), "test")
    poses, valid = trajectory.poses_at([SECOND, -1, 3 * SECOND], tolerance_ns=0)
    assert valid.tolist() == [True, False, False]
    np.testing.assert_allclose(poses[0], _pose(45.0, 2.0, 1.0), atol=1e-9)
    np.testing.assert_allclose(poses[1], np.eye(4))
    near_end, valid = trajectory.poses_at([2 * SECOND + 10], tolerance_ns=100)
    assert valid.all() and np.allclose(near_end[0], _pose(90.0, 4.0, 2.0))


def test_tum_and_kitti_files_with_an_extrinsic(tmp_path):
    body = _drive_poses(5)
    body_T_sensor = _pose(30.0, 0.5, -0.2, 1.8)
    stamps = np.arange(5) * SECOND // 10
    with open(tmp_path / "poses_tum.txt", "w") as handle:
        handle.write("# timestamp tx ty tz qx qy qz qw\n")
        for stamp, T in zip(stamps, body):
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            handle.write(" ".join(f"{v:.12f}" for v in [stamp * 1e-9, *T[:3, 3], *q]) + "\n")
    np.savetxt(tmp_path / "poses_kitti.txt", np.stack(body)[:, :3, :].reshape(5, 12))
    extrinsic = parse_extrinsic(body_T_sensor.ravel())
    for name in ("poses_tum.txt", "poses_kitti.txt"):
        trajectory = trajectory_from_file(tmp_path / name, stamps).with_extrinsic(extrinsic)
        np.testing.assert_array_equal(trajectory.stamps_ns, stamps)
        np.testing.assert_allclose(trajectory.poses, np.stack(body) @ body_T_sensor, atol=1e-9)
    with pytest.raises(ValueError, match="5 poses for 4 clouds"):
        trajectory_from_file(tmp_path / "poses_kitti.txt", stamps[:4])
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="3 numbers a line"):
        trajectory_from_file(tmp_path / "bad.txt", stamps)
    q = Rotation.from_matrix(body_T_sensor[:3, :3]).as_quat()
    np.testing.assert_allclose(parse_extrinsic([*body_T_sensor[:3, 3], *q]), body_T_sensor, atol=1e-12)
    with pytest.raises(ValueError, match="16, 12 or 7"):
        parse_extrinsic([1.0, 2.0])


def test_tf_topic_with_several_children_needs_a_child_frame(tmp_path):
    with BagWriter(tmp_path / "bag") as bag:
        for i in range(3):
            bag.write_tf("/tf", i, "odom", "base_link", _pose(0.0, float(i)))
            bag.write_tf("/tf", i, "base_link", "lidar", _pose(5.0, 1.0))
    with BagReader(tmp_path / "bag") as bag:
        with pytest.raises(ValueError, match="base_link', 'lidar"):
            trajectory_from_bag(bag, "/tf")
        trajectory = trajectory_from_bag(bag, "/tf", child_frame="base_link")
        assert trajectory.poses[:, 0, 3].tolist() == [0.0, 1.0, 2.0]
        with pytest.raises(ValueError, match="exactly one ground truth source"):
            load_ground_truth(GroundTruthSpec(topic="/tf", kiss_icp=True), bag, [], [])


def test_bad_bags_and_topics_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        BagReader(tmp_path / "absent")
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 5}\n")
    with pytest.raises(ValueError, match="cannot read bag"):
        BagReader(tmp_path / "garbage")
    (tmp_path / "broken.db3").write_bytes(b"this is not sqlite" * 10)
    with pytest.raises(ValueError, match="cannot read bag"):
        BagReader(tmp_path / "broken.db3")
    with BagWriter(tmp_path / "poses_only") as bag:
        bag.write_pose("/gt", 0, "world", np.eye(4))
    with BagReader(tmp_path / "poses_only") as bag:
        with pytest.raises(ValueError, match="no sensor_msgs/msg/PointCloud2 topic"):
            bag.read_clouds()
        with pytest.raises(ValueError, match="topic '/nope' is not in bag"):
            trajectory_from_bag(bag, "/nope")
    with pytest.raises(ValueError, match="already exists"):
        BagWriter(tmp_path / "poses_only")
    with pytest.raises(ValueError, match="unknown bag storage"):
        BagWriter(tmp_path / "other", storage="rosbag1")


def test_undecodable_and_malformed_clouds_are_counted_and_skipped(tmp_path):
    from flat_ros.io.pointcloud2 import create_cloud

    store = default_typestore()
    points = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    cloud_type = store.types["sensor_msgs/msg/PointCloud2"]
    message = create_cloud({"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}, frame_id="lidar", stamp=0,
                           message_class=cloud_type)
    raw = bytes(store.serialize_cdr(message, "sensor_msgs/msg/PointCloud2"))
    message.width = 60  # the data no longer holds width * point_step bytes
    lying = bytes(store.serialize_cdr(message, "sensor_msgs/msg/PointCloud2"))
    with Writer(tmp_path / "bag", version=9) as writer:
        connection = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        for stamp, data in ((1, raw), (2, raw[: len(raw) // 3]), (3, lying), (4, raw)):
            writer.write(connection, stamp, data)
    with BagReader(tmp_path / "bag") as bag:
        sequence = bag.read_clouds("/points")
    assert [f.bag_time_ns for f in sequence.frames] == [1, 4]
    reasons = sequence.skipped_by_reason()
    assert sum(reasons.values()) == 2 and [s.bag_time_ns for s in sequence.skipped] == [2, 3]
    assert any(r.startswith("undecodable") for r in reasons) and any(r.startswith("malformed") for r in reasons)


def test_an_undecodable_ground_truth_message_is_counted(tmp_path):
    store = default_typestore()
    with BagWriter(tmp_path / "valid") as bag:
        for i in range(3):
            bag.write_pose("/gt", i, "world", _pose(0.0, float(i)))
    with Reader(tmp_path / "valid") as reader, Writer(tmp_path / "bag", version=9) as writer:
        connection = writer.add_connection("/gt", "geometry_msgs/msg/PoseStamped", typestore=store)
        for _, stamp, raw in reader.messages():
            writer.write(connection, stamp, raw[:10] if stamp == 1 else raw)
    with BagReader(tmp_path / "bag") as bag:
        trajectory = trajectory_from_bag(bag, "/gt")
    assert trajectory.skipped == 1 and trajectory.poses[:, 0, 3].tolist() == [0.0, 2.0]


def test_pair_policies():
    assert [(p.target, p.source) for p in consecutive(4)] == [(0, 1), (1, 2), (2, 3)]
    assert [(p.target, p.source) for p in every_kth(7, 3)] == [(0, 3), (3, 6)]
    positions = np.array([[0, 0, 0], [0.4, 0, 0], [1.1, 0, 0], [1.5, 0, 0], [2.2, 0, 0]], dtype=float)
    assert [(p.target, p.source) for p in keyframes_by_distance(positions, 1.0)] == [(0, 2), (2, 4)]
    # a square loop of 8 scans 1 s apart that comes back next to its start
    ring = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [20, 10, 0], [20, 20, 0], [10, 20, 0], [0, 20, 0],
                     [0, 1, 0]], dtype=float)
    stamps = np.arange(8) * SECOND
    loops = loop_candidates(ring, stamps, radius=3.0, min_time_gap_s=5.0)
    assert [(p.target, p.source) for p in loops] == [(0, 7)]
    assert loop_candidates(ring, stamps, radius=3.0, min_time_gap_s=8.0) == []
    assert build_pairs("every_k", ring, stamps, k=4) == every_kth(8, 4)
    with pytest.raises(ValueError, match="unknown pair policy"):
        build_pairs("random", ring, stamps)
    pairs = synchronized([100, 1_000, 2_050], [0, 1_010, 2_000, 5_000], tolerance_ns=60)
    assert [(p.target, p.source) for p in pairs] == [(1, 1), (2, 2)]


def _box_scene(rng: np.random.Generator) -> np.ndarray:
    """Points on a ground plane and on the faces of 40 boxes scattered around: structure in every direction."""
    ground = np.column_stack([rng.uniform(-40, 40, (4000, 2)), np.zeros(4000)])
    faces = []
    for _ in range(40):
        centre = np.array([*rng.uniform(-35, 35, 2), 1.5])
        size = rng.uniform(1.0, 4.0, 3)
        local = rng.uniform(-0.5, 0.5, (250, 3))
        axis = rng.integers(0, 3, 250)
        local[np.arange(250), axis] = np.sign(local[np.arange(250), axis]) * 0.5   # push onto a face
        faces.append(centre + local * size)
    return np.vstack([ground, *faces])


def test_kiss_icp_pseudo_ground_truth_follows_the_motion():
    rng = np.random.default_rng(4)
    scene = _box_scene(rng)
    poses = [_pose(3.0 * i, 0.8 * i, 0.2 * i, 1.8) for i in range(6)]
    scans = [(scene - T[:3, 3]) @ T[:3, :3] for T in poses]           # the scene in each sensor frame
    trajectory = kiss_icp_trajectory(scans, np.arange(6) * SECOND // 10, max_range=100.0, voxel_size=0.5)
    assert trajectory.pseudo and trajectory.label == "KISS-ICP odometry (pseudo ground truth)"
    np.testing.assert_allclose(trajectory.poses[0], np.eye(4))
    for i in range(1, 6):
        estimated = relative_transform(trajectory.poses[i - 1], trajectory.poses[i])
        true = relative_transform(poses[i - 1], poses[i])
        assert np.linalg.norm(estimated[:3, 3] - true[:3, 3]) < 0.05
        assert np.allclose(estimated[:3, :3], true[:3, :3], atol=5e-3)


def _kitti_directory(root, clouds, velodyne_poses, Tr):
    """Write KITTI's layout: sequences/00/{velodyne/*.bin, calib.txt, times.txt} and poses/00.txt (camera poses)."""
    sequence = root / "sequences" / "00"
    (sequence / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    for i, points in enumerate(clouds):
        save_cloud(sequence / "velodyne" / f"{i:06d}.bin", points)
    np.savetxt(sequence / "times.txt", np.arange(len(clouds)) * 0.1037)
    with open(sequence / "calib.txt", "w") as handle:
        for name in ("P0", "P1", "P2", "P3"):
            handle.write(f"{name}: " + " ".join(["0"] * 12) + "\n")
        handle.write("Tr: " + " ".join(f"{v:.12e}" for v in Tr[:3].ravel()) + "\n")
    camera = [Tr @ T @ invert_transform(Tr) for T in velodyne_poses]
    np.savetxt(root / "poses" / "00.txt", np.stack(camera)[:, :3, :].reshape(len(camera), 12), fmt="%.12e")
    return sequence


@pytest.mark.parametrize("storage", STORAGES)
def test_make_bag_from_a_kitti_sequence(tmp_path, storage, capsys):
    rng = np.random.default_rng(2)
    clouds = [rng.normal(scale=20.0, size=(500, 3)).astype(np.float32) for _ in range(3)]
    velodyne_poses = _drive_poses(3)
    Tr = np.array([[0, -1, 0, 0.02], [0, 0, -1, -0.07], [1, 0, 0, -0.27], [0, 0, 0, 1]], dtype=float)
    sequence = _kitti_directory(tmp_path, clouds, velodyne_poses, Tr)
    out = tmp_path / "kitti_bag"
    assert main(["make-bag", str(out), "--kitti", str(sequence), "--storage", storage, "--gt-type", "odometry"]) == 0
    assert "3 clouds" in capsys.readouterr().out
    with BagReader(out) as bag:
        assert bag.storage == storage
        sequence_read = bag.read_clouds("/points")
        trajectory = trajectory_from_bag(bag, "/ground_truth")
    assert [f.stamp_ns for f in sequence_read.frames] == [int(round(i * 0.1037 * 1e9)) for i in range(3)]
    for frame, points in zip(sequence_read.frames, clouds):
        np.testing.assert_array_equal(frame.points, points)
    np.testing.assert_allclose(trajectory.poses, np.stack(velodyne_poses), atol=1e-9)


def test_make_bag_from_a_pairs_directory(tmp_path):
    rng = np.random.default_rng(3)
    (tmp_path / "pairs" / "clouds").mkdir(parents=True)
    entries, truths = [], []
    for k in range(2):
        target = rng.normal(size=(200, 3))
        T = _pose(15.0 * (k + 1), 0.3, -0.1)
        source = (target - T[:3, 3]) @ T[:3, :3]          # source = inv(T) applied to target points
        save_cloud(tmp_path / "pairs" / "clouds" / f"t{k}.npy", target)
        save_cloud(tmp_path / "pairs" / "clouds" / f"s{k}.npy", source)
        entries.append({"id": f"p{k}", "category": "indoor-test", "source": f"clouds/s{k}.npy",
                        "target": f"clouds/t{k}.npy", "T_target_source": T.tolist()})
        truths.append(T)
    (tmp_path / "pairs" / "pairs.json").write_text(json.dumps(entries))
    out = tmp_path / "pairs_bag"
    assert main(["make-bag", str(out), "--pairs", str(tmp_path / "pairs"), "--storage", "mcap"]) == 0
    with BagReader(out) as bag:
        sources, targets = bag.read_clouds("/points"), bag.read_clouds("/target")
        trajectory = trajectory_from_bag(bag, "/ground_truth")
    pairs = synchronized(sources.stamps_ns, targets.stamps_ns, tolerance_ns=SECOND // 20)
    assert [(p.target, p.source) for p in pairs] == [(0, 0), (1, 1)]
    for pair, T in zip(pairs, truths):
        (world_T_source, world_T_target), _ = trajectory.poses_at([sources.frames[pair.source].stamp_ns,
                                                                   targets.frames[pair.target].stamp_ns])
        np.testing.assert_allclose(relative_transform(world_T_target, world_T_source), T, atol=1e-9)


def test_make_bag_refuses_bad_input(tmp_path, capsys):
    (tmp_path / "pairs").mkdir()
    (tmp_path / "pairs" / "pairs.json").write_text(json.dumps([{"id": "a", "source": "s.npy", "target": "t.npy"}]))
    assert main(["make-bag", str(tmp_path / "b0"), "--pairs", str(tmp_path / "pairs")]) == 2
    assert "missing key 'T_target_source'" in capsys.readouterr().err
    assert not (tmp_path / "b0").exists(), "a failed make-bag leaves no half-written bag behind"
    (tmp_path / "empty_seq" / "velodyne").mkdir(parents=True)
    assert main(["make-bag", str(tmp_path / "b1"), "--kitti", str(tmp_path / "empty_seq")]) == 2
    assert "no velodyne/*.bin scans" in capsys.readouterr().err
    assert main(["make-bag", str(tmp_path / "b2"), "--pairs", str(tmp_path)]) == 2
    assert "pairs.json does not exist" in capsys.readouterr().err
