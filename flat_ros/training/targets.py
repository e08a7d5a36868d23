"""Ground truth for training, computed from a pair and its ``T_target_source`` alone (never from the network).

* ``coarse_overlap_targets``: the paper's eq. 10, the overlap ratio r_ij = the fraction of the points of patch
  G_p_i (moved by the ground truth) that have a partner in patch G_q_j closer than r_p. It weights the coarse
  cross-entropy (eq. 11).
* ``point_overlap_targets``: whether each point has any partner in the other cloud within r_p (the targets of the
  overlap heads).
* ``gt_patch_pairs``: the superpoint pairs whose patches overlap, which supervise fine matching during training.

Everything is sparse: a KD-tree finds the point pairs within r_p, and sparse membership matrices turn them into
patch-pair counts, so the cost grows with the number of close point pairs, never with Ns x Ms x K x K.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import sparse
from scipy.spatial import cKDTree

from flat_ros.geometry.preprocess import finite_points
from flat_ros.geometry.transforms import GT_RIGIDITY_TOLERANCE, apply_transform, is_rigid

ArrayLike = np.ndarray | torch.Tensor


@dataclass
class OverlapTargets:
    """Every overlap target of a pair (P = source, Q = target), as tensors on the device of the inputs."""

    coarse: torch.Tensor          # (Ns, Ms) float: r_ij of eq. 10
    superpoint_p: torch.Tensor    # (Ns,) bool: patch i overlaps some patch of Q
    superpoint_q: torch.Tensor    # (Ms,) bool: patch j overlaps some patch of P
    fine_p: torch.Tensor          # (Nf,) bool: fine point of P has a partner in Q within r_p
    fine_q: torch.Tensor          # (Mf,) bool: fine point of Q has a partner in P within r_p


def _transform(T: ArrayLike) -> np.ndarray:
    """The ground-truth 4x4 as float64, checked to be a rigid transform."""
    arr = T.detach().cpu().numpy() if isinstance(T, torch.Tensor) else np.asarray(T)
    arr = arr.astype(np.float64)
    if not is_rigid(arr, tol=GT_RIGIDITY_TOLERANCE):
        raise ValueError(f"T_target_source must be a finite 4x4 rigid transform, got {arr.tolist()}")
    return arr


def _radius(radius: float) -> float:
    """r_p as a float, or a ValueError when it is not a positive number."""
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"positive_radius must be a positive number of metres, got {radius}")
    return float(radius)


def _memberships(index: ArrayLike, mask: ArrayLike, num_points: int,
                 name: str) -> tuple[np.ndarray, np.ndarray, int]:
    """(patch, point) index pairs of the valid entries of an (Ns, K) patch table padded with ``num_points``,
    and Ns."""
    idx = index.detach().cpu().numpy() if isinstance(index, torch.Tensor) else np.asarray(index)
    valid = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
    if idx.ndim != 2 or valid.shape != idx.shape:
        raise ValueError(f"{name}: patch index and mask must both be (Ns, K), got {idx.shape} and {valid.shape}")
    if valid.dtype != np.bool_:
        raise ValueError(f"{name}: the mask must be boolean, got dtype {valid.dtype}")
    patch, slot = np.nonzero(valid)
    point = idx[patch, slot].astype(np.int64)
    if point.size and (point.min() < 0 or point.max() >= num_points):
        raise ValueError(f"{name}: masked-in entries must index the {num_points} fine points, found "
                         f"{point.min()}..{point.max()}")
    return patch, point, idx.shape[0]


def _close_pairs(moved_p: np.ndarray, points_q: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (p, q) with |moved_p[p] - points_q[q]| < radius (strict, as eq. 10), found by KD-trees."""
    if len(moved_p) == 0 or len(points_q) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs = cKDTree(moved_p).sparse_distance_matrix(cKDTree(points_q), radius, output_type="ndarray")
    keep = pairs["v"] < radius
    return pairs["i"][keep].astype(np.int64), pairs["j"][keep].astype(np.int64)


def _device(reference: ArrayLike) -> torch.device:
    """Where the outputs go: the device of a tensor input, else the CPU."""
    return reference.device if isinstance(reference, torch.Tensor) else torch.device("cpu")


def _patch_overlap(close_p: np.ndarray, close_q: np.ndarray, num_p_points: int, num_q_points: int,
                   patches_p: tuple[np.ndarray, np.ndarray, int],
                   patches_q: tuple[np.ndarray, np.ndarray, int]) -> np.ndarray:
    """r_ij (Ns, Ms) from the close point pairs and the (patch, point) memberships, with sparse products."""
    patch_p, member_p, num_p = patches_p
    patch_q, member_q, num_q = patches_q
    near = sparse.csr_matrix((np.ones(len(close_p)), (close_p, close_q)), shape=(num_p_points, num_q_points))
    in_q = sparse.csr_matrix((np.ones(len(member_q)), (member_q, patch_q)), shape=(num_q_points, num_q))
    has_partner = near @ in_q                       # (Nf, Ms): partners of point p inside patch j
    has_partner.data[:] = 1.0                       # a point counts once, however many partners it has
    in_p = sparse.csr_matrix((np.ones(len(member_p)), (patch_p, member_p)), shape=(num_p, num_p_points))
    counts = np.asarray((in_p @ has_partner).todense(), dtype=np.float64)
    sizes = np.bincount(patch_p, minlength=num_p).astype(np.float64)
    return np.divide(counts, sizes[:, None], out=np.zeros_like(counts), where=sizes[:, None] > 0)


