"""Overlap between two point clouds under a known transform (how much of the source the target also sees)."""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from flat_ros.geometry.transforms import GT_RIGIDITY_TOLERANCE, apply_transform, is_rigid


def overlap_ratio(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, radius: float,
                  max_points: int | None = None) -> float:
    """Fraction of source points that have a target point within ``radius`` once moved by ``T_target_source``.

    The measure is directional (source -> target), as in 3DMatch/3DLoMatch; pass clouds voxelised at the resolution
    you care about (a common choice is ``radius`` = 2 voxels) so that dense regions do not dominate the ratio.
    ``max_points`` bounds the cost on large clouds: the ratio is then measured on a fixed-seed random subset of that
    many source points.
    """
    return overlap_ratios(source, target, [T_target_source], radius, max_points)[0]


def overlap_ratios(source: np.ndarray, target: np.ndarray, transforms: Sequence[np.ndarray], radius: float,
                   max_points: int | None = None) -> list[float]:
    """``overlap_ratio`` under each of several transforms, on one search structure and one source subset.

    The ratios then compare point for point: how well an estimate fits against how well the ground truth does.
    """
    source = _as_cloud(source, "source")
    target = _as_cloud(target, "target")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"overlap_ratio: radius must be a positive finite number, got {radius}")
    if not all(is_rigid(T, tol=GT_RIGIDITY_TOLERANCE) for T in transforms):
        raise ValueError("overlap_ratio: T_target_source must be a finite 4x4 rigid transform")
    if max_points is not None and max_points < 1:
        raise ValueError(f"overlap_ratio: max_points must be >= 1, got {max_points}")
    if len(source) == 0 or len(target) == 0:
        return [0.0] * len(transforms)
    if max_points is not None and len(source) > max_points:
        source = source[np.random.default_rng(0).choice(len(source), max_points, replace=False)]
    tree = cKDTree(target)
    ratios = []
    for T in transforms:
        distance, _ = tree.query(apply_transform(np.asarray(T, dtype=float), source), k=1, distance_upper_bound=radius)
        ratios.append(float(np.mean(np.isfinite(distance))))
    return ratios


def _as_cloud(points: np.ndarray, name: str) -> np.ndarray:
    """Check an (N, 3) finite array and return it as float64."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"overlap_ratio: {name} must have shape (N, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"overlap_ratio: {name} contains NaN or inf")
    return points
