"""``flat-ros adapt`` end to end on small simulated recordings (a scan directory posed by KISS-ICP and a bag with a
pose topic), its hold-out split, its mixed training stream, and ``make-bag --scans``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from flat_ros.bags.reader import BagReader
from flat_ros.bags.ground_truth import trajectory_from_bag
from flat_ros.cli import main
from flat_ros.config import load_config
from flat_ros.data.sensors import SpinningLidar
from flat_ros.data.sequences import ScanSequence, load_sequence, parse_index_ranges
from flat_ros.data.simulator import simulate_drive
from flat_ros.io.files import save_cloud
from flat_ros.model.checkpoint import architecture, read_metadata
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.training.adaptation import split_holdout
from flat_ros.training.samples import build_pair_dataset

SUMMARY_KEYS = {"pairs", "recall", "rre_deg", "rte_m", "median_seconds"}


def _scan_directory(root, seed: int, count: int, with_poses: bool):
    """A real_lidar-like recording: scans/NNNNNN.npy (+ poses.txt, KITTI rows) and times.txt."""
    drive = simulate_drive(seed, count, 2.0, lidar=SpinningLidar(beams=32, azimuth_steps=512))
    (root / "scans").mkdir(parents=True)
    for k, scan in enumerate(drive.scans):
        save_cloud(root / "scans" / f"{k:06d}.npy", scan.astype(np.float32))
    np.savetxt(root / "times.txt", np.asarray(drive.stamps) + 100.0)
    if with_poses:
        np.savetxt(root / "poses.txt", np.stack(drive.poses)[:, :3, :].reshape(len(drive.poses), 12))
    return drive


def test_make_bag_from_a_scan_directory_keeps_clouds_stamps_and_poses(tmp_path, capsys):
    drive = _scan_directory(tmp_path / "rec", 5, 6, with_poses=True)
    assert main(["make-bag", str(tmp_path / "bag"), "--scans", str(tmp_path / "rec"), "--storage", "mcap"]) == 0
    with BagReader(tmp_path / "bag") as bag:
        clouds = bag.read_clouds("/points")
        trajectory = trajectory_from_bag(bag, "/ground_truth")
    assert len(clouds.frames) == 6
    np.testing.assert_allclose(clouds.frames[3].points, drive.scans[3], atol=1e-5)
    np.testing.assert_allclose(clouds.stamps_ns * 1e-9, np.asarray(drive.stamps) + 100.0, atol=1e-6)
    np.testing.assert_allclose(trajectory.poses, np.stack(drive.poses), atol=1e-6)
    (tmp_path / "rec" / "poses.txt").unlink()
    assert main(["make-bag", str(tmp_path / "bag2"), "--scans", str(tmp_path / "rec")]) == 0
    assert "clouds only" in capsys.readouterr().out
    assert main(["make-bag", str(tmp_path / "bag3"), "--scans", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_holdout_is_the_end_by_time_and_far_from_training_scans():
    positions = np.column_stack([np.arange(50.0), np.zeros(50), np.zeros(50)])     # a straight 1 m-step drive
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, :3, 3] = positions
    sequence = ScanSequence("line", [np.zeros((1, 3), np.float32)] * 50, np.arange(50) * 10**9, poses,
                            indices=np.arange(100, 150))
    split = split_holdout(sequence, 0.2, 4.0)
    assert split.train == list(range(100, 140))                # t <= 0.8 * 49 s trains
    assert split.holdout == list(range(144, 150))              # 140..143 lie within 4 m of scan 139
    assert split.dropped_near_train == 4
    assert parse_index_ranges("0-3,7,9-10") == [0, 1, 2, 3, 7, 9, 10]
    with pytest.raises(ValueError, match="N-M"):
        parse_index_ranges("0-3,x")


def test_mixed_stream_interleaves_simulator_pairs(tmp_path):
    _scan_directory(tmp_path / "rec", 6, 8, with_poses=True)
    sequence = load_sequence(tmp_path / "rec")
    from flat_ros.data.mining import mine_pairs, write_pairs_dir
    mined = mine_pairs(sequence.scans, sequence.poses, None, sequence.stamps_s, (3.0, 12.0), max_pairs=2)
    write_pairs_dir(tmp_path / "pairs" / "train", [("rec", sequence.scans, mined)], "outdoor-adapt")
    train_cfg = {"seed": 0, "optim": {"epochs": 1, "steps_per_epoch": 4},
                 "data": {"source": "pairs", "data_dir": str(tmp_path / "pairs"), "kind": "outdoor",
                          "sim_ratio": 0.5, "train_seed_start": 200000, "overlap_range": [0.3, 0.9],
                          "val_pairs": 1}}
    stream = build_pair_dataset(load_config("outdoor"), train_cfg, "train")
    categories = [stream.raw(k)["category"] for k in range(4)]
    assert categories[0::2] == ["outdoor-adapt"] * 2 and all(c != "outdoor-adapt" for c in categories[1::2])
    with pytest.raises(ValueError, match="sim_ratio"):
        build_pair_dataset(load_config("outdoor"), {**train_cfg, "data": {**train_cfg["data"], "sim_ratio": 1.0}},
                           "train")


def test_adapt_end_to_end_from_a_scan_directory_and_a_bag(tmp_path, capsys):
    _scan_directory(tmp_path / "dir_rec", 11, 24, with_poses=False)              # posed by KISS-ICP
    bag_source = tmp_path / "bag_src"
    _scan_directory(bag_source, 12, 24, with_poses=True)
    assert main(["make-bag", str(tmp_path / "bag_rec"), "--scans", str(bag_source), "--storage", "mcap"]) == 0
    out = tmp_path / "out"
    command = ["adapt", str(tmp_path / "dir_rec"), str(tmp_path / "bag_rec"), "--pose-topic", "/ground_truth",
               "--indices", "-", "0-21", "--preset", "outdoor", "--out", str(out), "--separation", "4", "15",
               "--holdout", "0.3", "--holdout-radius", "3", "--max-pairs", "4", "--max-holdout-pairs", "1",
               "--device", "cpu", "--num-workers", "0"]
    assert main(command + ["--steps", "2"]) == 0
    report = json.loads((out / "report.json").read_text())
    for key in ("before", "after", "before_network", "after_network", "fpfh_ransac"):
        assert SUMMARY_KEYS <= set(report[key]) and report[key]["pairs"] == report["data"]["holdout_pairs"]
    first, second = report["data"]["sequences"]
    assert first["pose_source"].startswith("KISS-ICP") and first["pseudo_poses"] and first["scans"] == 24
    assert second["pose_source"] == "topic /ground_truth" and second["scans"] == 22
    for sequence in (first, second):
        for part in ("train_pairs", "holdout_pairs"):
            counts = sequence[part]
            assert counts["candidates"] == counts["refined"] + counts["not_refined_over_max_pairs"]
            assert counts["refined"] == counts["kept"] + sum(counts["rejected"].values())
    listed = json.loads((out / "pairs" / "train" / "pairs.json").read_text())
    assert len(listed) == report["data"]["train_pairs"] == sum(s["train_pairs"]["kept"] for s in (first, second))
    held = json.loads((out / "pairs" / "val" / "pairs.json").read_text())
    train_scans = {(p["sequence"], p[k]) for p in listed for k in ("source_index", "target_index")}
    assert not train_scans & {(p["sequence"], p[k]) for p in held for k in ("source_index", "target_index")}
    assert report["training"]["steps"] == 2 and report["training"]["augmentation"]["augment_yaw_deg"] == 0
    markdown = (out / "report.md").read_text()
    assert "FLAT before" in markdown and "FLAT after" in markdown and "FPFH + RANSAC" in markdown
    assert "FLAT after, network alone (search off)" in markdown
    assert read_metadata(out / "weights.safetensors")["architecture"] == architecture(load_config("outdoor"))
    registrar = FlatRegistrar(preset="outdoor", weights=out / "weights.safetensors", device="cpu")
    assert registrar.trained and str(registrar.weights_path).endswith("weights.safetensors")
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert set(json.loads(last)) == {"before", "after", "before_network", "after_network", "fpfh_ransac"}

    assert main(command + ["--steps", "3"]) == 2                      # never over a finished run unasked
    assert "--resume" in capsys.readouterr().err
    assert main(command + ["--steps", "3", "--resume"]) == 0          # one more step on the same pairs
    resumed = json.loads((out / "report.json").read_text())
    assert resumed["training"]["steps"] == 3 and resumed["data"] == report["data"]


def test_adapt_refuses_bad_arguments(tmp_path, capsys):
    _scan_directory(tmp_path / "rec", 7, 4, with_poses=True)
    assert main(["adapt", str(tmp_path / "rec"), "--out", str(tmp_path / "o"), "--indices", "0-1", "2-3"]) == 2
    assert "one value per source" in capsys.readouterr().err
    assert main(["adapt", str(tmp_path / "rec"), "--out", str(tmp_path / "o"), "--holdout", "1.5"]) == 2
    assert "--holdout" in capsys.readouterr().err
    assert main(["adapt", str(tmp_path / "rec"), "--out", str(tmp_path / "o"), "--indices", "0-9"]) == 2
    assert "no scan numbered 4" in capsys.readouterr().err
    assert main(["adapt", str(tmp_path / "rec"), "--out", str(tmp_path / "o"), "--steps", "1"]) == 2
    assert "no training pair" in capsys.readouterr().err              # 4 scans 2 m apart, 5-30 m asked for
