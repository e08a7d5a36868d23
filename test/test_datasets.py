"""Data set loaders on tiny directories written here (pairs format, 3DMatch, KITTI) and the augmentations."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from flat_ros.data.augment import INDOOR_AUGMENTATION, OUTDOOR_AUGMENTATION, Augmentation, augmentation_for
from flat_ros.data.datasets import (KittiOdometryDataset, PairsDirDataset, SimulatorDataset, ThreeDMatchDataset,
                                    convert_3dmatch_fragments, read_gt_info, read_gt_log, read_metadata_pickle,
                                    select_kitti_pairs)
from flat_ros.data.pairs_format import read_pairs_dir
from flat_ros.geometry.transforms import (apply_transform, axis_angle_to_matrix, invert_transform, make_transform,
                                          random_rotation)


def _rigid(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    return make_transform(random_rotation(rng), rng.normal(scale=scale, size=3))


def _pair_arrays(seed: int = 0, n: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A source cloud, its exact image under a random T as target, and T."""
    rng = np.random.default_rng(seed)
    source = rng.uniform(-1, 1, (n, 3))
    T = _rigid(rng)
    return source.astype(np.float32), apply_transform(T, source).astype(np.float32), T


def _max_residual(source, target, T) -> float:
    return float(np.abs(apply_transform(np.asarray(T, float), np.asarray(source, float)) - target).max())


# ---------------------------------------------------------------------------------------------------- pairs format

def _write_pairs(directory: Path, T: list | np.ndarray, source_name: str = "clouds/s.npy") -> None:
    source, target, _ = _pair_arrays()
    (directory / "clouds").mkdir(parents=True, exist_ok=True)
    np.save(directory / "clouds" / "s.npy", source)
    np.save(directory / "clouds" / "t.npy", target)
    entry = {"id": "p0", "category": "indoor-test", "source": source_name, "target": "clouds/t.npy",
             "T_target_source": np.asarray(T).tolist(), "note": "kept"}
    (directory / "pairs.json").write_text(json.dumps([entry]))


def test_pairs_dir_dataset_yields_tensors_that_align(tmp_path):
    source, target, T = _pair_arrays()
    _write_pairs(tmp_path, T)
    (record,) = read_pairs_dir(tmp_path)
    assert record.extra == {"note": "kept"} and record.is_indoor
    sample = PairsDirDataset(tmp_path)[0]
    assert set(sample) == {"source", "target", "T_target_source", "id", "category"}
    assert sample["source"].dtype == torch.float32 and sample["T_target_source"].dtype == torch.float64
    assert sample["id"] == "p0" and sample["category"] == "indoor-test"
    assert _max_residual(sample["source"].numpy(), sample["target"].numpy(), sample["T_target_source"].numpy()) < 1e-5


@pytest.mark.parametrize("T, source_name, error, message", [
    (np.eye(4), "clouds/missing.npy", FileNotFoundError, "does not exist"),
    (np.eye(3), "clouds/s.npy", ValueError, "4x4"),
    (2 * np.eye(4), "clouds/s.npy", ValueError, "rigid"),
    ([["a"] * 4] * 4, "clouds/s.npy", ValueError, "4 rows of 4 numbers"),
    (np.eye(4), "clouds/s.xyz", ValueError, "extension"),
])
def test_pairs_dir_errors_name_the_problem(tmp_path, T, source_name, error, message):
    _write_pairs(tmp_path, T, source_name)
    with pytest.raises(error, match=message):
        read_pairs_dir(tmp_path)


def test_pairs_dir_without_pairs_json_or_with_bad_entries(tmp_path):
    with pytest.raises(FileNotFoundError, match="pairs.json"):
        read_pairs_dir(tmp_path)
    (tmp_path / "pairs.json").write_text(json.dumps([{"id": "x"}]))
    with pytest.raises(ValueError, match="missing keys"):
        read_pairs_dir(tmp_path)
    (tmp_path / "pairs.json").write_text("{not json")
    with pytest.raises(ValueError, match="JSON"):
        read_pairs_dir(tmp_path)


def test_real_pairs_directory_reads(real_pairs_dir):
    records = read_pairs_dir(real_pairs_dir)
    assert records and all(r.source.is_file() for r in records)


# ---------------------------------------------------------------------------------------------------- 3DMatch

