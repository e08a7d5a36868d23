"""How firmly a cloud's surfaces pin down a rigid alignment: the check that keeps unregistrable fragments out.

A cloud that is a single plane leaves two translations and a rotation unobserved; a floor and a wall leave the
translation along their crease free: any registration method, learned or classical, slides along it, and the
alignment that fits best need not be the true one. The translational part of the point-to-plane information of a
cloud, the mean of ``n n^T`` over its unit surface normals, measures this: its eigenvalues sum to 1, the smallest
is 0 for one or two planes (or parallel ones) and 1/3 for three orthogonal planes in equal shares.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: Neighbours (the point itself included) at most per normal estimate.
_NORMAL_NEIGHBORS = 30
#: Normals estimated at most: an evenly strided subset of the points (the mean of n n^T needs no more).
_MAX_NORMALS = 4000


def translation_constraint(points: np.ndarray, normal_radius: float) -> float:
    """The smallest eigenvalue of the mean ``n n^T`` over the surface normals of ``points`` (N, 3), in [0, 1/3].

    Normals are estimated from the neighbours within ``normal_radius`` (at most 30, the point included), at an
    evenly strided subset of at most 4 000 of the points; a point with fewer than 3 neighbours has no normal and
    is left out. Fewer than 3 points with a normal give 0.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array, got shape {points.shape}")
    if normal_radius <= 0:
        raise ValueError(f"normal_radius must be > 0, got {normal_radius}")
    if len(points) < 3:
        return 0.0
    normals = surface_normals(points, normal_radius)
    if len(normals) < 3:
        return 0.0
    information = normals.T @ normals / len(normals)
    return float(max(np.linalg.eigvalsh(information)[0], 0.0))


def surface_normals(points: np.ndarray, radius: float, count: int = _MAX_NORMALS) -> np.ndarray:
    """Unit normals (smallest eigenvectors of the neighbourhood covariances) at a strided subset of at most
    ``count`` points, of those with >= 3 neighbours within ``radius``; their signs are arbitrary (only
    ``n n^T`` is used, or their directions up to sign). Not open3d's ``estimate_normals``: it gives points without
    neighbours a default normal, which would bias the mean."""
    queries = points[::-(-len(points) // count)]
    distances, index = cKDTree(points).query(queries, k=min(_NORMAL_NEIGHBORS, len(points)),
                                             distance_upper_bound=radius)
    valid = np.isfinite(distances)
    keep = valid.sum(axis=1) >= 3
    valid, index = valid[keep], np.where(valid[keep], index[keep], 0)
    weights = valid / valid.sum(axis=1, keepdims=True)
    neighbours = points[index]                                                       # (n, k, 3)
    centred = neighbours - np.einsum("nk,nkd->nd", weights, neighbours)[:, None, :]
    covariances = np.einsum("nk,nki,nkj->nij", weights, centred, centred)
    return np.linalg.eigh(covariances)[1][:, :, 0]
