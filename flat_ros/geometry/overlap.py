"""Overlap between two point clouds under a known transform (how much of the source the target also sees)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from flat_ros.geometry.transforms import apply_transform, is_rigid


def overlap_ratio(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, radius: float) -> float:
    """Fraction of source points that have a target point within ``radius`` once moved by ``T_target_source``.

    The measure is directional (source -> target), as in 3DMatch/3DLoMatch; pass clouds voxelised at the resolution
    you care about (a common choice is ``radius`` = 2 voxels) so that dense regions do not dominate the ratio.
    """
    source = _as_cloud(source, "source")
    target = _as_cloud(target, "target")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"overlap_ratio: radius must be a positive finite number, got {radius}")
    if not is_rigid(T_target_source, tol=1e-4):
        raise ValueError("overlap_ratio: T_target_source must be a finite 4x4 rigid transform")
    if len(source) == 0 or len(target) == 0:
        return 0.0
    moved = apply_transform(np.asarray(T_target_source, dtype=float), source)
    distance, _ = cKDTree(target).query(moved, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(distance)))


def _as_cloud(points: np.ndarray, name: str) -> np.ndarray:
    """Check an (N, 3) finite array and return it as float64."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"overlap_ratio: {name} must have shape (N, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"overlap_ratio: {name} contains NaN or inf")
    return points