def _write_3dmatch(root: Path, count: int = 2) -> list[np.ndarray]:
    """GeoTransformer layout: root/data/train/<scene>/cloud_bin_<i>.pth and root/metadata/train.pkl."""
    scene = root / "data" / "train" / "7-scenes-test"
    scene.mkdir(parents=True)
    transforms, metadata = [], []
    for k in range(count):
        source, target, T = _pair_arrays(seed=k)
        torch.save(target, scene / f"cloud_bin_{2 * k}.pth")
        torch.save(source, scene / f"cloud_bin_{2 * k + 1}.pth")
        metadata.append({"pcd0": f"train/7-scenes-test/cloud_bin_{2 * k}.pth",
                         "pcd1": f"train/7-scenes-test/cloud_bin_{2 * k + 1}.pth",
                         "rotation": T[:3, :3], "translation": T[:3, 3], "overlap": np.float64(0.5),
                         "scene_name": "7-scenes-test", "frag_id0": 2 * k, "frag_id1": 2 * k + 1})
        transforms.append(T)
    (root / "metadata").mkdir()
    with open(root / "metadata" / "train.pkl", "wb") as handle:
        pickle.dump(metadata, handle)
    return transforms


def test_3dmatch_needs_trust_for_pth_and_aligns_with_it(tmp_path):
    transforms = _write_3dmatch(tmp_path)
    untrusted = ThreeDMatchDataset(tmp_path, "train")
    assert len(untrusted) == 2
    with pytest.raises(ValueError, match="trusted=True"):
        untrusted[0]
    trusted = ThreeDMatchDataset(tmp_path, "train", trusted=True)
    sample = trusted[1]
    assert sample["id"] == "7-scenes-test/3_2" and sample["category"].startswith("indoor")
    np.testing.assert_allclose(sample["T_target_source"].numpy(), transforms[1])
    assert _max_residual(sample["source"].numpy(), sample["target"].numpy(), transforms[1]) < 1e-5
    # After a one-off conversion the .npy siblings are read without any trust.
    assert convert_3dmatch_fragments(tmp_path, trusted=True) == 4
    again = ThreeDMatchDataset(tmp_path, "train")[1]
    assert torch.equal(again["source"], sample["source"])
    with pytest.raises(ValueError, match="trusted"):
        convert_3dmatch_fragments(tmp_path)


class _Exploit:
    def __reduce__(self):
        return (Path.touch, (Path("/nonexistent-dir/pwned"),))


def test_metadata_pickle_cannot_run_code(tmp_path):
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as handle:
        pickle.dump([{"pcd0": _Exploit()}], handle)
    with pytest.raises(ValueError, match="not allowed"):
        read_metadata_pickle(path)
    with open(path, "wb") as handle:
        pickle.dump([{"pcd0": "a.pth"}], handle)
    with pytest.raises(ValueError, match="lacks keys"):
        read_metadata_pickle(path)


def test_gt_log_and_info(tmp_path):
    T = _rigid(np.random.default_rng(3))
    log = tmp_path / "gt.log"
    log.write_text("0 5 57\n" + "\n".join(" ".join(f"{v:.9f}" for v in row) for row in T) + "\n"
                   "2 4 57\n" + "\n".join(" ".join(str(v) for v in row) for row in np.eye(4)) + "\n")
    entries = read_gt_log(log)
    assert [(e.i, e.j, e.num_fragments) for e in entries] == [(0, 5, 57), (2, 4, 57)]
    np.testing.assert_allclose(entries[0].T_target_source, T, atol=1e-8)
    info = tmp_path / "gt.info"
    info.write_text("0 5 57\n" + "\n".join(" ".join(str(v) for v in row) for row in 3 * np.eye(6)) + "\n")
    np.testing.assert_allclose(read_gt_info(info)[(0, 5)], 3 * np.eye(6))
    log.write_text("0 5 57\n1 0 0 0\n0 1 0 0\n")
    with pytest.raises(ValueError, match="blocks"):
        read_gt_log(log)


# ---------------------------------------------------------------------------------------------------- KITTI

