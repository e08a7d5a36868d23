"""The classical baseline: FPFH features + correspondence RANSAC (open3d), behind the common Registrar interface.

Used for side-by-side comparisons in every benchmark and as a fallback that needs no weights.
"""
from __future__ import annotations

import time

import numpy as np
import open3d as o3d

from flat_ros.registration.result import Correspondences, RegistrationResult
from flat_ros.registration.validation import InvalidCloudError, checked_clouds

o3reg = o3d.pipelines.registration


class FpfhRansacRegistrar:
    """FPFH + RANSAC at a given voxel size (5 cm suits 3DMatch fragments, 0.5-1 m suits LiDAR scans)."""

    name = "fpfh_ransac"

    def __init__(self, voxel_size: float = 0.05, max_iterations: int = 100000, confidence: float = 0.999,
                 min_points: int = 50, seed: int = 0) -> None:
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.max_iterations = int(max_iterations)
        self.confidence = float(confidence)
        self.min_points = int(min_points)
        self.seed = int(seed)
        self.device = "cpu"

    def features(self, points: np.ndarray) -> tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature]:
        """The voxel-down-sampled cloud (with normals) and its FPFH features, as ``register`` matches them.

        Public so that benchmarks can time the feature stage exactly as the baseline runs it.
        """
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(self.voxel_size)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * self.voxel_size, max_nn=30))
        fpfh = o3reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * self.voxel_size,
                                                                                    max_nn=100))
        return pcd, fpfh

    def register(self, source: np.ndarray, target: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """Estimate T_target_source; ``initial_guess`` is ignored (RANSAC is global)."""
        timings: dict[str, float] = {}
        start = time.perf_counter()
        try:
            src, tgt = checked_clouds(source, target, self.min_points)
        except InvalidCloudError as error:
            return RegistrationResult.failed(str(error), self.name)
        src_pcd, src_f = self.features(src)
        tgt_pcd, tgt_f = self.features(tgt)
        timings["features"] = time.perf_counter() - start
        start = time.perf_counter()
        o3d.utility.random.seed(self.seed)
        distance = 1.5 * self.voxel_size
        # On low-overlap pairs open3d falls back from mutual to one-way matches with a warning printed on stdout,
        # where it would land inside the markdown of `flat-ros benchmark`; the fallback is the intended behaviour.
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            ransac = o3reg.registration_ransac_based_on_feature_matching(
                src_pcd, tgt_pcd, src_f, tgt_f, True, distance,
                o3reg.TransformationEstimationPointToPoint(False), 3,
                [o3reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                 o3reg.CorrespondenceCheckerBasedOnDistance(distance)],
                o3reg.RANSACConvergenceCriteria(self.max_iterations, self.confidence))
        timings["estimation"] = time.perf_counter() - start
        corr = np.asarray(ransac.correspondence_set)
        T = np.asarray(ransac.transformation, dtype=float)
        src_pts = np.asarray(src_pcd.points)
        tgt_pts = np.asarray(tgt_pcd.points)
        if corr.shape[0] < 3 or not np.isfinite(T).all():
            return RegistrationResult.failed("RANSAC found fewer than 3 consistent correspondences", self.name,
                                             timings=timings, num_source_points=len(src), num_target_points=len(tgt))
        matches = Correspondences(src_pts[corr[:, 0]], tgt_pts[corr[:, 1]], np.ones(corr.shape[0]))
        inliers, rmse = matches.consensus(T, distance)
        return RegistrationResult(T_target_source=T, correspondences=matches, inlier_mask=inliers, inlier_rmse=rmse,
                                  timings=timings, device=self.device, method=self.name, success=True,
                                  confidence=float(ransac.fitness), num_source_points=len(src),
                                  num_target_points=len(tgt))
