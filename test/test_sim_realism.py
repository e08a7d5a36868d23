"""Opt-in realism of the outdoor simulator: real sensor models, clutter and traffic, mount height and tilt jitter.

The default output must stay byte-identical: the synthetic test sets and the demo are fixed by seed. The hashes
below were taken from the simulator before any realism option existed.
"""
from __future__ import annotations

import argparse
import hashlib
import json

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from flat_ros.commands import simulate
from flat_ros.data.scenes import Traffic, street_loop
from flat_ros.data.sensors import LIDAR_MODELS, lidar_model, make_raycaster
from flat_ros.data.simulator import SENSORS, OutdoorRealism, _OutdoorRig, simulate_drive, simulate_pair
from flat_ros.geometry.transforms import apply_transform, axis_angle_to_matrix, is_rigid, make_transform
from flat_ros.training import samples

REALISTIC = {"sensor": "random", "clutter": True, "height_jitter_m": 0.2, "pitch_jitter_deg": 2.0}


def _digest(*arrays: np.ndarray) -> str:
    digest = hashlib.sha256()
    for array in arrays:
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()[:16]


# Digests under the numpy and scipy of requirements.txt (their random streams and float results may change between
# releases; a new pin means new digests, and new synthetic test sets).
@pytest.mark.parametrize("seed, options, expected", [
    (3, {}, "93d0716725c323a4"),
    (200000, {}, "4081679697191e21"),
    (1000001, {"separation_range_m": (10.0, 60.0)}, "f2d53fb54738606e"),
])
def test_default_pairs_are_byte_identical_to_the_simulator_without_realism(seed, options, expected):
    pair = simulate_pair("outdoor", seed, **options)
    assert _digest(pair.source, pair.target, pair.T_target_source) == expected
    assert "sensor" not in pair.meta and "clutter" not in pair.meta


def test_default_drive_is_byte_identical():
    drive = simulate_drive(5, 3)
    assert _digest(*drive.scans, *drive.poses) == "214cf43434728108"


@pytest.fixture(scope="module")
def realistic_pair():
    return simulate_pair("outdoor", 21, (0.3, 0.9), separation_range_m=(5.0, 30.0), **REALISTIC)


def test_realistic_pairs_are_deterministic_and_differ_from_the_default(realistic_pair):
    again = simulate_pair("outdoor", 21, (0.3, 0.9), separation_range_m=(5.0, 30.0), **REALISTIC)
    assert _digest(again.source, again.target, again.T_target_source) == \
        _digest(realistic_pair.source, realistic_pair.target, realistic_pair.T_target_source)
    default = simulate_pair("outdoor", 21, (0.3, 0.9), separation_range_m=(5.0, 30.0))
    assert not np.array_equal(default.T_target_source, realistic_pair.T_target_source)
    meta = realistic_pair.meta
    assert meta["sensor"] in LIDAR_MODELS and meta["clutter"] is True
    assert abs(meta["mount_height_m"] - lidar_model(meta["sensor"]).mount_height_m) <= 0.2


def test_ground_truth_aligns_tilted_scans_with_traffic(realistic_pair):
    """Pitch and roll jitter are part of the ground truth; traffic moves, but the static street still aligns."""
    T = realistic_pair.T_target_source
    assert is_rigid(T)
    tree = cKDTree(realistic_pair.target)

    raised = realistic_pair.source[realistic_pair.source[:, 2] > -1.0].astype(float)   # ground aligns anyway

    def aligned_share(transform: np.ndarray) -> float:
        return float(np.mean(tree.query(apply_transform(transform, raised))[0] < 0.3))

    residual = tree.query(apply_transform(T, realistic_pair.source.astype(float)))[0]
    assert np.median(residual[residual < 0.6]) < 0.3
    # Turned by 2 degrees of pitch, the scans align worse.
    pitched = make_transform(axis_angle_to_matrix(np.radians([0.0, 2.0, 0.0])), np.zeros(3)) @ T
    assert aligned_share(pitched) < aligned_share(T) - 0.02


def test_a_tilted_scan_lies_on_the_street_under_its_tilted_pose():
    """The tilt drawn for a scan is in the pose the ground truth is made of: the scan, mapped to the world by it,
    lies on the street's surfaces (within the range noise), and mapped by the untilted pose it does not."""
    realism = OutdoorRealism(sensor="vlp16", pitch_jitter_deg=5.0)
    rig = _OutdoorRig(5, realism, None, lambda clutter_rng: street_loop(np.random.default_rng(5)))
    tilted, level = rig.pose(30.0, 0.5), rig.scene.sensor_pose(30.0, 0.5, rig.height)
    assert np.degrees(np.arccos(np.clip(tilted[:3, 2] @ level[:3, 2], -1, 1))) > 0.5
    raycaster = make_raycaster(rig.scene.mesh)
    points = rig.scan(raycaster, tilted, np.random.default_rng(0), None, 0.0).astype(float)
    on_tilted, on_level = (np.median(raycaster.compute_distance(o3d.core.Tensor(
        apply_transform(pose, points).astype(np.float32))).numpy()) for pose in (tilted, level))
    assert on_tilted < 0.05 and on_level > 2 * on_tilted


