"""Preprocessing and the neighbour pyramid, checked against brute-force geometry on small random clouds."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.distance import cdist

from flat_ros.geometry.preprocess import grid_subsample, preprocess_cloud
from flat_ros.geometry.pyramid import Pyramid, build_pyramid, calibrate_neighbor_limits

VOXEL = 0.05
STAGES = 3
FACTOR = 2.5
LIMITS = [20, 18, 16]


def surface_cloud(seed: int, count: int = 3000) -> np.ndarray:
    """Points on the floor and two walls of a 1.2 m room corner, voxelised at VOXEL like a real input."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 1.2, size=(count, 2))
    planes = rng.integers(0, 3, size=count)
    points = np.zeros((count, 3))
    for axis in range(3):
        rows = planes == axis
        free = [a for a in range(3) if a != axis]
        points[np.ix_(rows, free)] = u[rows]
    points += rng.normal(scale=0.004, size=points.shape)
    return preprocess_cloud(points, VOXEL, None)


def reference_voxel_means(points: np.ndarray, voxel: float) -> np.ndarray:
    """Voxel means by np.unique + np.add.at (a different algorithm from the one under test), sorted by cell."""
    cells, inverse = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_inverse=True)
    sums = np.zeros((len(cells), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / np.bincount(inverse.ravel())[:, None]


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    return surface_cloud(0)


@pytest.fixture(scope="module")
def pyramid(cloud: np.ndarray) -> Pyramid:
    return build_pyramid(cloud, VOXEL, STAGES, FACTOR, LIMITS)


def real_counts(index: torch.Tensor, pad: int) -> np.ndarray:
    return (index < pad).sum(dim=1).numpy()


# ---------------------------------------------------------------- preprocessing

def test_preprocess_drops_non_finite_crops_and_voxelises() -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-3, 3, size=(4000, 3))
    points[:50, 1] = np.nan
    points[50:60, 2] = np.inf
    out = preprocess_cloud(points, 0.2, None, range_crop=[0.5, 2.5])
    assert out.dtype == np.float32 and out.ndim == 2 and out.shape[1] == 3
    finite = points[np.isfinite(points).all(axis=1)]
    distance = np.linalg.norm(finite, axis=1)
    expected = reference_voxel_means(finite[(distance >= 0.5) & (distance <= 2.5)], 0.2)
    np.testing.assert_allclose(out, expected, atol=1e-5)


def test_preprocess_cap_is_seeded_subset() -> None:
    points = np.random.default_rng(2).uniform(0, 1, size=(5000, 3))
    full = preprocess_cloud(points, 0.02, None)
    first = preprocess_cloud(points, 0.02, 500, seed=3)
    again = preprocess_cloud(points, 0.02, 500, seed=3)
    other = preprocess_cloud(points, 0.02, 500, seed=4)
    assert len(full) > 500 and first.shape == (500, 3)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    full_rows = {tuple(row) for row in full}
    assert all(tuple(row) in full_rows for row in first)


def test_preprocess_is_idempotent_and_handles_empty() -> None:
    cloud = surface_cloud(5)
    np.testing.assert_allclose(preprocess_cloud(cloud, VOXEL, None), cloud, atol=1e-6)
    assert preprocess_cloud(np.full((10, 3), np.nan), VOXEL, 100).shape == (0, 3)


@pytest.mark.parametrize("kwargs, message", [
    ({"points": np.zeros((5, 2))}, "must be an \\(N, 3\\) array"),
    ({"voxel_size": 0.0}, "voxel_size must be positive"),
    ({"max_points": 0}, "max_points"),
    ({"range_crop": [3.0, 1.0]}, "range_crop"),
    ({"points": np.array([[1e30, 0.0, 0.0], [0.0, 0.0, 0.0]])}, "within 2\\^62 voxels"),
])
def test_preprocess_rejects_bad_arguments(kwargs: dict, message: str) -> None:
    arguments = {"points": np.zeros((5, 3)), "voxel_size": 0.1, "max_points": 10, "range_crop": None} | kwargs
    with pytest.raises(ValueError, match=message):
        preprocess_cloud(**arguments)


# ---------------------------------------------------------------- pyramid

def test_shapes_dtypes_and_shadow_padding(pyramid: Pyramid) -> None:
    assert pyramid.num_stages == STAGES
    sizes = [p.shape[0] for p in pyramid.points]
    assert sizes[0] > sizes[1] > sizes[2] > 1
    for s in range(STAGES):
        assert pyramid.points[s].dtype == torch.float32 and pyramid.points[s].shape == (sizes[s], 3)
        assert pyramid.neighbors[s].dtype == torch.int64 and pyramid.neighbors[s].shape == (sizes[s], LIMITS[s])
    for s in range(STAGES - 1):
        assert pyramid.subsampling[s].shape == (sizes[s + 1], LIMITS[s])
        assert pyramid.upsampling[s].shape == (sizes[s], 1)
    lists = ([(n, sizes[s]) for s, n in enumerate(pyramid.neighbors)]
             + [(n, sizes[s]) for s, n in enumerate(pyramid.subsampling)]
             + [(n, sizes[s + 1]) for s, n in enumerate(pyramid.upsampling)])
    for index, pad in lists:
        assert index.min() >= 0 and index.max() <= pad
        padded = (index == pad).numpy()
        # padding only at the tail of a row, and every row has at least one real entry (radius_factor >= sqrt 3)
        assert not (padded[:, :-1] & ~padded[:, 1:]).any()
        assert (~padded[:, 0]).all()


@pytest.mark.parametrize("kind", ["neighbors", "subsampling"])
def test_neighbours_within_radius_sorted_and_complete(pyramid: Pyramid, kind: str) -> None:
    for s, index in enumerate(getattr(pyramid, kind)):
        queries = pyramid.points[s if kind == "neighbors" else s + 1].double().numpy()
        support = pyramid.points[s].double().numpy()
        radius = FACTOR * VOXEL * 2 ** s
        distance = cdist(queries, support)
        padded = np.vstack([distance.T, np.full(len(queries), np.inf)]).T
        listed = np.take_along_axis(padded, index.numpy(), axis=1)
        real = index.numpy() < len(support)
        assert (listed[real] <= radius * (1 + 1e-5)).all()
        assert (np.diff(np.where(real, listed, 1e9), axis=1) >= -1e-6).all()
        within = (distance <= radius).sum(axis=1)
        count = real.sum(axis=1)
        np.testing.assert_array_equal(count, np.minimum(within, LIMITS[s]))
        kth = np.sort(distance, axis=1)[:, :LIMITS[s]].max(axis=1)
        full = count == LIMITS[s]
        np.testing.assert_allclose(listed[full].max(axis=1), kth[full], atol=1e-6)


def test_upsampling_is_nearest_coarser_point(pyramid: Pyramid) -> None:
    for s, index in enumerate(pyramid.upsampling):
        distance = cdist(pyramid.points[s].double().numpy(), pyramid.points[s + 1].double().numpy())
        chosen = distance[np.arange(len(distance)), index[:, 0].numpy()]
        np.testing.assert_allclose(chosen, distance.min(axis=1), atol=1e-6)
    wide = build_pyramid(pyramid.points[0].numpy(), VOXEL, STAGES, FACTOR, LIMITS, upsampling_limit=6)
    assert wide.upsampling[0].shape[1] == 6
    torch.testing.assert_close(wide.upsampling[0][:, :1], pyramid.upsampling[0])


def test_coarser_stages_are_voxel_means(pyramid: Pyramid) -> None:
    for s in range(1, STAGES):
        expected = reference_voxel_means(pyramid.points[s - 1].double().numpy(), VOXEL * 2 ** s)
        np.testing.assert_allclose(pyramid.points[s].numpy(), expected, atol=1e-5)
    np.testing.assert_allclose(grid_subsample(np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.04], [0.3, 0.3, 0.3]]),
                                              0.1), [[0.02, 0.015, 0.025], [0.3, 0.3, 0.3]])


