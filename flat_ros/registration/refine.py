"""ICP refinement of a learned estimate, with a Gauss-Newton covariance for the published pose.

Two back ends, chosen by name:

* ``kiss_icp``: the kiss-icp package. The target is put into its voxel hash map and the source is aligned to it by
  ``Registration.align_points_to_map`` (point-to-point ICP with a Geman-McClure kernel) starting from T_init. The
  kernel scale is a third of the correspondence distance, KISS-ICP's own ratio between the two.
* ``open3d``: open3d's point-to-plane ICP, or generalized ICP when ``open3d_variant`` is ``gicp``.

Both work on the clouds voxel-downsampled at ``refinement.voxel_size`` and report, at the solution, the fitness
(fraction of source points with a target point within the correspondence distance) and inlier RMSE as open3d
defines them, how far the refinement moved the estimate, and a 6x6 covariance. The verification, the fitness and
the covariance read one nearest-neighbour query per transform on one KD-tree of the target.

Verification (``refinement.verify``): ICP only looks for a nearby minimum of its own cost, and from a wrong start
(or with a wide correspondence distance on a low-overlap pair) that minimum can fit the clouds worse than the start
did. With verification on, ICP's transform is kept only if its close fit (fraction of source points within one
voxel of a target point: a tighter test than the correspondence distance, which a drifting ICP can still satisfy)
is at least that of the start; otherwise the start is handed on and ``kept_initial`` says so. A closer fit is not
proof either: on a low-overlap pair, sliding one fragment along the floor and a wall can overlap more than the
truth does. So when the learned matches are given and ``refinement.verify_min_support`` is above 0, ICP's transform
must also keep that fraction of the matches' support: the number of matches whose source point it maps within
``refinement.verify_support_radius`` of their target point, against the same count under the start. An ICP that
slides away from what the network matched loses nearly all of it; one that corrects a near miss keeps a good share
(on the indoor selection set 3 of 4 corrections kept 35-50 %, 4 of 5 slides 0-7 %; see the indoor model card).

Covariance: the inverse of the Gauss-Newton information H = J^T J / sigma^2 of the point-to-plane residuals
r = n . (R p + t - q) over the correspondences at the solution, for a small motion applied on the left of the
estimate (in the target frame) in ROS order x y z roll pitch yaw: the Jacobian row is [n, (R p + t) x n] and
sigma^2 is the mean squared residual. The inverse is taken through the eigen decomposition with every eigenvalue
of the covariance clipped to [COVARIANCE_FLOOR, COVARIANCE_CAP], so the result is symmetric positive definite, its
diagonal lies within the same bounds, and directions the geometry cannot observe (along a plane, around a
cylinder) come out large but finite. It is computed the same way for both back ends so they can be compared.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import open3d as o3d
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from scipy.spatial import cKDTree

from flat_ros.config import config_value
from flat_ros.geometry.transforms import (apply_transform, invert_transform, is_rigid, rotation_error_deg,
                                          translation_error)
from flat_ros.registration.result import COVARIANCE_CAP, COVARIANCE_FLOOR, RefinementInfo
from flat_ros.registration.validation import clean_cloud
from flat_ros.utils.concurrency import usable_cores

o3reg = o3d.pipelines.registration

SECTION = "refinement"
METHODS = ("kiss_icp", "open3d")
OPEN3D_VARIANTS = ("point_to_plane", "gicp")
#: How far from orthonormal (R^T R - I, det R - 1) an initial transform may be; real ground-truth files reach 5e-4.
RIGID_TOLERANCE = 1e-3
#: Fewest points (after downsampling) a refinement accepts: normals need a few neighbours.
MIN_POINTS = 10
#: Normals are fitted within this many voxel sizes, to at most this many neighbours.
NORMAL_RADIUS_VOXELS = 2.0
NORMAL_MAX_NEIGHBOURS = 30
#: Squared residuals are floored here before dividing by sigma^2 (noiseless synthetic data).
_MIN_SIGMA_SQUARED = 1e-12


def _orthonormalised(T: np.ndarray) -> np.ndarray:
    """T with its rotation block projected onto SO(3) (SVD): a transform that is rigid only to a few decimals (a
    ground-truth file, a float32 estimate) would otherwise abort the process inside KISS-ICP's Sophus checks."""
    u, _, vh = np.linalg.svd(T[:3, :3])
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vh)]) @ vh
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = rotation
    return out


