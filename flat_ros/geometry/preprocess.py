"""Cloud preprocessing before the network: clean, crop, voxelise, cap (pure numpy, no learning).

The voxel grid here (voxel means, cells ``floor(p / v)``) is the same operation the neighbour pyramid uses to build
its coarser stages, so that stage 1 of the pyramid and the preprocessed input follow one convention.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np


def as_point_array(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Check that ``points`` is an (N, 3) numeric array and return it as float64; ValueError naming the problem."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise ValueError(f"{name} must hold real numbers, got dtype {array.dtype}")
    return array.astype(np.float64, copy=False)


def finite_points(points: Any, name: str = "points") -> np.ndarray:
    """:func:`as_point_array` that also rejects NaN / infinite coordinates and accepts a torch tensor.

    A tensor (anything with ``detach``) is detached and moved to the CPU first, so learned outputs on any device
    can be checked by the numpy code that consumes them, without this module importing torch.
    """
    detach = getattr(points, "detach", None)
    if detach is not None:
        points = detach().cpu().numpy()
    array = as_point_array(points, name)
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains non-finite (NaN or infinite) coordinates")
    return array


def grid_subsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-grid subsampling: one point per occupied cell ``floor(p / voxel_size)``, the mean of its members.

    The output is ordered by cell index (lexicographic x, y, z), so it is deterministic and independent of the input
    order up to floating-point summation order. Works for any extent (no linearised cell key that could overflow).
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    points = as_point_array(points)
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.float64)
    scaled = np.floor(points / voxel_size)
    if not np.isfinite(scaled).all() or np.abs(scaled).max() >= 2.0 ** 62:
        raise ValueError(f"coordinates must be finite and within 2^62 voxels of the origin (voxel {voxel_size} m, "
                         f"largest |coordinate| {np.abs(points).max():.3g} m)")
    cells = scaled.astype(np.int64)
    order = np.lexsort((cells[:, 2], cells[:, 1], cells[:, 0]))
    sorted_cells = cells[order]
    starts = np.ones(len(points), dtype=bool)
    starts[1:] = np.any(sorted_cells[1:] != sorted_cells[:-1], axis=1)
    group = np.cumsum(starts) - 1
    counts = np.bincount(group).astype(np.float64)
    sorted_points = points[order]
    sums = np.stack([np.bincount(group, weights=sorted_points[:, axis], minlength=len(counts))
                     for axis in range(3)], axis=1)
    return sums / counts[:, None]


def preprocess_cloud(points: np.ndarray, voxel_size: float, max_points: int | None,
                     range_crop: Sequence[float] | None = None, seed: int = 0) -> np.ndarray:
    """Clean a raw sensor cloud for the network and return it as an (N, 3) float32 array.

    Steps: drop rows with a non-finite coordinate; if ``range_crop = [min_range, max_range]`` keep points whose
    distance from the sensor origin lies in that closed interval; voxel-grid subsample at ``voxel_size`` (voxel
    means); if ``max_points`` is not None and more points remain, keep a random subset of that size drawn with
    ``seed`` (the kept points stay in voxel order). Voxelising an already voxelised cloud again at the same size
    leaves it unchanged (voxel means lie inside their cells). A cloud with nothing left gives a (0, 3) array: the
    caller decides whether that is a failure (it knows its ``min_points``).
    """
    array = as_point_array(points)
    if max_points is not None and (int(max_points) != max_points or max_points < 1):
        raise ValueError(f"max_points must be a positive integer or None, got {max_points}")
    array = array[np.isfinite(array).all(axis=1)]
    if range_crop is not None:
        if len(range_crop) != 2:
            raise ValueError(f"range_crop must be [min_range, max_range] or None, got {range_crop}")
        low, high = float(range_crop[0]), float(range_crop[1])
        if not 0.0 <= low < high:
            raise ValueError(f"range_crop needs 0 <= min_range < max_range, got {range_crop}")
        distance = np.linalg.norm(array, axis=1)
        array = array[(distance >= low) & (distance <= high)]
    array = grid_subsample(array, voxel_size)
    if max_points is not None:
        array = cap_points(array, int(max_points), seed)
    return array.astype(np.float32)


def cap_points(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` rows: a random subset drawn with ``seed``, kept in their original order."""
    if len(points) <= max_points:
        return points
    keep = np.random.default_rng(seed).choice(len(points), size=int(max_points), replace=False)
    return points[np.sort(keep)]
