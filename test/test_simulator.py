"""The sensor simulator: determinism, ground truth that aligns the clouds, measured overlap, LiDAR geometry, drives."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from flat_ros.commands import simulate
from flat_ros.data.pairs_format import read_pairs_dir
from flat_ros.data.scenes import MeshBuilder, room_structure, indoor_room
from flat_ros.data.sensors import SpinningLidar, make_raycaster
from flat_ros.data.simulator import (FRAGMENT_NORMAL_RADIUS, INDOOR_VOXEL, MIN_FRAGMENT_POINTS,
                                     MIN_TRANSLATION_CONSTRAINT, OUTDOOR_VOXEL, simulate_drive, simulate_pair,
                                     write_pairs_dir)
from flat_ros.geometry.overlap import overlap_ratio
from flat_ros.geometry.preprocess import grid_subsample
from flat_ros.geometry.registrability import translation_constraint
from flat_ros.geometry.transforms import (apply_transform, axis_angle_to_matrix, invert_transform, is_rigid,
                                          make_transform)

LO_RANGE = (0.1, 0.3)


@pytest.fixture(scope="module")
def indoor_pair():
    return simulate_pair("indoor", 11, LO_RANGE)


@pytest.fixture(scope="module")
def outdoor_pair():
    return simulate_pair("outdoor", 11, LO_RANGE, separation_range_m=(10.0, 60.0))


def _residuals(source: np.ndarray, target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Distance from each moved source point to its nearest target point."""
    return cKDTree(target).query(apply_transform(T, source.astype(float)))[0]


def test_same_seed_same_pair_other_seed_other_pair(indoor_pair):
    again = simulate_pair("indoor", 11, LO_RANGE)
    np.testing.assert_array_equal(again.source, indoor_pair.source)
    np.testing.assert_array_equal(again.target, indoor_pair.target)
    np.testing.assert_array_equal(again.T_target_source, indoor_pair.T_target_source)
    other = simulate_pair("indoor", 12, LO_RANGE)
    assert other.source.shape != indoor_pair.source.shape or not np.array_equal(other.source, indoor_pair.source)


@pytest.mark.parametrize("name, voxel", [("indoor_pair", INDOOR_VOXEL), ("outdoor_pair", OUTDOOR_VOXEL)])
def test_overlap_is_measured_and_in_the_low_overlap_band(request, name, voxel):
    pair = request.getfixturevalue(name)
    assert pair.source.dtype == np.float32 and pair.target.dtype == np.float32
    assert pair.source.shape[1] == 3 and pair.target.shape[1] == 3 and len(pair.source) > 1000
    assert is_rigid(pair.T_target_source)
    assert LO_RANGE[0] <= pair.overlap <= LO_RANGE[1]
    source, target = pair.source, pair.target
    if name == "outdoor_pair":   # LiDAR overlap is measured on voxelised scans
        source, target = grid_subsample(source, voxel), grid_subsample(target, voxel)
    assert overlap_ratio(source, target, pair.T_target_source, 2 * voxel) == pytest.approx(pair.overlap)


@pytest.mark.parametrize("name, tight", [("indoor_pair", 0.02), ("outdoor_pair", 0.3)])
def test_ground_truth_aligns_clouds_given_in_their_own_frames(request, name, tight):
    pair = request.getfixturevalue(name)
    T = pair.T_target_source
    radius = 2 * (INDOOR_VOXEL if name == "indoor_pair" else OUTDOOR_VOXEL)
    residual = _residuals(pair.source, pair.target, T)
    on_overlap = residual[residual < radius]
    # On the overlap the aligned points sit on the target surface (sensor noise and sampling only) ...
    assert np.median(on_overlap) < tight
    # ... and a slightly wrong transform, or none, is clearly worse: the clouds are not in a common frame.
    nudged = make_transform(axis_angle_to_matrix(np.radians([0.0, 0.0, 3.0])), [0.2, 0.0, 0.0]) @ T
    assert np.mean(_residuals(pair.source, pair.target, nudged) < radius) < 0.7 * np.mean(residual < radius)
    assert np.linalg.norm(T[:3, 3]) > 0.3
    # (LiDAR ground points match the other scan's ground even unaligned, so compare off-ground points there.)
    raised = pair.source[:, 2] > -1.0 if name == "outdoor_pair" else np.ones(len(pair.source), bool)
    unaligned = _residuals(pair.source[raised], pair.target, np.eye(4))
    assert np.mean(unaligned < radius) < 0.7 * np.mean(residual[raised] < radius)