def _write_kitti(root: Path, seq: str = "08", frames: int = 12,
                 step: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sequence driving ``step`` m per frame while turning; scans are a world cloud seen from each LiDAR pose."""
    rng = np.random.default_rng(5)
    world = rng.uniform(-40, 40, (400, 3))
    Tr = make_transform(axis_angle_to_matrix(np.array([-np.pi / 2, 0.0, 0.0])) @
                        axis_angle_to_matrix(np.array([0.0, 0.0, -np.pi / 2])), [0.27, -0.08, -0.06])
    poses = []
    velodyne = root / "sequences" / seq / "velodyne"
    velodyne.mkdir(parents=True)
    for k in range(frames):
        cam = make_transform(axis_angle_to_matrix(np.array([0.0, 0.05 * k, 0.0])), [0.0, 0.0, step * k])
        poses.append(cam)
        scan = apply_transform(invert_transform(cam @ Tr), world)
        records = np.column_stack([scan, rng.uniform(0, 1, len(scan))]).astype(np.float32)
        records.tofile(velodyne / f"{k:06d}.bin")
    (root / "poses").mkdir()
    np.savetxt(root / "poses" / f"{seq}.txt", np.array([p[:3].ravel() for p in poses]))
    (root / "sequences" / seq / "calib.txt").write_text(
        "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12e}" for v in Tr[:3].ravel()) + "\n")
    return world, np.array(poses), Tr


def test_kitti_pairs_are_10m_apart_and_ground_truth_aligns(tmp_path):
    _, poses, Tr = _write_kitti(tmp_path)
    data = KittiOdometryDataset(tmp_path, "test")
    lidar_positions = (poses @ Tr)[:, :3, 3]
    pairs = [(i, j) for _, i, j, _ in data.pairs]
    assert pairs == [(0, 4), (4, 8)]           # 3 m per frame: the first frame 10 m away is 4 frames on
    for i, j in pairs:
        assert np.linalg.norm(lidar_positions[j] - lidar_positions[i]) >= 10.0
        assert np.linalg.norm(lidar_positions[j - 1] - lidar_positions[i]) < 10.0
    sample = data[1]
    assert sample["id"] == "kitti-08-000004-000008" and sample["category"].startswith("outdoor")
    expected = invert_transform(Tr) @ invert_transform(poses[4]) @ poses[8] @ Tr
    np.testing.assert_allclose(sample["T_target_source"].numpy(), expected, atol=1e-9)
    assert _max_residual(sample["source"].numpy(), sample["target"].numpy(), expected) < 1e-3


def test_kitti_icp_refinement_keeps_an_exact_ground_truth(tmp_path):
    _write_kitti(tmp_path)
    data = KittiOdometryDataset(tmp_path, "test", refine_with_icp=True)
    refined = data[0]["T_target_source"].numpy()
    np.testing.assert_allclose(refined, data.pairs[0][3], atol=1e-3)


def test_kitti_split_and_layout_errors(tmp_path):
    _write_kitti(tmp_path)
    with pytest.raises(FileNotFoundError, match="velodyne"):
        KittiOdometryDataset(tmp_path, "train")
    with pytest.raises(ValueError, match="split"):
        KittiOdometryDataset(tmp_path, "holdout")
    (tmp_path / "poses" / "08.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="12 finite numbers"):
        KittiOdometryDataset(tmp_path, "test")


def test_kitti_pair_selection_skips_missing_frames():
    positions = np.column_stack([np.arange(10) * 2.0, np.zeros(10), np.zeros(10)])
    assert select_kitti_pairs(positions, [0, 1, 2, 3, 5, 6, 7, 8, 9], 10.0) == [(0, 5)]
    assert select_kitti_pairs(positions, range(10), 30.0) == []


# ---------------------------------------------------------------------------------------------------- augmentation

@pytest.mark.parametrize("augment", [
    Augmentation(rotate_one=True),
    Augmentation(scale_range=(0.8, 1.2), max_shift=2.0),
    Augmentation(rotate_one=True, scale_range=(0.5, 2.0), max_shift=5.0),
])
def test_augmentation_keeps_the_transform_exact(augment):
    source, target, T = _pair_arrays(seed=4)
    for k in range(4):
        new_source, new_target, new_T = augment(source, target, T, np.random.default_rng(k))
        assert _max_residual(new_source, new_target, new_T) < 1e-5
        assert not np.allclose(new_source, source, atol=1e-3) or not np.allclose(new_target, target, atol=1e-3)


@pytest.mark.parametrize("kind, amplitude", [("indoor", 0.0025), ("outdoor", 0.005)])
def test_paper_augmentations(kind, amplitude):
    augment = augmentation_for(kind)
    assert augment == (INDOOR_AUGMENTATION if kind == "indoor" else OUTDOOR_AUGMENTATION)
    source, target, T = _pair_arrays(seed=6)
    new_source, new_target, new_T = augment(source, target, T, np.random.default_rng(0))
    # Both clouds get independent noise of at most `amplitude` per coordinate; T stays right up to that noise.
    residual = _max_residual(new_source, new_target, new_T)
    assert 0.1 * amplitude < residual <= 2 * amplitude * np.sqrt(3) + 1e-5
    if kind == "outdoor":   # one common scale in [0.8, 1.2]
        extent = np.ptp(new_target, axis=0) / np.ptp(target, axis=0)
        assert np.all((extent > 0.79) & (extent < 1.21)) and np.ptp(extent) < 0.01
    else:                   # one of the clouds turned by a full random rotation
        turned = [not np.allclose(a, b, atol=0.01) for a, b in ((new_source, source), (new_target, target))]
        assert sum(turned) == 1
    with pytest.raises(ValueError, match="kind"):
        augmentation_for("underwater")


def _rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def test_augmentation_rotation_stays_within_its_limit():
    source, target, T = _pair_arrays(seed=7)
    largest = {}
    for limit in (30.0, 180.0):
        augment = augmentation_for("indoor", max_rotation_deg=limit)
        # Whichever cloud is turned by Q, R' R^T is Q or R Q^T R^T: a rotation by the angle of Q.
        largest[limit] = max(_rotation_angle_deg(augment(source, target, T, np.random.default_rng(k))[2][:3, :3]
                                                 @ T[:3, :3].T) for k in range(40))
    assert 10.0 < largest[30.0] <= 30.0 + 1e-6
    assert largest[180.0] > 90.0      # the paper's full rotation does reach large angles


def test_outdoor_yaw_augmentation_turns_about_z_and_tilts_a_little():
    source, target, T = _pair_arrays(seed=8)
    R = T[:3, :3]
    augment = augmentation_for("outdoor", max_yaw_deg=180.0, max_tilt_deg=3.0)
    yaws = []
    for k in range(60):
        new_source, new_target, new_T = augment(source, target, T, np.random.default_rng(k))
        assert _max_residual(new_source, new_target, new_T) < 0.02      # exact up to the 5 mm noise
        # The turn Q of one cloud: R' = Q R (target turned) or R' = R Q^T (source turned). Q keeps z within 3 deg.
        candidates = [new_T[:3, :3] @ R.T, (R.T @ new_T[:3, :3]).T]
        Q = max(candidates, key=lambda M: M[2, 2])
        assert np.degrees(np.arccos(np.clip(Q[2, 2], -1.0, 1.0))) <= 3.0 + 1e-6
        yaws.append(abs(np.degrees(np.arctan2(Q[1, 0], Q[0, 0]))))
    assert max(yaws) > 120.0 and min(yaws) < 30.0    # headings spread over the whole circle
    assert augmentation_for("outdoor") == OUTDOOR_AUGMENTATION     # off unless asked for
    with pytest.raises(ValueError, match="outdoor"):
        augmentation_for("indoor", max_yaw_deg=90.0)


def test_augmentation_rejects_bad_settings():
    with pytest.raises(ValueError, match="max_rotation_deg"):
        Augmentation(rotate_one=True, max_rotation_deg=200.0)
    with pytest.raises(ValueError, match="max_yaw_deg"):
        Augmentation(max_yaw_deg=-5.0)
    with pytest.raises(ValueError, match="scale_range"):
        Augmentation(scale_range=(1.2, 0.8))
    with pytest.raises(ValueError, match="noise_amplitude"):
        Augmentation(noise_amplitude=-1.0)


def test_dataset_augmentation_is_a_function_of_the_index(tmp_path):
    source, target, T = _pair_arrays()
    _write_pairs(tmp_path, T)
    data = PairsDirDataset(tmp_path, augment=INDOOR_AUGMENTATION, seed=9)
    first, again = data[0], data[0]
    assert torch.equal(first["source"], again["source"]) and torch.equal(first["target"], again["target"])
    assert _max_residual(first["source"].numpy(), first["target"].numpy(),
                         first["T_target_source"].numpy()) < 0.01
    other_seed = PairsDirDataset(tmp_path, augment=INDOOR_AUGMENTATION, seed=10)[0]
    assert not torch.equal(first["T_target_source"], other_seed["T_target_source"])
    with pytest.raises(IndexError):
        data[1]


def test_simulator_dataset_makes_pairs_on_the_fly():
    data = SimulatorDataset("outdoor", seeds=[21, 22], overlap_range=(0.3, 0.9), augment=OUTDOOR_AUGMENTATION)
    assert len(data) == 2
    sample = data[0]
    assert sample["id"] == "sim-outdoor-00000021" and sample["category"].startswith("outdoor")
    assert sample["source"].shape[1] == 3 and sample["source"].dtype == torch.float32
    with pytest.raises(ValueError, match="kind"):
        SimulatorDataset("underwater", seeds=[0])
