"""ICP as a registrar: open3d point-to-plane ICP from the initial guess (identity when none), the local baseline.

Benchmarks run it from identity to show what a purely local method achieves on a pair; it reuses the refinement
stage (``flat_ros.registration.refine``) with the preset's ``refinement`` section (correspondence distance, voxel
size, iterations), always with the point-to-plane variant. It reports no correspondences (ICP's nearest-neighbour
pairs are not putative matches), and its confidence is ICP's fitness.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from flat_ros.config import load_config
from flat_ros.registration.refine import refine
from flat_ros.registration.result import Correspondences, RegistrationResult
from flat_ros.registration.validation import checked_clouds


class IcpRegistrar:
    """Point-to-plane ICP configured from a preset (``indoor``, ``outdoor`` or a YAML path)."""

    name = "icp"

    def __init__(self, preset: str = "indoor") -> None:
        cfg = load_config(preset)
        # plain ICP: verification would compare it with the identity start, which is not what the baseline shows
        self.settings: dict[str, Any] = {**cfg["refinement"], "open3d_variant": "point_to_plane", "verify": False}
        self.min_points = int(cfg["preprocessing"]["min_points"])
        self.device = "cpu"

    def register(self, source: np.ndarray, target: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """Estimate T_target_source by ICP from ``initial_guess`` (identity when None)."""
        start = time.perf_counter()
        try:
            src, tgt = checked_clouds(source, target, self.min_points)
            info = refine(src, tgt, np.eye(4) if initial_guess is None else initial_guess, "open3d",
                          self.settings)
        except ValueError as error:     # InvalidCloudError included: bad clouds, or too few points for ICP
            return RegistrationResult.failed(str(error), self.name, timings={"icp": time.perf_counter() - start})
        timings = {"icp": time.perf_counter() - start}
        if info.fitness <= 0:
            return RegistrationResult.failed(
                f"ICP found no point pairs within {self.settings['max_correspondence_distance']} m", self.name,
                timings=timings, num_source_points=len(src), num_target_points=len(tgt))
        return RegistrationResult(T_target_source=info.T_after, correspondences=Correspondences.empty(),
                                  inlier_mask=np.zeros(0, dtype=bool), inlier_rmse=info.rmse, timings=timings,
                                  device=self.device, method=self.name, success=True, confidence=info.fitness,
                                  refinement=info, covariance=info.covariance, num_source_points=len(src),
                                  num_target_points=len(tgt))
