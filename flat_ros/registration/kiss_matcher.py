"""KISS-Matcher (Lim et al., ICRA 2025; PyPI ``kiss-matcher``) behind the common Registrar interface.

The classical global registration a LiDAR user would otherwise pick: faster-PFH features, graph-theoretic outlier
pruning (ROBIN) and a robust rotation/translation solver, all in its C++ core. It is scored beside FLAT and
FPFH + RANSAC in every benchmark (``--baselines``) and can be run by the node and the CLI (``--method
kiss_matcher``). Its correspondences are its initial feature matches; the inliers are those the estimate maps within
1.5 voxels (the distance FPFH + RANSAC uses), and its confidence is their share.
"""
from __future__ import annotations

import time

import kiss_matcher
import numpy as np

from flat_ros.registration.result import Correspondences, RegistrationResult
from flat_ros.registration.validation import InvalidCloudError, checked_clouds


class KissMatcherRegistrar:
    """KISS-Matcher at a given voxel size (0.3 m suits spinning LiDAR scans, about 5 cm RGB-D fragments)."""

    name = "kiss_matcher"

    def __init__(self, voxel_size: float = 0.3, min_points: int = 50) -> None:
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.min_points = int(min_points)
        self.device = "cpu"

    def register(self, source: np.ndarray, target: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """Estimate T_target_source; ``initial_guess`` is ignored (KISS-Matcher is global)."""
        start = time.perf_counter()
        try:
            src, tgt = checked_clouds(source, target, self.min_points)
        except InvalidCloudError as error:
            return RegistrationResult.failed(str(error), self.name)
        matcher = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(self.voxel_size))
        solution = matcher.estimate(np.ascontiguousarray(src, dtype=np.float32),
                                    np.ascontiguousarray(tgt, dtype=np.float32))
        timings = {"kiss_matcher": time.perf_counter() - start}
        T = np.eye(4)
        T[:3, :3] = np.asarray(solution.rotation, dtype=float)
        T[:3, 3] = np.asarray(solution.translation, dtype=float).ravel()
        if not solution.valid or not np.isfinite(T).all():
            return RegistrationResult.failed(
                f"KISS-Matcher found no valid solution ({matcher.get_num_final_inliers()} final inliers)", self.name,
                timings=timings, num_source_points=len(src), num_target_points=len(tgt))
        keypoints_source, keypoints_target = matcher.get_keypoints_from_initial_matching()
        matched_source = np.asarray(keypoints_source, dtype=float).reshape(-1, 3)
        matches = Correspondences(matched_source, np.asarray(keypoints_target, dtype=float).reshape(-1, 3),
                                  np.ones(len(matched_source)))
        inliers, rmse = matches.consensus(T, 1.5 * self.voxel_size)
        return RegistrationResult(T_target_source=T, correspondences=matches, inlier_mask=inliers, inlier_rmse=rmse,
                                  timings=timings, device=self.device, method=self.name, success=True,
                                  confidence=float(inliers.mean()) if len(inliers) else 0.0,
                                  num_source_points=len(src), num_target_points=len(tgt))
