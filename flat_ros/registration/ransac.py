"""Correspondence RANSAC, two implementations of one contract (T_target_source and the inlier mask):

* :func:`ransac_correspondences` - open3d's ``registration_ransac_based_on_correspondence``, the paper's estimator.
  Hypotheses come from 3 random correspondences, pruned by open3d's edge-length (0.9) and distance checkers, and
  scored by the number of correspondences within ``distance``. In open3d 0.20 the criteria are
  ``RANSACConvergenceCriteria(max_iteration, confidence)``: RANSAC stops after ``max_iteration`` hypotheses or
  once the inlier ratio seen so far gives ``confidence`` of having drawn an all-inlier sample. open3d draws its
  samples on several threads from one shared generator, so which samples a run sees depends on the thread
  schedule: on hard inputs two runs on the same data can return different transforms.
* :func:`seeded_ransac_correspondences` - the same sampling, checks and stopping rule, drawn from a numpy
  generator seeded by ``seed`` in batches of fixed sizes: the same input and seed always give the same result,
  which a robot log can then be replayed against. Hypotheses are scored by MSAC (Torr and Zisserman 2000: the sum
  of squared residuals truncated at ``distance``, lower is better) instead of the inlier count, which prefers
  hypotheses that gather a few extra matches at the edge of the threshold. On the two real LiDAR pairs (outdoor
  preset, top 500 matches, 12 seeds each) this one returns 0.02 and 1.24 degrees for every seed; open3d's returns
  0.02-0.56 degrees on the clean pair and on the sparse one (71 matches, 13 true) registers for 8 of the 12 seeds
  (up to 13.5 degrees off). The presets that use RANSAC use this one.

Both refit the winner by least squares (Procrustes) on its inliers, which open3d itself does not do: open3d's
winner once, kept if it keeps as many inliers; the seeded winner up to :data:`LOCAL_ROUNDS` times, each refit kept
only if it lowers the MSAC cost. On the synthetic KITTI-protocol test set of the outdoor preset both register
every pair; the seeded one with a mean error of 0.52 degrees / 0.14 m, open3d's 0.64 degrees / 0.16 m.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import open3d as o3d
import torch

from flat_ros.geometry.preprocess import finite_points
from flat_ros.registration.procrustes import weighted_procrustes

o3reg = o3d.pipelines.registration

#: Edge-length ratio tolerated between the source and target triangles of a sample (open3d's usual 0.9).
EDGE_LENGTH_RATIO = 0.9
#: Samples drawn and checked together by the seeded RANSAC: the first batch, then twice as many each time up to
#: the largest. Part of its definition (the stopping test runs between batches), so fixed rather than configurable.
#: Small first batches stop early where most matches are inliers (a few dozen samples suffice, and scoring each
#: costs a pass over all matches); large later ones mean few numpy calls per sample where they are not (50 000
#: samples on 462 matches: 44 ms in batches of 1024, 110 ms in batches of 128; open3d's threaded RANSAC 80 ms).
SEEDED_FIRST_BATCH = 64
SEEDED_MAX_BATCH = 1024
#: Residuals (hypotheses x correspondences) evaluated at once when scoring a batch: about 50 MB of float64.
SCORE_ENTRIES = 2_000_000
#: Rounding slack (m, absolute) of the edge-length form of the distance check (:func:`_edges_agree`), so that it
#: never prunes a sample the check itself would keep: ample for float64 coordinates up to about 1e5 m.
LENGTH_SLACK = 1e-9
#: Least-squares refits of the seeded RANSAC's winner on its inliers, each kept only if it lowers the MSAC cost.
LOCAL_ROUNDS = 5


def ransac_correspondences(source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                           distance: float, max_iterations: int, confidence: float, seed: int = 0
                           ) -> tuple[np.ndarray, np.ndarray]:
    """T_target_source (4, 4) float64 and the inlier mask (n,) from correspondences source[i] -> target[i], by
    open3d's RANSAC (see the module docstring: not repeatable on hard inputs).

    Config: ``estimation.ransac_distance``, ``estimation.ransac_max_iterations``, ``estimation.ransac_confidence``.
    ``seed`` seeds open3d's random generator.
    """
    src, tgt = _checked(source, target, distance, max_iterations, confidence)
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
    return _refit(np.asarray(result.transformation, dtype=np.float64), src, tgt, distance,
                  lambda inliers, _: -float(inliers.sum()), rounds=1)


def seeded_ransac_correspondences(source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                                  distance: float, max_iterations: int, confidence: float, seed: int = 0
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """The contract of :func:`ransac_correspondences`, repeatable: a function of the input and ``seed`` only.

    Samples of 3 distinct correspondences are drawn in batches (:data:`SEEDED_FIRST_BATCH` doubling up to
    :data:`SEEDED_MAX_BATCH`); a sample survives when every edge of its source triangle is within
    :data:`EDGE_LENGTH_RATIO` of the matching target edge and its Procrustes transform maps all 3 within
    ``distance``. Survivors are scored by their MSAC cost over all correspondences, the first best kept. RANSAC
    stops after ``max_iterations`` samples (pruned ones count, as in open3d) or once
    ``1 - (1 - w^3)^samples >= confidence`` for the inlier ratio w of the best hypothesis so far.
    """
    src, tgt = _checked(source, target, distance, max_iterations, confidence)
    rng = np.random.default_rng(int(seed))
    best_T, best_cost, drawn = np.eye(4), math.inf, 0
    needed, batch = float(max_iterations), SEEDED_FIRST_BATCH
    while drawn < min(needed, max_iterations):
        batch = min(batch, max_iterations - drawn)
        candidate = _best_hypothesis(src, tgt, _distinct_triples(rng, len(src), batch), distance)
        drawn += batch
        batch = min(2 * batch, SEEDED_MAX_BATCH)
        if candidate is not None and candidate[1] < best_cost:
            best_T, best_cost = candidate
            needed = samples_needed(float((_distances(best_T, src, tgt) < distance).mean()), confidence)
    return _refit(best_T, src, tgt, distance, lambda _, residuals: _msac_cost(residuals, distance),
                  rounds=LOCAL_ROUNDS)


def _best_hypothesis(source: np.ndarray, target: np.ndarray, samples: np.ndarray, distance: float
                     ) -> tuple[np.ndarray, float] | None:
    """The transform of the samples that pass both checks with the lowest MSAC cost over all correspondences (the
    first of equals), and that cost; None when no sample passes."""
    sample_source, sample_target = source[samples], target[samples]
    agree = _edges_agree(sample_source, sample_target, distance)
    if not agree.any():
        return None
    sample_source, sample_target = sample_source[agree], sample_target[agree]
    transforms = weighted_procrustes(torch.from_numpy(sample_source), torch.from_numpy(sample_target)).numpy()
    transforms = transforms[_residuals(transforms, sample_source, sample_target).max(axis=1) < distance]
    if not len(transforms):
        return None
    rows = max(1, SCORE_ENTRIES // len(source))        # hypotheses scored per step: bounded memory for large n
    costs = np.concatenate([_msac_cost(_residuals(transforms[start:start + rows], source[None], target[None]),
                                       distance) for start in range(0, len(transforms), rows)])
    winner = int(np.argmin(costs))
    return transforms[winner], float(costs[winner])


def _checked(source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor, distance: float,
             max_iterations: int, confidence: float) -> tuple[np.ndarray, np.ndarray]:
    """Finite float64 (n, 3) copies of the correspondences, after validating them and the settings."""
    src = finite_points(source, "source")
    tgt = finite_points(target, "target")
    if src.shape != tgt.shape:
        raise ValueError(f"source and target must have the same shape, got {src.shape} and {tgt.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"RANSAC needs at least 3 correspondences, got {src.shape[0]}")
    if not distance > 0 or max_iterations < 1 or not 0.0 < confidence < 1.0:
        raise ValueError("need distance > 0, max_iterations >= 1 and 0 < confidence < 1, got "
                         f"{distance}, {max_iterations}, {confidence}")
    return src, tgt


def _distinct_triples(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """(count, 3) samples of 3 distinct indices in [0, n), uniformly distributed."""
    first = rng.integers(0, n, size=count)
    second = (first + rng.integers(1, n, size=count)) % n
    third = rng.integers(0, n - 2, size=count)
    low, high = np.minimum(first, second), np.maximum(first, second)
    third = third + (third >= low)
    third = third + (third >= high)
    return np.stack([first, second, third], axis=1)


#: The edges of a sample's triangle, corner i to corner _NEXT_CORNER[i].
_NEXT_CORNER = np.array([1, 2, 0])


def _edges_agree(sample_source: np.ndarray, sample_target: np.ndarray, distance: float) -> np.ndarray:
    """Which samples (B, 3, 3: the 3 source or target points of each) have each source edge within the edge-length
    ratio of its target edge, and within ``2 * distance`` of it in length. The second test is a necessary
    condition of the distance check, not a new one: a rigid map keeps the source edge's length, and puts both of
    its ends within ``distance`` of their partners only if the target edge's length differs from it by less than
    ``2 * distance`` (triangle inequality). It prunes before the Procrustes fits (the SVDs are most of a batch's
    time) only samples that check would reject."""
    d_src = np.sqrt(np.square(sample_source - sample_source[:, _NEXT_CORNER]).sum(axis=2))
    d_tgt = np.sqrt(np.square(sample_target - sample_target[:, _NEXT_CORNER]).sum(axis=2))
    agree = ((d_src >= EDGE_LENGTH_RATIO * d_tgt) & (d_tgt >= EDGE_LENGTH_RATIO * d_src)
             & (np.abs(d_src - d_tgt) < 2.0 * distance + LENGTH_SLACK))
    return agree.all(axis=1)


def _residuals(transforms: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(B, n) distances between T_b source and target; source/target (B or 1, n, 3). One batched (3 x 4) @ (4 x n)
    product per transform on homogeneous points, coordinates along the rows: about 18 times faster on a CPU than
    an einsum over (B, n, 3), which the scoring of every RANSAC hypothesis against all matches spends most on."""
    homogeneous = np.concatenate([source, np.ones(source.shape[:-1] + (1,))], axis=-1).transpose(0, 2, 1)
    offsets = np.matmul(transforms[:, :3, :], homogeneous) - target.transpose(0, 2, 1)
    return np.sqrt(np.square(offsets).sum(axis=1))


