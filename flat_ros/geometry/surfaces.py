"""The points of a LiDAR scan that lie on steep surfaces (walls, facades, poles, trunks, parked cars): the ones a
fit between two scans should count.

Why: on a spinning LiDAR the ground is sampled in rings fixed to the sensor, so two scans laid on each other with
no motion at all put ring onto ring, and on a road lined by parallel structure (a riverside, a motorway) the
answer "no motion" fits as well as, or better than, the truth. Measured on pairs mined 8-19 m apart from the
``train`` range of a real MulRan drive (``../shared/data/real_lidar``), at the outdoor preset's 0.6 m voxel and
0.3 m fit radius: counted on all points, the truth beat no motion on 27 of 30 pairs by thin margins (0.18-0.35
against 0.14-0.27); counted on steep-surface points, on 30 of 30 (0.17-0.35 against 0.02-0.15). KISS-Matcher run on
the steep-surface points of the same pairs registers 8 of 30 (1 of 30 on all points), and 12 of 20 hand-held BALM
pairs turned by up to 180 degrees (5 of 20). Ground segmentation before global registration is the same remedy
Quatro++ applies for loop closing.

A point is on a steep surface when the normal of its neighbourhood (the least principal axis of its nearest
``NORMAL_NEIGHBOURS`` points within a radius) is more than 45 degrees from the sensor's z axis, so the selection
assumes a roughly level sensor with z up, as the outdoor heading search does.
"""
from __future__ import annotations

import numpy as np

#: The normal radius in input voxels (outdoor preset: 2.5 x 0.6 m = 1.5 m, as measured above).
NORMAL_RADIUS_VOXELS = 2.5
#: Neighbours of a point whose spread gives its normal (open3d's hybrid search: at most this many within radius).
NORMAL_NEIGHBOURS = 30
#: A surface is steep when the z component of its unit normal is below this (cos 45 deg ~ 0.707).
MAX_NORMAL_Z = 0.7
#: Fewer steep points than this share of the cloud (a scan of open ground): the whole cloud is kept.
MIN_STEEP_SHARE = 0.1


def steep_surface_mask(points: np.ndarray, radius: float) -> np.ndarray:
    """Which of ``points`` (N, 3) lie on a surface steeper than 45 degrees, their normals estimated from the
    neighbours within ``radius`` (m). A point with fewer than three neighbours gets open3d's default normal, z, and
    so counts as flat."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if not radius > 0:
        raise ValueError(f"steep_surface_mask: radius must be > 0 (m), got {radius}")
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=NORMAL_NEIGHBOURS))
    return np.abs(np.asarray(cloud.normals)[:, 2]) < MAX_NORMAL_Z


def steep_surface_points(points: np.ndarray, radius: float) -> np.ndarray:
    """The points of ``points`` on steep surfaces (see :func:`steep_surface_mask`), or all of them when fewer than
    ``MIN_STEEP_SHARE`` of them are: a fit on a handful of points would say less than one on the whole cloud."""
    points = np.asarray(points)
    mask = steep_surface_mask(points, radius)
    return points[mask] if mask.sum() >= MIN_STEEP_SHARE * len(points) else points
