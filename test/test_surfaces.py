"""Steep-surface selection (flat_ros.geometry.surfaces) and what it changes in the outdoor fit: the ground's
sensor-fixed rings stop making "no motion" fit as well as the truth."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flat_ros.data.mining import mine_pairs
from flat_ros.geometry.surfaces import steep_surface_mask, steep_surface_points
from flat_ros.registration.calibration_fit import _read_poses, _train_indices
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.registration.heading_search import FitScorer, HeadingSearch

MULRAN_TRAIN = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_lidar" / "sequences" / \
    "mulran_riverside02_a"


def _plane(normal: np.ndarray, count: int, rng: np.random.Generator, offset: np.ndarray) -> np.ndarray:
    """``count`` points spread over a 10 m square of the plane through ``offset`` with this normal."""
    normal = normal / np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-5.0, 5.0, (2, count))
    return offset + a[:, None] * u + b[:, None] * v


def test_walls_are_steep_and_ground_is_not():
    rng = np.random.default_rng(0)
    ground = _plane(np.array([0.0, 0.0, 1.0]), 2000, rng, np.zeros(3))
    wall = _plane(np.array([0.0, 1.0, 0.0]), 2000, rng, np.array([0.0, 8.0, 2.0]))
    gentle = _plane(np.array([0.0, np.sin(np.radians(30)), np.cos(np.radians(30))]), 2000, rng, np.array([30.0, 0, 0]))
    steep = _plane(np.array([0.0, np.sin(np.radians(60)), np.cos(np.radians(60))]), 2000, rng, np.array([60.0, 0, 0]))
    mask = steep_surface_mask(np.concatenate([ground, wall, gentle, steep]), radius=1.5)
    ground_m, wall_m, gentle_m, steep_m = mask.reshape(4, 2000)
    assert ground_m.mean() < 0.02 and gentle_m.mean() < 0.02
    assert wall_m.mean() > 0.98 and steep_m.mean() > 0.98


def test_open_ground_keeps_every_point_and_bad_radius_is_refused():
    rng = np.random.default_rng(1)
    ground = _plane(np.array([0.0, 0.0, 1.0]), 3000, rng, np.zeros(3))
    assert len(steep_surface_points(ground, 1.5)) == len(ground)
    assert steep_surface_mask(np.zeros((0, 3)), 1.5).shape == (0,)
    with pytest.raises(ValueError, match="radius must be > 0"):
        steep_surface_mask(ground, 0.0)


def test_the_outdoor_preset_fits_on_steep_surfaces_and_the_key_is_checked():
    registrar = FlatRegistrar("outdoor", use_calibration=False)
    assert registrar.heading_search.steep_surfaces
    assert not FlatRegistrar("indoor", use_calibration=False).heading_search.steep_surfaces
    rng = np.random.default_rng(2)
    scene = np.concatenate([_plane(np.array([0.0, 0.0, 1.0]), 3000, rng, np.zeros(3)),
                            _plane(np.array([1.0, 0.0, 0.0]), 1000, rng, np.array([6.0, 0.0, 2.0]))])
    assert len(registrar._fit_points(scene)) < 0.5 * len(scene)
    with pytest.raises(ValueError, match="steep_surfaces must be true or false"):
        HeadingSearch.from_config({"heading_search": {"steep_surfaces": "yes"}})


def test_on_real_scans_the_steep_fit_tells_the_truth_from_no_motion():
    """Pairs mined 8-19 m apart from the train range of a real MulRan drive (a riverside road): at the outdoor
    preset's voxel and fit radius, the truth fits the steep-surface points far better than no motion does, and by a
    wider margin than on all points."""
    if not MULRAN_TRAIN.is_dir():
        pytest.skip("../shared/data/real_lidar is not present")
    meta = json.loads((MULRAN_TRAIN / "meta.json").read_text(encoding="utf-8"))
    scans = sorted((MULRAN_TRAIN / "scans").glob("*.npy"))
    mined = mine_pairs([str(p) for p in scans], _read_poses(MULRAN_TRAIN / "poses.txt"), _train_indices(meta),
                       None, separation_m=(8.0, 19.0), max_pairs=8, seed=1)
    assert len(mined.pairs) >= 6
    registrar = FlatRegistrar("outdoor", use_calibration=False)
    voxel = float(registrar.cfg["preprocessing"]["voxel_size"])
    steep_margins, all_margins = [], []
    for pair in mined.pairs:
        source, target = (registrar._prepare(np.load(scans[k]), "scan", [])
                          for k in (pair.source_index, pair.target_index))
        for margins, view in ((steep_margins, registrar._fit_points), (all_margins, lambda cloud: cloud)):
            scorer = FitScorer(view(source), view(target), 0.5 * voxel)
            margins.append(scorer.fit(pair.T_target_source) - scorer.fit(np.eye(4)))
    assert min(steep_margins) > 0.05
    assert np.mean(steep_margins) > np.mean(all_margins) + 0.05


def test_a_calibration_fitted_on_other_fit_points_is_flagged():
    """The shipped outdoor calibration was fitted on steep-surface fits: counting all points instead says its
    p_correct may be off, and the matching preset says nothing."""
    assert FlatRegistrar("outdoor").calibration_warning == ""
    mismatched = FlatRegistrar("outdoor", overrides={"heading_search": {"steep_surfaces": False}})
    assert "counted steep-surface points" in mismatched.calibration_warning
    assert "refit with flat-ros calibrate" in mismatched.calibration_warning