def samples_needed(inlier_ratio: float, confidence: float) -> float:
    """Samples after which an all-inlier sample has been drawn with ``confidence`` (open3d's stopping rule)."""
    p_good = inlier_ratio ** 3
    if p_good >= 1.0:
        return 1.0
    if p_good <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - p_good)


def _msac_cost(residuals: np.ndarray, distance: float) -> np.ndarray:
    """MSAC cost of each row of residuals: squared residuals truncated at ``distance``, summed (lower is better)."""
    return np.square(np.minimum(residuals, distance)).sum(axis=-1)


def _refit(transform: np.ndarray, source: np.ndarray, target: np.ndarray, distance: float,
           cost: Callable[[np.ndarray, np.ndarray], float], rounds: int) -> tuple[np.ndarray, np.ndarray]:
    """``transform`` refitted by Procrustes on its inliers, up to ``rounds`` times while that does not raise
    ``cost(inlier mask, residuals)``; the result and its inlier mask."""
    residuals = _distances(transform, source, target)
    for _ in range(rounds):
        inliers = residuals < distance
        if inliers.sum() < 3:
            break
        refit = weighted_procrustes(torch.from_numpy(source[inliers]), torch.from_numpy(target[inliers])).numpy()
        refit_residuals = _distances(refit, source, target)
        if cost(refit_residuals < distance, refit_residuals) > cost(inliers, residuals):
            break
        transform, residuals = refit, refit_residuals
        if np.array_equal(residuals < distance, inliers):
            break                                       # converged: the next refit would repeat this one
    return transform, residuals < distance


def _distances(transform: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(n,) distances between ``transform`` applied to each source point and its target partner."""
    return np.linalg.norm(source @ transform[:3, :3].T + transform[:3, 3] - target, axis=1)