def _downsample(points: np.ndarray, voxel_size: float, with_normals: bool,
                max_points: int | None = None) -> o3d.geometry.PointCloud:
    """Voxel-downsampled open3d cloud, at most ``max_points`` of its points (a seeded random subset, so that a huge
    cloud cannot make ICP take minutes), with normals when asked."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_size)
    if max_points is not None and len(cloud.points) > max_points:
        keep = np.random.default_rng(0).choice(len(cloud.points), size=max_points, replace=False)
        cloud = cloud.select_by_index(np.sort(keep).tolist())
    if with_normals:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_VOXELS * voxel_size,
                                                                    max_nn=NORMAL_MAX_NEIGHBOURS))
    return cloud


def gauss_newton_covariance(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray,
                            T: np.ndarray, max_distance: float) -> np.ndarray:
    """6x6 pose covariance (x y z roll pitch yaw) of T from point-to-plane residuals (see the module docstring).

    ``source`` (N, 3) is moved by ``T`` and paired with its nearest ``target`` point within ``max_distance``;
    ``target_normals`` (M, 3) are the target's unit normals. No pairs at all gives COVARIANCE_CAP * I.
    """
    pairing = _NearestTargets(cKDTree(target), source, T, max_distance)
    return _covariance_of_pairs(*pairing.pairs(target, target_normals, max_distance))


class _NearestTargets:
    """Each source point moved by T and its nearest target point within ``reach`` (one KD-tree query), from which
    the close fit, open3d's fitness and inlier RMSE and the covariance's pairs are all read at their own radius."""

    def __init__(self, tree: cKDTree, source: np.ndarray, T: np.ndarray, reach: float) -> None:
        self.moved = apply_transform(T, source)
        self.distance, self.index = tree.query(self.moved, k=1, distance_upper_bound=reach, workers=usable_cores())

    def fraction_within(self, radius: float) -> float:
        """Fraction of source points with a target point closer than ``radius`` (at most the reach)."""
        return float(np.mean(self.distance < radius)) if len(self.distance) else 0.0

    def inlier_rmse(self, radius: float) -> float:
        """RMS distance of the source points paired within ``radius`` (0 when none is), as open3d reports it."""
        inliers = self.distance[self.distance < radius]
        return float(np.sqrt(np.mean(inliers ** 2))) if inliers.size else 0.0

    def pairs(self, target: np.ndarray, target_normals: np.ndarray, radius: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Moved source points paired within ``radius``, their target points and the target normals there."""
        paired = self.distance < radius
        index = self.index[paired]
        return self.moved[paired], target[index], target_normals[index]


