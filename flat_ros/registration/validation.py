"""Input checks shared by every registrar: what a cloud must be before any work is spent on it."""
from __future__ import annotations

import numpy as np


class InvalidCloudError(ValueError):
    """A cloud that cannot be registered; the message says why (shown to users and counted by the node)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def clean_cloud(points: np.ndarray, name: str, min_points: int) -> np.ndarray:
    """Return the finite rows of an (N, 3) cloud as float64, or raise InvalidCloudError with the reason.

    Rejects wrong shapes, clouds with fewer than ``min_points`` finite points and clouds whose points are all
    (numerically) the same.
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidCloudError("bad_shape", f"{name} cloud must be an (N, 3) array, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise InvalidCloudError("bad_dtype", f"{name} cloud must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    finite = np.isfinite(arr).all(axis=1)
    arr = arr[finite]
    if arr.shape[0] == 0:
        raise InvalidCloudError("empty", f"{name} cloud has no finite points")
    if arr.shape[0] < min_points:
        raise InvalidCloudError("too_few_points",
                                f"{name} cloud has {arr.shape[0]} finite points, at least {min_points} are needed")
    return arr


def checked_clouds(source: np.ndarray, target: np.ndarray, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Both clouds of a pair through ``clean_cloud``, then refused when degenerate: the checks every classical
    registrar runs before any work; InvalidCloudError names the cloud and the problem."""
    clouds = clean_cloud(source, "source", min_points), clean_cloud(target, "target", min_points)
    for label, cloud in zip(("source", "target"), clouds):
        kind = degeneracy(cloud)
        if kind:
            raise InvalidCloudError("degenerate", f"{label} cloud is degenerate ({kind})")
    return clouds


def degeneracy(points: np.ndarray) -> str:
    """Classify the cloud's spread: 'point', 'line', 'plane' or '' (well spread), from its covariance spectrum.

    A plane or a line leaves some rigid motions unobservable, so no registrar can return a trustworthy estimate.
    """
    centred = points - points.mean(axis=0)
    eig = np.sort(np.linalg.eigvalsh(centred.T @ centred / max(len(points) - 1, 1)))
    scale = eig[2]
    if scale < 1e-12:
        return "point"
    if eig[1] < 1e-4 * scale:
        return "line"
    if eig[0] < 1e-5 * scale:
        return "plane"
    return ""