def test_outdoor_pairs_follow_the_kitti_separation(outdoor_pair):
    assert outdoor_pair.category.startswith("outdoor")
    assert np.linalg.norm(outdoor_pair.T_target_source[:3, 3]) >= 10.0
    assert outdoor_pair.meta["separation_m"] >= 10.0


def test_pairs_spread_over_a_wide_overlap_range():
    overlaps = [simulate_pair("indoor", seed, (0.1, 0.9)).overlap for seed in range(3)]
    assert all(0.1 <= o <= 0.9 for o in overlaps)
    assert max(overlaps) - min(overlaps) > 0.1


def test_indoor_fragments_are_registrable_like_3dmatch_fragments(indoor_pair):
    # no single wall patch or floor-and-wall crease: enough surface and normals in three directions
    for cloud in (indoor_pair.source, indoor_pair.target):
        assert len(cloud) >= MIN_FRAGMENT_POINTS
        assert translation_constraint(cloud, FRAGMENT_NORMAL_RADIUS) >= MIN_TRANSLATION_CONSTRAINT


def _ground_and_walls() -> MeshBuilder:
    """Flat ground at z = 0 inside a 60 m square of 20 m walls: every beam of a scanner at the centre hits."""
    builder = MeshBuilder()
    builder.box((200.0, 200.0, 1.0), np.array([0.0, 0.0, -0.5]), solid=False)
    for yaw in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2):
        centre = 30.0 * np.array([np.cos(yaw), np.sin(yaw), 0.0]) + [0.0, 0.0, 10.0]
        builder.box((1.0, 62.0, 20.0), centre, yaw, solid=False)
    return builder


def test_lidar_beams_ring_and_self_occlusion():
    lidar = SpinningLidar(azimuth_steps=720, dropout=0.0)
    raycaster = make_raycaster(_ground_and_walls().build())
    pose = make_transform(np.eye(3), [0.0, 0.0, 1.73])
    scan = lidar.scan(raycaster, pose, np.random.default_rng(0))
    horizontal = np.linalg.norm(scan[:, :2], axis=1)
    elevation = np.degrees(np.arctan2(scan[:, 2], horizontal))
    assert elevation.min() == pytest.approx(-24.8, abs=0.05)
    assert elevation.max() == pytest.approx(2.0, abs=0.05)
    assert len(np.unique(np.round(elevation, 2))) == 64
    # The lowest beam reaches the ground at 1.73 / tan(24.8 deg) = 3.75 m: nothing closer exists (the ring) ...
    assert horizontal.min() > 3.6
    azimuth = np.degrees(np.arctan2(scan[:, 1], scan[:, 0]))
    side = horizontal[np.abs(np.abs(azimuth) - 90.0) < 5.0].min()
    ahead = horizontal[np.abs(azimuth) < 5.0].min()
    behind = horizontal[np.abs(azimuth) > 175.0].min()
    assert side == pytest.approx(3.75, abs=0.15)
    # ... and the vehicle's bonnet and boot shadow the ground further out ahead of and behind the sensor.
    assert ahead > side + 0.5 and behind > ahead
    # Range noise moves points along their rays only (2 cm): ground points stay within a few cm of z = 0.
    ground = scan[(scan[:, 2] < -1.0) & (horizontal < 29.0)]
    assert np.abs(ground[:, 2] + 1.73).max() < 0.1


def test_drive_is_a_loop_with_consistent_poses_and_scans():
    lidar = SpinningLidar(azimuth_steps=360)
    drive = simulate_drive(3, num_scans=24, spacing_m=4.0, speed_mps=8.0, lidar=lidar)
    assert len(drive.scans) == len(drive.poses) == len(drive.stamps) == 24
    assert drive.meta["closes_loop"]
    np.testing.assert_allclose(np.diff(drive.stamps), 0.5)
    positions = np.array([pose[:3, 3] for pose in drive.poses])
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert np.all((steps > 3.4) & (steps < 4.6))   # 4 m along the road; lane wobble and curves bend it
    assert all(is_rigid(pose) for pose in drive.poses)
    # The drive comes back to where it started: a late scan lies within 10 m of the first (a loop closure).
    assert np.linalg.norm(positions[18:] - positions[0], axis=1).min() < 10.0
    # Scans are in the sensor frame: world_T_sensor of consecutive scans aligns them.
    first, second = drive.scans[0], drive.scans[1]
    assert first.dtype == np.float32 and first.shape[1] == 3
    T = invert_transform(drive.poses[0]) @ drive.poses[1]
    aligned = _residuals(grid_subsample(second, 0.3), first, T)
    unaligned = _residuals(grid_subsample(second, 0.3), first, np.eye(4))
    assert np.median(aligned) < 0.25 and np.median(unaligned) > 2 * np.median(aligned)


