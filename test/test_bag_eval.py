"""bag-eval on a simulated drive with known poses: recall and errors, outputs, corrupted messages, ground truth
from a file with an extrinsic and from KISS-ICP, two-topic bags, and clear errors for bad bags and topics."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, Writer

from flat_ros.bags.ground_truth import relative_transform
from flat_ros.bags.reader import BagReader, default_typestore
from flat_ros.bags.writer import BagWriter
from flat_ros.cli import main
from flat_ros.bags.sequence_bag import BagLayout, write_sequence_bag
from flat_ros.geometry.transforms import invert_transform, make_transform
from flat_ros.io.files import save_cloud

SCANS = 9
SPACING_M = 2.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 9-scan simulated street drive (16 beams, ~6k points a scan) as a sqlite3 bag with PoseStamped truth."""
    from flat_ros.data.sensors import SpinningLidar
    from flat_ros.data.simulator import simulate_drive

    sim = simulate_drive(5, SCANS, SPACING_M, lidar=SpinningLidar(beams=16, azimuth_steps=512))
    path = tmp_path_factory.mktemp("drive") / "bag"
    stamps = np.round(np.asarray(sim.stamps) * 1e9).astype(np.int64)
    write_sequence_bag(path, sim.scans, stamps, np.stack(sim.poses), BagLayout(), "sqlite3", "test drive")
    return path, sim, stamps


def _eval(bag, out, *extra: str) -> int:
    return main(["bag-eval", str(bag), "--method", "fpfh_ransac", "--preset", "outdoor", "--out", str(out),
                 "--no-progress", *extra])


