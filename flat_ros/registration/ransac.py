"""Correspondence RANSAC (open3d's ``registration_ransac_based_on_correspondence``), the paper's estimator.

Hypotheses come from 3 random correspondences, pruned by open3d's edge-length (0.9) and distance checkers, and
scored by the number of correspondences within ``distance``. In open3d 0.20 the criteria are
``RANSACConvergenceCriteria(max_iteration, confidence)``: RANSAC stops after ``max_iteration`` hypotheses or once
the inlier ratio seen so far gives ``confidence`` of having drawn an all-inlier sample. The winner is refitted by
least squares (Procrustes) on its inliers, which open3d itself does not do.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import torch

from flat_ros.geometry.preprocess import finite_points
from flat_ros.registration.procrustes import weighted_procrustes

o3reg = o3d.pipelines.registration

#: Edge-length ratio tolerated between the source and target triangles of a sample (open3d's usual 0.9).
EDGE_LENGTH_RATIO = 0.9


def ransac_correspondences(source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                           distance: float, max_iterations: int, confidence: float, seed: int = 0
                           ) -> tuple[np.ndarray, np.ndarray]:
    """T_target_source (4, 4) float64 and the inlier mask (n,) from correspondences source[i] -> target[i].

    Config: ``estimation.ransac_distance``, ``estimation.ransac_max_iterations``, ``estimation.ransac_confidence``.
    ``seed`` seeds open3d's random generator. open3d draws its samples in parallel threads, so the winning sample
    may differ between runs; the least-squares refit on the inliers makes the returned estimate repeatable in
    practice (same inlier set, same transform).
    """
    src = finite_points(source, "source")
    tgt = finite_points(target, "target")
    if src.shape != tgt.shape:
        raise ValueError(f"source and target must have the same shape, got {src.shape} and {tgt.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"RANSAC needs at least 3 correspondences, got {src.shape[0]}")
    if not distance > 0 or max_iterations < 1 or not 0.0 < confidence < 1.0:
        raise ValueError("need distance > 0, max_iterations >= 1 and 0 < confidence < 1, got "
                         f"{distance}, {max_iterations}, {confidence}")
    o3d.utility.random.seed(int(seed))
    index = np.arange(src.shape[0], dtype=np.int32)
    result = o3reg.registration_ransac_based_on_correspondence(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt)),
        o3d.utility.Vector2iVector(np.stack([index, index], axis=1)), float(distance),
        o3reg.TransformationEstimationPointToPoint(False), 3,
        [o3reg.CorrespondenceCheckerBasedOnEdgeLength(EDGE_LENGTH_RATIO),
         o3reg.CorrespondenceCheckerBasedOnDistance(float(distance))],
        o3reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)))
    transform = np.asarray(result.transformation, dtype=np.float64)
    inliers = _inliers(transform, src, tgt, distance)
    if inliers.sum() >= 3:
        refit = weighted_procrustes(torch.from_numpy(src[inliers]), torch.from_numpy(tgt[inliers])).numpy()
        refit_inliers = _inliers(refit, src, tgt, distance)
        if refit_inliers.sum() >= inliers.sum():
            transform, inliers = refit, refit_inliers
    return transform, inliers


def _inliers(transform: np.ndarray, source: np.ndarray, target: np.ndarray, distance: float) -> np.ndarray:
    """Correspondences that ``transform`` maps within ``distance`` of their partner."""
    return np.linalg.norm(source @ transform[:3, :3].T + transform[:3, 3] - target, axis=1) < distance