def test_write_pairs_dir_round_trip(tmp_path, indoor_pair):
    path = write_pairs_dir(tmp_path / "pairs", [indoor_pair])
    entries = json.loads(path.read_text())
    assert entries[0]["overlap"] == pytest.approx(indoor_pair.overlap)
    (record,) = read_pairs_dir(tmp_path / "pairs")
    assert record.id == indoor_pair.id and record.is_indoor
    np.testing.assert_allclose(record.T_target_source, indoor_pair.T_target_source)
    source, target = record.load()
    np.testing.assert_array_equal(source, indoor_pair.source)
    np.testing.assert_array_equal(target, indoor_pair.target)


def test_simulate_command_writes_pairs(tmp_path, capsys):
    out = tmp_path / "sim"
    parser = argparse.ArgumentParser(prog=simulate.NAME)
    simulate.add_arguments(parser)
    args = parser.parse_args([str(out), "--kind", "indoor", "--pairs", "2", "--seed", "40", "--overlap", "0.3", "0.9"])
    assert simulate.run(args) == 0
    records = read_pairs_dir(out)
    assert [r.id for r in records] == ["sim-indoor-00000040", "sim-indoor-00000041"]
    assert "pairs/s" in capsys.readouterr().out


@pytest.mark.parametrize("call, message", [
    (lambda: simulate_pair("underwater", 0), "kind"),
    (lambda: simulate_pair("indoor", 0, (0.5, 0.2)), "overlap_range"),
    (lambda: simulate_pair("indoor", -1), "seed"),
    (lambda: simulate_pair("outdoor", 0, separation_range_m=(20.0, 10.0)), "separation_range_m"),
    (lambda: simulate_drive(0, 0), "num_scans"),
    (lambda: simulate_drive(0, 5, spacing_m=-1.0), "spacing_m"),
    (lambda: SpinningLidar(elevation_min_deg=5.0, elevation_max_deg=-5.0), "elevation"),
    (lambda: overlap_ratio(np.zeros((3, 2)), np.zeros((3, 3)), np.eye(4), 0.1), "shape"),
    (lambda: overlap_ratio(np.zeros((3, 3)), np.zeros((3, 3)), 2 * np.eye(4), 0.1), "rigid"),
])
def test_bad_arguments_are_clear_errors(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_rooms_break_the_symmetry_of_a_box():
    """Corner blocks fill a corner (touching its two walls, floor and ceiling, inside the room), pillars stand
    against a wall from floor to ceiling, and both are obstacles no camera is placed in; most rooms get one."""
    size = np.array([6.0, 4.0, 2.8])
    counted = {"blocks": 0, "pillars": 0}
    for seed in range(30):
        builder = MeshBuilder()
        built = room_structure(builder, np.random.default_rng(seed), size)
        boxes = builder.obstacle_boxes()
        assert len(boxes) == (built["corner_block"] is not None) + built["pillars"]
        for lo, hi in boxes:
            assert np.all(lo >= -1e-6) and np.all(hi <= size + 1e-6)   # inside the room
            assert lo[2] == pytest.approx(0.0, abs=1e-6) and hi[2] == pytest.approx(size[2], abs=1e-6)
            touches = np.isclose(lo[:2], 0.0, atol=1e-6) | np.isclose(hi[:2], size[:2], atol=1e-6)
            assert touches.any()                                      # against a wall
        if built["corner_block"] is not None:
            lo, hi = boxes[0]
            touches = np.isclose(lo[:2], 0.0, atol=1e-6) | np.isclose(hi[:2], size[:2], atol=1e-6)
            assert touches.all()                                      # in a corner: two walls
            counted["blocks"] += 1
        counted["pillars"] += built["pillars"]
    assert 10 <= counted["blocks"] <= 26 and counted["pillars"] >= 20
    room = indoor_room(np.random.default_rng(0))
    assert room.meta["corner_block"] is not None or room.meta["pillars"] > 0
    for lo, hi in room.obstacles:
        assert not room.is_free((lo + hi) / 2)
