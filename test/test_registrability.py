"""The translational constraint of a cloud's surfaces: 0 where registration slides, large for a furnished corner."""
from __future__ import annotations

import numpy as np
import pytest

from flat_ros.geometry.registrability import translation_constraint

STEP = 0.025
RADIUS = 4 * STEP


def _grid(size: float) -> np.ndarray:
    axis = np.arange(0.0, size, STEP)
    return np.stack(np.meshgrid(axis, axis), axis=-1).reshape(-1, 2)


def _floor(size: float = 2.0) -> np.ndarray:
    g = _grid(size)
    return np.c_[g, np.zeros(len(g))]


def _wall_xz(size: float = 2.0) -> np.ndarray:
    g = _grid(size)
    return np.c_[g[:, 0], np.zeros(len(g)), g[:, 1]]


def _wall_yz(size: float = 2.0) -> np.ndarray:
    g = _grid(size)
    return np.c_[np.zeros(len(g)), g[:, 0], g[:, 1]]


def _rotated(points: np.ndarray, seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return points @ q.T + [3.0, -1.0, 0.5]


def test_a_plane_and_a_crease_leave_a_translation_free():
    rng = np.random.default_rng(0)
    plane = _floor() + rng.normal(scale=0.002, size=(len(_floor()), 3))
    assert translation_constraint(plane, RADIUS) < 1e-3
    crease = np.r_[_floor(), _wall_xz()]       # floor and one wall: free along their common line
    assert translation_constraint(crease, RADIUS) < 1e-3
    parallel = np.r_[_floor(), _floor() + [0.0, 0.0, 1.0]]
    assert translation_constraint(parallel, RADIUS) < 1e-3


def test_a_corner_of_three_equal_planes_reaches_one_third_in_any_pose():
    corner = np.r_[_floor(), _wall_xz(), _wall_yz()]
    value = translation_constraint(corner, RADIUS)
    assert value == pytest.approx(1 / 3, abs=0.03)
    assert translation_constraint(_rotated(corner, 1), RADIUS) == pytest.approx(value, abs=0.01)


def test_a_small_side_wall_gives_a_small_constraint():
    # 2 x 2 m floor and wall with a 0.5 x 0.5 m side panel: the free direction is pinned by a few points only.
    cloud = np.r_[_floor(), _wall_xz(), _wall_yz(0.5)]
    value = translation_constraint(cloud, RADIUS)
    assert 0.01 < value < 0.1


def test_isolated_points_have_no_normal():
    sparse = np.random.default_rng(2).uniform(0, 50, size=(200, 3))   # no neighbour within 10 cm
    assert translation_constraint(sparse, RADIUS) == 0.0
    assert translation_constraint(np.zeros((2, 3)), RADIUS) == 0.0


@pytest.mark.parametrize("points, radius, match", [
    (np.zeros((5, 2)), RADIUS, "shape"),
    (np.zeros((5, 3)), 0.0, "normal_radius"),
])
def test_bad_arguments_are_refused(points, radius, match):
    with pytest.raises(ValueError, match=match):
        translation_constraint(points, radius)