def coarse_overlap_targets(fine_p: ArrayLike, fine_q: ArrayLike, patch_idx_p: ArrayLike, mask_p: ArrayLike,
                           patch_idx_q: ArrayLike, mask_q: ArrayLike, T: ArrayLike,
                           positive_radius: float) -> torch.Tensor:
    """Eq. 10: r_ij = |{p in G_p_i : min_{q in G_q_j} |T p - q| < r_p}| / |G_p_i|, as an (Ns, Ms) float tensor.

    ``patch_idx_*`` are (Ns, K) / (Ms, K) indices into the fine points, padded (with Nf / Mf) where the mask is
    False. A patch without valid members has r = 0 in its row. The ratio counts points of P's patch, so r is not
    symmetric; ``r_ij > 0`` is (a close pair is close from either side).
    """
    return overlap_targets(fine_p, fine_q, patch_idx_p, mask_p, patch_idx_q, mask_q, T, positive_radius).coarse


def point_overlap_targets(points_p: ArrayLike, points_q: ArrayLike, T: ArrayLike,
                          positive_radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point ground-truth overlap: (N,) and (M,) bool, True where a partner in the other cloud is < r_p away."""
    radius = _radius(positive_radius)
    p, q = finite_points(points_p, "points_p"), finite_points(points_q, "points_q")
    close_p, close_q = _close_pairs(apply_transform(_transform(T), p), q, radius)
    return _flags(close_p, len(p), points_p), _flags(close_q, len(q), points_q)


def _flags(indices: np.ndarray, size: int, reference: ArrayLike) -> torch.Tensor:
    """A (size,) bool tensor, True at ``indices``, on the device of ``reference``."""
    flags = np.zeros(size, dtype=bool)
    flags[indices] = True
    return torch.as_tensor(flags, device=_device(reference))


def overlap_targets(fine_p: ArrayLike, fine_q: ArrayLike, patch_idx_p: ArrayLike, mask_p: ArrayLike,
                    patch_idx_q: ArrayLike, mask_q: ArrayLike, T: ArrayLike,
                    positive_radius: float) -> OverlapTargets:
    """All targets of a pair from one KD-tree search: r_ij, superpoint overlap (rows / columns of r with r > 0,
    since a close pair is close from either side) and the per-point fine overlap."""
    radius = _radius(positive_radius)
    points_p, points_q = finite_points(fine_p, "fine_p"), finite_points(fine_q, "fine_q")
    patches_p = _memberships(patch_idx_p, mask_p, len(points_p), "patch_idx_p")
    patches_q = _memberships(patch_idx_q, mask_q, len(points_q), "patch_idx_q")
    close_p, close_q = _close_pairs(apply_transform(_transform(T), points_p), points_q, radius)
    ratio = _patch_overlap(close_p, close_q, len(points_p), len(points_q), patches_p, patches_q)
    coarse = torch.as_tensor(ratio, dtype=torch.float32, device=_device(fine_p))
    positive = coarse > 0
    return OverlapTargets(coarse, positive.any(dim=1), positive.any(dim=0), _flags(close_p, len(points_p), fine_p),
                          _flags(close_q, len(points_q), fine_q))


def gt_patch_pairs(coarse: torch.Tensor, max_pairs: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """The superpoint pairs (B, 2) with r_ij > 0, a random subset of ``max_pairs`` when there are more.

    These are the ground-truth coarse matches that supervise fine matching during training (the network's own
    coarse matches are unreliable early in training). ``generator`` is a CPU generator (for reproducible
    subsets). Raises ValueError when no patch pair overlaps.
    """
    if coarse.ndim != 2:
        raise ValueError(f"coarse overlap targets must be (Ns, Ms), got shape {tuple(coarse.shape)}")
    if max_pairs < 1:
        raise ValueError(f"max_pairs must be at least 1, got {max_pairs}")
    pairs = torch.nonzero(coarse > 0)
    if pairs.shape[0] == 0:
        raise ValueError("no patch pair overlaps under the ground truth: the pair cannot supervise fine matching")
    if pairs.shape[0] > max_pairs:
        order = torch.randperm(pairs.shape[0], generator=generator)[:max_pairs].to(pairs.device)
        pairs = pairs[order]
    return pairs