def test_deterministic_and_order_independent(cloud: np.ndarray, pyramid: Pyramid) -> None:
    again = build_pyramid(cloud, VOXEL, STAGES, FACTOR, LIMITS)
    for name in ("points", "neighbors", "subsampling", "upsampling"):
        for left, right in zip(getattr(pyramid, name), getattr(again, name)):
            assert torch.equal(left, right)
    shuffled = build_pyramid(cloud[np.random.default_rng(9).permutation(len(cloud))], VOXEL, STAGES, FACTOR, LIMITS)
    for s in range(1, STAGES):
        torch.testing.assert_close(shuffled.points[s], pyramid.points[s], atol=1e-6, rtol=0)


def test_tiny_cloud_gives_defined_pyramid() -> None:
    single = build_pyramid(np.array([[1.0, 2.0, 3.0]]), VOXEL, STAGES, FACTOR, LIMITS)
    for s in range(STAGES):
        torch.testing.assert_close(single.points[s], torch.tensor([[1.0, 2.0, 3.0]]))
        assert single.neighbors[s].tolist() == [[0] + [1] * (LIMITS[s] - 1)]
    assert single.subsampling[0].tolist() == [[0] + [1] * (LIMITS[0] - 1)]
    assert single.upsampling[0].tolist() == [[0]]
    twins = build_pyramid(np.zeros((2, 3)), VOXEL, STAGES, FACTOR, LIMITS)
    assert twins.points[1].shape == (1, 3) and real_counts(twins.neighbors[0], 2).tolist() == [2, 2]


@pytest.mark.parametrize("points, limits, message", [
    (np.zeros((0, 3)), LIMITS, "empty"),
    (np.array([[0.0, np.nan, 0.0]]), LIMITS, "non-finite"),
    (np.zeros((4, 3)), [10, 10], "neighbor_limits"),
    (np.zeros((4, 4)), LIMITS, "\\(N, 3\\)"),
])
def test_pyramid_rejects_bad_input(points: np.ndarray, limits: list[int], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_pyramid(points, VOXEL, STAGES, FACTOR, limits)


def test_to_moves_every_tensor(pyramid: Pyramid) -> None:
    moved = pyramid.to("meta")
    for name in ("points", "neighbors", "subsampling", "upsampling"):
        assert all(t.device.type == "meta" for t in getattr(moved, name))
        assert [t.shape for t in getattr(moved, name)] == [t.shape for t in getattr(pyramid, name)]
    assert all(t.device.type == "cpu" for t in pyramid.points)


def test_calibration_is_percentile_of_brute_force_counts() -> None:
    clouds = [surface_cloud(10, 1500), surface_cloud(11, 2500)]
    limits = calibrate_neighbor_limits(clouds, VOXEL, STAGES, FACTOR, percentile=80)
    for s in range(STAGES):
        counts = []
        for cloud in clouds:
            stage = build_pyramid(cloud, VOXEL, STAGES, FACTOR, [1] * STAGES).points[s].double().numpy()
            counts.append((cdist(stage, stage) <= FACTOR * VOXEL * 2 ** s).sum(axis=1))
        assert limits[s] == math.ceil(np.percentile(np.concatenate(counts), 80))
    assert calibrate_neighbor_limits(clouds, VOXEL, STAGES, FACTOR, percentile=100)[0] > limits[0]
    with pytest.raises(ValueError, match="at least one cloud"):
        calibrate_neighbor_limits([], VOXEL, STAGES, FACTOR)