def test_bag_eval_recovers_the_known_poses(drive, tmp_path, capsys):
    bag, sim, _ = drive
    assert _eval(bag, tmp_path / "out", "--gt-topic", "/ground_truth", "--policy", "consecutive") == 0
    assert "registration recall" in capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["pairs"] == SCANS - 1 and summary["skipped_messages"] == 0
    assert summary["ground_truth"] == "topic /ground_truth" and not summary["pseudo_ground_truth"]
    assert summary["registration_recall"] >= 0.85
    # FPFH + RANSAC without ICP is accurate to about its 0.5 m voxel
    assert summary["rre_deg"]["mean"] < 2.5 and summary["rte_m"]["mean"] < 0.75
    assert sum(b["pairs"] for b in summary["recall_by_distance"]) == SCANS - 1
    assert sum(b["pairs"] for b in summary["recall_by_overlap"]) == SCANS - 1

    records = json.loads((tmp_path / "out" / "pairs.json").read_text())
    with open(tmp_path / "out" / "pairs.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(records) == SCANS - 1
    for row, record in zip(rows, records):
        true = relative_transform(sim.poses[record["target_index"]], sim.poses[record["source_index"]])
        np.testing.assert_allclose(record["T_gt"], true, atol=1e-6)
        assert record["distance_m"] == pytest.approx(np.linalg.norm(true[:3, 3]))
        assert 0.3 < record["overlap"] <= 1.0
        assert row["correct"] == str(record["correct"]) and float(row["rte_m"]) == pytest.approx(record["rte_m"])
        assert record["correct"] == (record["status"] == "ok" and record["rre_deg"] < 5.0 and record["rte_m"] < 2.0)
        assert 0.0 < record["gt_inlier_ratio"] <= 1.0

    for name in ("trajectory.png", "error_histograms.png", "error_vs_distance.png"):
        assert (tmp_path / "out" / name).read_bytes()[:8] == PNG_MAGIC

    with BagReader(summary["output_bag"]) as out_bag:
        skipped: list = []
        counts = {topic: sum(1 for _ in out_bag.messages([topic], skipped)) for topic in out_bag.topics}
        relative = [m.message for m in out_bag.messages(["/bag_eval/relative"], skipped)]
    assert not skipped
    assert counts == {"/bag_eval/correspondences": SCANS - 1, "/bag_eval/estimate": SCANS - 1,
                      "/bag_eval/ground_truth": SCANS, "/bag_eval/relative": SCANS - 1}
    for message, record in zip(relative, records):
        position = message.pose.position
        np.testing.assert_allclose([position.x, position.y, position.z], np.asarray(record["T_est"])[:3, 3],
                                   atol=1e-9)


def _copy_with_a_truncated_cloud(source, target, broken_index: int) -> None:
    """Copy every message of ``source`` to a new bag, truncating the ``broken_index``-th cloud's bytes."""
    store = default_typestore()
    with Reader(source) as reader, Writer(target, version=9) as writer:
        connections = {c.topic: writer.add_connection(c.topic, c.msgtype, typestore=store)
                       for c in reader.connections}
        clouds = 0
        for connection, stamp, raw in reader.messages():
            if connection.msgtype == "sensor_msgs/msg/PointCloud2":
                if clouds == broken_index:
                    raw = raw[: len(raw) // 2]
                clouds += 1
            writer.write(connections[connection.topic], stamp, raw)


def test_a_corrupted_message_is_counted_and_skipped(drive, tmp_path, capsys):
    bag, _, stamps = drive
    _copy_with_a_truncated_cloud(bag, tmp_path / "broken", broken_index=3)
    assert _eval(tmp_path / "broken", tmp_path / "out", "--gt-topic", "/ground_truth", "--policy", "every_k",
                 "--k", "4") == 0
    assert "skipped 1 messages" in capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["skipped_messages"] == 1 and summary["clouds"] == SCANS - 1
    (reason,) = summary["skipped_by_reason"]
    assert reason.startswith("undecodable sensor_msgs/msg/PointCloud2")
    records = json.loads((tmp_path / "out" / "pairs.json").read_text())
    # the 8 surviving clouds keep their order; every_k pairs positions 0 and 4, i.e. the drive's scans 0 and 5
    assert [(r["target_index"], r["source_index"]) for r in records] == [(0, 4)]
    assert (records[0]["target_stamp_ns"], records[0]["source_stamp_ns"]) == (stamps[0], stamps[5])


def test_tum_file_with_an_extrinsic_gives_the_same_ground_truth(drive, tmp_path):
    from scipy.spatial.transform import Rotation

    bag, sim, stamps = drive
    body_T_sensor = make_transform(Rotation.from_euler("z", 90, degrees=True).as_matrix(), np.array([0.3, 0, 1.7]))
    with open(tmp_path / "gt_tum.txt", "w") as handle:
        for stamp, pose in zip(stamps, sim.poses):
            body = pose @ invert_transform(body_T_sensor)
            q = Rotation.from_matrix(body[:3, :3]).as_quat()
            handle.write(" ".join(f"{v:.12f}" for v in [stamp * 1e-9, *body[:3, 3], *q]) + "\n")
    extrinsic = [str(v) for v in body_T_sensor.ravel()]
    assert _eval(bag, tmp_path / "out", "--gt-file", str(tmp_path / "gt_tum.txt"), "--extrinsic", *extrinsic,
                 "--policy", "keyframes", "--keyframe-distance", "7") == 0
    records = json.loads((tmp_path / "out" / "pairs.json").read_text())
    assert [(r["target_index"], r["source_index"]) for r in records] == [(0, 4), (4, 8)]
    for record in records:
        true = relative_transform(sim.poses[record["target_index"]], sim.poses[record["source_index"]])
        np.testing.assert_allclose(record["T_gt"], true, atol=1e-6)


def test_kiss_icp_ground_truth_is_labelled_pseudo(drive, tmp_path, capsys):
    bag, _, _ = drive
    assert _eval(bag, tmp_path / "out", "--gt-kiss-icp", "--kiss-voxel", "0.5", "--policy", "every_k", "--k",
                 "8") == 0
    assert "KISS-ICP odometry (pseudo ground truth)" in capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["pseudo_ground_truth"] and summary["pairs"] == 1


def test_two_topics_from_a_pairs_directory(drive, tmp_path):
    _, sim, _ = drive
    (tmp_path / "pairs" / "clouds").mkdir(parents=True)
    entries = []
    for number, (target, source) in enumerate(((0, 1), (5, 6))):
        save_cloud(tmp_path / "pairs" / "clouds" / f"{number}_t.npy", sim.scans[target])
        save_cloud(tmp_path / "pairs" / "clouds" / f"{number}_s.npy", sim.scans[source])
        entries.append({"id": str(number), "category": "outdoor-sim", "source": f"clouds/{number}_s.npy",
                        "target": f"clouds/{number}_t.npy",
                        "T_target_source": relative_transform(sim.poses[target], sim.poses[source]).tolist()})
    (tmp_path / "pairs" / "pairs.json").write_text(json.dumps(entries))
    assert main(["make-bag", str(tmp_path / "bag"), "--pairs", str(tmp_path / "pairs"), "--topic", "/source"]) == 0
    assert _eval(tmp_path / "bag", tmp_path / "out", "--topic", "/source", "--target-topic", "/target",
                 "--gt-topic", "/ground_truth") == 0
    records = json.loads((tmp_path / "out" / "pairs.json").read_text())
    assert [(r["target_index"], r["source_index"]) for r in records] == [(0, 0), (1, 1)]
    for record, entry in zip(records, entries):
        np.testing.assert_allclose(record["T_gt"], entry["T_target_source"], atol=1e-6)
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["registration_recall"] >= 0.5


def test_bad_bags_give_clear_errors(drive, tmp_path, capsys):
    bag, _, _ = drive
    with BagWriter(tmp_path / "no_clouds") as empty:
        empty.write_pose("/ground_truth", 0, "world", np.eye(4))
    cases = [
        ([str(tmp_path / "no_clouds"), "--gt-topic", "/ground_truth"], "has no sensor_msgs/msg/PointCloud2 topic"),
        ([str(bag), "--topic", "/lidar", "--gt-topic", "/ground_truth"], "topic '/lidar' is not in bag"),
        ([str(bag), "--gt-topic", "/odom"], "topic '/odom' is not in bag"),
        ([str(bag)], "needs ground truth"),
        ([str(tmp_path / "absent"), "--gt-topic", "/ground_truth"], "does not exist"),
        ([str(bag), "--gt-topic", "/ground_truth", "--policy", "every_k", "--k", "20"], "produced no pairs"),
    ]
    for arguments, message in cases:
        assert main(["bag-eval", *arguments, "--method", "fpfh_ransac", "--out", str(tmp_path / "o"),
                     "--no-progress"]) == 2
        assert message in capsys.readouterr().err