@pytest.mark.parametrize("name", sorted(LIDAR_MODELS))
def test_sensor_models_have_the_beam_count_and_vertical_field_of_view_of_the_data_sheet(name):
    lidar = lidar_model(name)
    elevation = np.degrees(np.arcsin(lidar._directions[:, 2]))
    beams = {"hdl64e": 64, "os1_64": 64, "os1_64_gen1": 64, "os1_128": 128, "os0_64": 64, "vlp16": 16}[name]
    fov = {"hdl64e": (-24.33, 2.0), "os1_64": (-22.5, 22.5), "os1_64_gen1": (-16.6, 16.6), "os1_128": (-22.5, 22.5),
           "os0_64": (-45.0, 45.0), "vlp16": (-15.0, 15.0)}[name]
    assert len(np.unique(elevation.round(4))) == beams == lidar.beams
    assert elevation.min() == pytest.approx(fov[0], abs=1e-3) and elevation.max() == pytest.approx(fov[1], abs=1e-3)
    if name == "hdl64e":   # two blocks: finer spacing in the upper one
        rings = np.unique(elevation.round(4))
        assert np.diff(rings[rings > -8.4]).mean() < np.diff(rings[rings < -8.7]).mean()


def test_a_wide_sensor_sees_high_elevations_that_the_default_cannot():
    wide = simulate_pair("outdoor", 4, separation_range_m=(5.0, 30.0), sensor="os0_64")
    default = simulate_pair("outdoor", 4, separation_range_m=(5.0, 30.0))
    assert wide.meta["sensor"] == "os0_64"
    for cloud, top in ((wide.source, 45.0), (default.source, 2.0)):
        elevation = np.degrees(np.arcsin(cloud[:, 2] / np.linalg.norm(cloud, axis=1)))
        assert elevation.max() <= top + 0.5
    assert np.degrees(np.arcsin(wide.source[:, 2] / np.linalg.norm(wide.source, axis=1))).max() > 30.0


def test_clutter_adds_to_the_same_street_and_traffic_moves():
    plain = street_loop(np.random.default_rng(7))
    cluttered = street_loop(np.random.default_rng(7), clutter_rng=np.random.default_rng(8))
    plain_vertices = plain.mesh.vertex.positions.numpy()
    cluttered_vertices = cluttered.mesh.vertex.positions.numpy()
    assert len(cluttered_vertices) > len(plain_vertices) + 5000
    assert np.array_equal(cluttered_vertices[:len(plain_vertices)], plain_vertices)
    traffic = Traffic.random(np.random.default_rng(9), plain, around_s=20.0, count=4)
    ends = np.cumsum([16, 16, 8, 8])   # two cars (body and cabin boxes), then two pedestrians (one box each)
    before, after = (np.array([part.mean(axis=0)[:2] for part in
                               np.split(traffic.mesh_at(plain, t).vertex.positions.numpy(), ends[:-1])])
                     for t in (0.0, 1.0))
    moved = np.linalg.norm(after - before, axis=1)
    assert moved == pytest.approx(np.abs(traffic.speed), rel=0.2, abs=0.3)


@pytest.mark.parametrize("options, message", [
    ({"sensor": "hdl65"}, "sensor must be one of"),
    ({"height_jitter_m": -0.1}, "height_jitter_m"),
    ({"pitch_jitter_deg": float("nan")}, "pitch_jitter_deg"),
])
def test_bad_realism_options_are_clear_errors(options, message):
    with pytest.raises(ValueError, match=message):
        simulate_pair("outdoor", 0, **options)


def test_realism_is_outdoor_only_and_excludes_an_explicit_lidar():
    with pytest.raises(ValueError, match="outdoor pairs only"):
        simulate_pair("indoor", 0, clutter=True)
    with pytest.raises(ValueError, match="not both"):
        simulate_pair("outdoor", 0, sensor="vlp16", lidar=lidar_model("vlp16"))


def test_training_config_data_keys_reach_the_simulator():
    data = {"kind": "outdoor", "sensor": "random", "clutter": True, "height_jitter_m": 0.2,
            "separation_range_m": [5, 30]}
    assert samples._simulator_options(data) == {"sensor": "random", "clutter": True, "height_jitter_m": 0.2,
                                                "separation_range_m": (5.0, 30.0)}
    with pytest.raises(ValueError, match="outdoor simulator pairs only"):
        samples._simulator_options({"kind": "indoor", "clutter": True})
    assert "random" in SENSORS


def test_simulate_command_takes_sensor_and_clutter(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    args = parser.parse_args([str(tmp_path), "--kind", "outdoor", "--pairs", "1", "--seed", "30", "--sensor",
                              "vlp16", "--clutter", "--pitch-jitter", "1.0"])
    assert simulate.run(args) == 0
    entry = json.loads((tmp_path / "pairs.json").read_text())[0]
    assert entry["meta"]["sensor"] == "vlp16" and entry["meta"]["clutter"] is True
    with pytest.raises(ValueError, match="outdoor only"):
        simulate.run(parser.parse_args([str(tmp_path), "--kind", "indoor", "--clutter"]))
