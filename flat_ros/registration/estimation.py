"""Robust transform estimation from learned correspondences: the two estimators of FLAT_SPEC item 9 behind one
call, so the registrar, validation and benchmarks pick them by the preset's ``estimation.method``: ``lgr``,
``ransac`` (open3d's, the paper's) or ``seeded_ransac`` (the same RANSAC, repeatable: see
:mod:`flat_ros.registration.ransac`)."""
from __future__ import annotations

from typing import Any

import numpy as np

from flat_ros.registration.lgr import local_to_global
from flat_ros.registration.ransac import ransac_correspondences, seeded_ransac_correspondences
from flat_ros.registration.result import Correspondences, consensus_of

ESTIMATORS = ("lgr", "ransac", "seeded_ransac")


def estimate_transform(corr: Correspondences, patch_index: np.ndarray, cfg: dict[str, Any],
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(T_target_source, inlier mask, inlier RMSE) or None when there are too few consistent correspondences.

    ``cfg`` is the preset's ``estimation`` section; an estimate with fewer than 3 inliers counts as a failure.
    """
    method = cfg["method"]
    if method not in ESTIMATORS:
        raise ValueError(f"estimation.method must be one of {ESTIMATORS}, got '{method}'")
    if len(corr) < 3:
        return None
    if method == "lgr":
        T, inliers = local_to_global(corr.source, corr.target, corr.scores, patch_index,
                                     float(cfg["acceptance_radius"]), int(cfg["lgr_rounds"]),
                                     int(cfg["lgr_min_correspondences"]))
    else:
        T, inliers = _ransac(corr, cfg, seed, seeded=method == "seeded_ransac")
    inliers = np.asarray(inliers, dtype=bool)
    if inliers.sum() < 3 or not np.isfinite(T).all():
        return None
    residual = corr.residuals(T)[inliers]
    return T, inliers, float(np.sqrt(np.mean(residual ** 2)))


def _ransac(corr: Correspondences, cfg: dict[str, Any], seed: int, seeded: bool) -> tuple[np.ndarray, np.ndarray]:
    """Correspondence RANSAC (open3d's, or the seeded one) on the ``ransac_top_k`` highest-scored correspondences
    (0: all of them), and the inlier mask of its transform over ALL correspondences (residual below
    ``ransac_distance``).

    Restricting the hypotheses to the best-scored matches is the paper's sampled protocol (5000 ... 250
    correspondences); with weights trained for a short time it registers more pairs than RANSAC on everything.
    """
    distance, top_k = float(cfg["ransac_distance"]), int(cfg["ransac_top_k"])
    if top_k < 0:
        raise ValueError(f"estimation.ransac_top_k must be >= 0 (0: all correspondences), got {top_k}")
    source, target = corr.source, corr.target
    if 0 < top_k < len(corr):
        keep = np.argsort(-np.asarray(corr.scores), kind="stable")[:top_k]
        source, target = source[keep], target[keep]
    ransac = seeded_ransac_correspondences if seeded else ransac_correspondences
    T, _ = ransac(source, target, distance, int(cfg["ransac_max_iterations"]), float(cfg["ransac_confidence"]),
                  seed=seed)
    return T, corr.residuals(T) < distance


#: A further hypothesis leaves out the matches within this many ``ransac_distance`` of the hypotheses before it.
HYPOTHESIS_EXCLUSION = 3.0


def sequential_estimates(corr: Correspondences, patch_index: np.ndarray, cfg: dict[str, Any], count: int,
                         exclude: list[np.ndarray] | tuple[np.ndarray, ...] = (), seed: int = 0
                         ) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Up to ``count`` estimates in the format of :func:`estimate_transform`, each from the matches the ones before
    it (and the transforms in ``exclude``) leave: a match within HYPOTHESIS_EXCLUSION x ``ransac_distance`` of a
    hypothesis is spent. Why: on a pair whose best consensus is wrong (a slide along a street) the right pose is
    often the next one; something else (the heading search's fit) must choose. The first estimate over all matches
    is exactly ``estimate_transform``'s; the inlier masks and RMSEs of later ones cover all the matches too.
    """
    if count < 1:
        return []
    reach = HYPOTHESIS_EXCLUSION * float(cfg["ransac_distance"])
    keep = np.ones(len(corr), dtype=bool)
    for T in exclude:
        keep &= corr.residuals(T) >= reach
    estimates: list[tuple[np.ndarray, np.ndarray, float]] = []
    while len(estimates) < count and keep.sum() >= 3:
        subset = Correspondences(corr.source[keep], corr.target[keep], np.asarray(corr.scores)[keep])
        estimate = estimate_transform(subset, np.asarray(patch_index)[keep], cfg, seed=seed)
        if estimate is None:
            break
        residual = corr.residuals(estimate[0])
        if not keep.all():
            estimate = (estimate[0], *consensus_of(residual, float(cfg["ransac_distance"])))
        estimates.append(estimate)
        keep &= residual >= reach
    return estimates