def _covariance_of_pairs(moved: np.ndarray, paired_target: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The clipped inverse Gauss-Newton information of the point-to-plane residuals of these pairs."""
    residual = np.einsum("ij,ij->i", normals, moved - paired_target)
    jacobian = np.concatenate([normals, np.cross(moved, normals)], axis=1)
    sigma_squared = max(float(np.mean(residual ** 2)) if residual.size else 0.0, _MIN_SIGMA_SQUARED)
    information = jacobian.T @ jacobian / sigma_squared
    eigenvalues, eigenvectors = np.linalg.eigh(information)
    variances = np.clip(1.0 / np.maximum(eigenvalues, 1.0 / COVARIANCE_CAP), COVARIANCE_FLOOR, COVARIANCE_CAP)
    covariance = (eigenvectors * variances) @ eigenvectors.T
    return (covariance + covariance.T) / 2.0


def _align_kiss_icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, T_init: np.ndarray,
                    cfg: dict[str, Any]) -> np.ndarray:
    """KISS-ICP: target into a voxel hash map, source aligned to it from T_init."""
    voxel_size = float(config_value(cfg, SECTION, "voxel_size"))
    max_distance = float(config_value(cfg, SECTION, "max_correspondence_distance"))
    # max_distance only prunes the map in KISS-ICP's odometry updates; a one-shot map keeps every target point.
    voxel_map = VoxelHashMap(voxel_size=voxel_size, max_distance=float("inf"),
                             max_points_per_voxel=int(config_value(cfg, SECTION, "kiss_max_points_per_voxel")))
    voxel_map.add_points(np.asarray(target.points))
    registration = Registration(max_num_iterations=int(config_value(cfg, SECTION, "max_iterations")),
                                convergence_criterion=float(config_value(cfg, SECTION,
                                                                         "kiss_convergence_criterion")))
    return registration.align_points_to_map(np.asarray(source.points), voxel_map, T_init,
                                            max_correspondance_distance=max_distance, kernel=max_distance / 3.0)


def _align_open3d(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, T_init: np.ndarray,
                  cfg: dict[str, Any]) -> np.ndarray:
    """open3d point-to-plane ICP or GICP from T_init."""
    variant = config_value(cfg, SECTION, "open3d_variant")
    if variant not in OPEN3D_VARIANTS:
        raise ValueError(f"refinement.open3d_variant must be one of {OPEN3D_VARIANTS}, got '{variant}'")
    max_distance = float(config_value(cfg, SECTION, "max_correspondence_distance"))
    criteria = o3reg.ICPConvergenceCriteria(max_iteration=int(config_value(cfg, SECTION, "max_iterations")))
    if variant == "gicp":
        result = o3reg.registration_generalized_icp(source, target, max_distance, T_init,
                                                    o3reg.TransformationEstimationForGeneralizedICP(), criteria)
    else:
        result = o3reg.registration_icp(source, target, max_distance, T_init,
                                        o3reg.TransformationEstimationPointToPlane(), criteria)
    return np.asarray(result.transformation, dtype=np.float64)


def verification_settings(cfg: dict[str, Any]) -> tuple[bool, float, float]:
    """``verify``, ``verify_support_radius`` (> 0) and ``verify_min_support`` (in [0, 1]; 0 switches the support
    check off) of a ``refinement`` section; ValueError naming a missing or bad key (the registrar checks them when
    it is built, not on the first pair)."""
    verify = bool(config_value(cfg, SECTION, "verify"))
    radius = float(config_value(cfg, SECTION, "verify_support_radius"))
    fraction = float(config_value(cfg, SECTION, "verify_min_support"))
    if not radius > 0 or not 0.0 <= fraction <= 1.0:
        raise ValueError(f"refinement needs verify_support_radius > 0 and verify_min_support in [0, 1], got "
                         f"{radius} and {fraction}")
    return verify, radius, fraction


def _support(source: np.ndarray, target: np.ndarray, T: np.ndarray, radius: float) -> int:
    """How many matches (source[i], target[i]) ``T`` maps within ``radius`` of each other."""
    return int(np.count_nonzero(np.linalg.norm(apply_transform(T, source) - target, axis=1) < radius))


def refinement_max_points(cfg: dict[str, Any]) -> int | None:
    """The optional ``refinement.max_points`` (points per cloud after ICP's voxels; absent or null: no cap)."""
    value = cfg.get("max_points")
    if value is None:
        return None
    if isinstance(value, bool) or not float(value).is_integer() or int(value) < MIN_POINTS:
        raise ValueError(f"{SECTION}.max_points must be an integer >= {MIN_POINTS} or null, got {value!r}")
    return int(value)


def refine(source: np.ndarray, target: np.ndarray, T_init: np.ndarray, method: str,
           cfg: dict[str, Any], matches: tuple[np.ndarray, np.ndarray] | None = None) -> RefinementInfo:
    """Refine T_target_source from ``T_init`` with ICP ``method`` ('kiss_icp' or 'open3d').

    ``cfg`` is the preset's ``refinement`` section (keys ``max_correspondence_distance``, ``voxel_size``,
    ``max_iterations``, ``open3d_variant``, ``kiss_max_points_per_voxel``, ``kiss_convergence_criterion``,
    ``verify``, ``verify_support_radius``, ``verify_min_support``; optional ``max_points``: each cloud is capped
    at that many points after the voxels). ``matches`` (source points, target points,
    each (n, 3)) are the correspondences ``T_init`` was estimated from, for the support check of verification.
    Raises ValueError for an unknown method, a non-rigid T_init, clouds with too few finite points, or an ICP that
    diverged (a non-rigid result, or one that leaves no source point within a voxel of the target). A T_init
    that is rigid to RIGID_TOLERANCE has its rotation re-orthonormalised before ICP starts (``T_before`` records
    it as given).
    """
    if method not in METHODS:
        raise ValueError(f"unknown refinement method '{method}'; choose one of {', '.join(METHODS)}")
    T_before = np.asarray(T_init, dtype=np.float64)
    if not is_rigid(T_before, tol=RIGID_TOLERANCE):
        raise ValueError("T_init must be a finite 4x4 rigid transform")
    voxel_size = float(config_value(cfg, SECTION, "voxel_size"))
    max_distance = float(config_value(cfg, SECTION, "max_correspondence_distance"))
    if not voxel_size > 0 or not max_distance > 0:
        raise ValueError(f"refinement needs voxel_size > 0 and max_correspondence_distance > 0, got "
                         f"{voxel_size} and {max_distance}")
    max_points = refinement_max_points(cfg)
    source_down = _downsample(clean_cloud(source, "source", MIN_POINTS), voxel_size, False, max_points)
    target_down = _downsample(clean_cloud(target, "target", MIN_POINTS), voxel_size, True, max_points)
    for name, cloud in (("source", source_down), ("target", target_down)):
        if len(cloud.points) < MIN_POINTS:
            raise ValueError(f"{name} cloud has {len(cloud.points)} points after {voxel_size} m voxels, "
                             f"refinement needs at least {MIN_POINTS}")
    verify, support_radius, min_support = verification_settings(cfg)
    align = _align_kiss_icp if method == "kiss_icp" else _align_open3d
    T_start = _orthonormalised(T_before)
    T_icp = np.asarray(align(source_down, target_down, T_start, cfg), dtype=np.float64)
    if not is_rigid(T_icp, tol=RIGID_TOLERANCE):
        raise ValueError(f"{method} refinement returned a non-rigid transform")
    source_points, target_points = np.asarray(source_down.points), np.asarray(target_down.points)
    tree, reach = cKDTree(target_points), max(voxel_size, max_distance)
    at_start, at_icp = (_NearestTargets(tree, source_points, T, reach) for T in (T_start, T_icp))
    close_fit_before, close_fit_after = at_start.fraction_within(voxel_size), at_icp.fraction_within(voxel_size)
    if close_fit_after == 0.0:   # open3d's ICP without correspondences can wander off by 1e9 m
        raise ValueError(f"{method} refinement diverged: no source point within {voxel_size} m of the target")
    support_before = support_after = None
    if matches is not None:
        match_source, match_target = (np.asarray(points, dtype=np.float64) for points in matches)
        support_before, support_after = (_support(match_source, match_target, T, support_radius)
                                         for T in (T_start, T_icp))
    rejection = ""
    if verify and close_fit_after < close_fit_before:
        rejection = (f"it fits the clouds less closely ({close_fit_after:.3f} of the source within a voxel, against "
                     f"{close_fit_before:.3f} for the start)")
    elif verify and support_before is not None and support_after < min_support * support_before:
        rejection = (f"it leaves the learned matches ({support_after} within {support_radius} m, against "
                     f"{support_before} for the start; at least {min_support:.0%} must stay)")
    T_after, at_after = (T_start, at_start) if rejection else (T_icp, at_icp)
    covariance = _covariance_of_pairs(*at_after.pairs(target_points, np.asarray(target_down.normals), max_distance))
    delta = T_after @ invert_transform(T_before)
    return RefinementInfo(method=method, T_before=T_before, T_after=T_after,
                          fitness=at_after.fraction_within(max_distance), rmse=at_after.inlier_rmse(max_distance),
                          covariance=covariance,
                          translation_change=translation_error(T_after[:3, 3], T_before[:3, 3]),
                          rotation_change_deg=rotation_error_deg(delta[:3, :3], np.eye(3)),
                          close_fit_before=close_fit_before, close_fit_after=close_fit_after,
                          rejection=rejection, support_before=support_before, support_after=support_after)
