"""Pair mining from posed sequences: candidates, the ICP fit checks and their rejection counts, the pairs format."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flat_ros.bags.ground_truth import read_kitti_poses
from flat_ros.data.datasets import PairsDirDataset
from flat_ros.data.mining import REJECTIONS, FitChecks, candidate_pairs, check_pair, mine_pairs, write_pairs_dir
from flat_ros.data.sensors import SpinningLidar
from flat_ros.data.simulator import simulate_drive
from flat_ros.evaluation.benchmark import load_pairs
from flat_ros.geometry.transforms import invert_transform, rotation_error_deg

REAL_SEQUENCES = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_lidar" / "sequences"


@pytest.fixture(scope="module")
def drive():
    """Ten simulated 32-beam scans 2 m apart with exact poses."""
    return simulate_drive(3, 10, 2.0, lidar=SpinningLidar(beams=32, azimuth_steps=512))


def _accounted(mined) -> None:
    counts = mined.counts()
    assert counts["candidates"] == counts["refined"] + counts["not_refined_over_max_pairs"]
    assert counts["refined"] == counts["kept"] + sum(counts["rejected"].values())
    assert set(counts["rejected"]) == set(REJECTIONS)


def test_exact_poses_give_pairs_that_icp_barely_moves(drive):
    poses = np.stack(drive.poses)
    mined = mine_pairs(drive.scans, poses, None, drive.stamps, (3.0, 12.0), max_pairs=None)
    _accounted(mined)
    assert mined.candidates > 0 and len(mined.pairs) == mined.candidates     # nothing to reject
    for pair in mined.pairs:
        truth = invert_transform(poses[pair.target_index]) @ poses[pair.source_index]
        assert 3.0 <= pair.separation_m <= 12.0
        assert pair.source_index > pair.target_index            # the later scan is the source
        assert np.linalg.norm(pair.T_target_source[:3, 3] - truth[:3, 3]) < 0.3     # ICP on 32-beam scans
        assert rotation_error_deg(pair.T_target_source[:3, :3], truth[:3, :3]) < 1.0
        assert pair.fitness >= 0.3 and pair.translation_constraint >= 0.05


def test_a_pose_corrupted_by_5_m_is_rejected_with_its_reason(drive):
    poses = np.stack(drive.poses)
    T = invert_transform(poses[0]) @ poses[4]
    along, across = T.copy(), T.copy()
    along[:3, 3] += [5.0, 0.0, 0.0]
    across[:3, 3] += [0.0, 5.0, 0.0]
    assert check_pair(drive.scans[4], drive.scans[0], along, FitChecks())[0] == "large_correction"
    assert check_pair(drive.scans[4], drive.scans[0], across, FitChecks())[0] == "low_fitness"
    assert check_pair(drive.scans[4], drive.scans[0], T, FitChecks())[0] == ""
    corrupted = poses.copy()
    corrupted[5, :3, 3] += 5.0 * corrupted[5, :3, 1]          # scan 5 put 5 m to the side
    mined = mine_pairs(drive.scans, corrupted, None, drive.stamps, (3.0, 12.0), max_pairs=None)
    _accounted(mined)
    assert all(5 not in (p.source_index, p.target_index) for p in mined.pairs)
    involving = [c for c in candidate_pairs(corrupted[:, :3, 3], np.asarray(drive.stamps), np.arange(10), (3.0, 12.0),
                                            30.0) if 5 in c[:2]]
    assert sum(mined.rejected.values()) == len(involving) > 0


def test_a_single_plane_is_rejected_as_degenerate():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(-20, 20, 0.2), np.arange(-20, 20, 0.2)), -1).reshape(-1, 2)
    plane = np.column_stack([grid, rng.normal(0.0, 0.005, len(grid))])
    reason, measured = check_pair(plane, plane + [0.1, 0.0, 0.0], np.eye(4), FitChecks())
    assert reason == "degenerate" and measured["translation_constraint"] < 0.05


def test_candidates_are_separations_and_revisits():
    # a loop of 1 m steps, one per second: scan 0 and scan 60 are close again after a minute
    angles = np.linspace(0.0, 2.0 * np.pi, 61)[:-1]
    positions = np.column_stack([10.0 * np.cos(angles), 10.0 * np.sin(angles), np.zeros(60)])
    stamps = np.arange(60, dtype=float)
    found = candidate_pairs(positions, stamps, np.arange(60), (5.0, 8.0), revisit_min_gap_s=40.0)
    for source, target, revisit in found:
        distance = np.linalg.norm(positions[source] - positions[target])
        assert stamps[source] > stamps[target] and distance <= 8.0
        assert revisit == (stamps[source] - stamps[target] >= 40.0)
        assert revisit or distance >= 5.0
    assert (59, 0, True) in found                             # 1 m apart, 59 s later: a revisit below 5 m
    assert (1, 0, False) not in found                         # 1 m apart, 1 s later: too close


def test_the_pair_cap_draws_from_every_separation_bin(drive):
    mined = mine_pairs(drive.scans, np.stack(drive.poses), None, drive.stamps, (2.0, 18.0), max_pairs=5, seed=4)
    _accounted(mined)
    assert mined.refined == 5 and mined.not_refined == mined.candidates - 5
    assert max(p.separation_m for p in mined.pairs) - min(p.separation_m for p in mined.pairs) > 6.0


def test_written_pairs_read_back_by_the_dataset_and_the_benchmark(drive, tmp_path):
    poses = np.stack(drive.poses)
    mined = mine_pairs(drive.scans, poses, range(6), drive.stamps, (3.0, 12.0), max_pairs=3)
    count = write_pairs_dir(tmp_path / "pairs", [("drive", drive.scans, mined)], "outdoor-mined")
    assert count == len(mined.pairs) == 3
    records = load_pairs(tmp_path / "pairs")
    dataset = PairsDirDataset(tmp_path / "pairs")
    for record, pair, sample in zip(records, mined.pairs, dataset):
        np.testing.assert_allclose(record.T_target_source, pair.T_target_source)
        np.testing.assert_allclose(sample["source"].numpy(), drive.scans[pair.source_index], atol=1e-6)
        assert sample["category"] == "outdoor-mined"
    entry = json.loads((tmp_path / "pairs" / "pairs.json").read_text())[0]
    assert {"separation_m", "revisit", "icp_fitness", "icp_move_m", "translation_constraint"} <= set(entry)
    with pytest.raises(ValueError, match="already exists"):
        write_pairs_dir(tmp_path / "pairs", [("drive", drive.scans, mined)])


def test_bad_inputs_are_named(drive):
    poses = np.stack(drive.poses)
    with pytest.raises(ValueError, match="one 4x4 pose per scan"):
        mine_pairs(drive.scans, poses[:5])
    bent = poses.copy()
    bent[2, :3, :3] *= 1.5
    with pytest.raises(ValueError, match="scan 2"):
        mine_pairs(drive.scans, bent)
    with pytest.raises(ValueError, match="0..9"):
        mine_pairs(drive.scans, poses, [3, 12])
    with pytest.raises(ValueError, match="no finite point"):
        mine_pairs([np.full((5, 3), np.nan)] * 10, poses, separation_m=(0.0, 50.0))
    with pytest.raises(ValueError, match="separation"):
        mine_pairs(drive.scans, poses, separation_m=(10.0, 5.0))
    with pytest.raises(ValueError, match="min_fitness"):
        FitChecks(min_fitness=1.5)


def test_real_train_range_yields_refined_pairs():
    sequence = REAL_SEQUENCES / "balm_realworld"
    if not (sequence / "poses.txt").is_file():
        pytest.skip("../shared/data/real_lidar is not present")
    scans = sorted((sequence / "scans").glob("*.npy"))
    poses = read_kitti_poses(sequence / "poses.txt")
    mined = mine_pairs(scans, poses, range(0, 124), np.loadtxt(sequence / "times.txt"), max_pairs=6, seed=1)
    _accounted(mined)
    assert mined.pairs and all(p.move_m < 1.0 and p.move_deg < 3.0 for p in mined.pairs)
    assert all(p.source_index <= 123 and p.target_index <= 123 for p in mined.pairs)     # train scans only
