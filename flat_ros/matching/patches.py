"""Point-to-node grouping (CoFiNet / GeoTransformer; the paper's G_p): patches of fine points around superpoints.

Every fine point joins its nearest superpoint (a tie goes to one of the tied superpoints, chosen by the KD-tree);
each superpoint's patch keeps its K nearest members, nearest first. A KD-tree over the superpoints answers one
nearest-neighbour query per fine point, so memory stays O(Nf + Ns * K): the dense Nf x Ns distance matrix of the
reference implementation (out of memory on LiDAR-size inputs) is never built.

Padding convention: a patch with fewer than K members is filled with the index ``Nf`` (one past the last fine
point, i.e. the "shadow" row a caller appends to its point and feature arrays) and ``mask`` is False there. A
superpoint that no fine point is nearest to gets an all-False mask row.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from flat_ros.geometry.preprocess import finite_points


def group_points(fine_points: torch.Tensor | np.ndarray, superpoints: torch.Tensor | np.ndarray,
                 num_points_in_patch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Patch indices (Ns, K) into the fine points (padded with Nf) and their validity mask (Ns, K).

    Returned as int64 / bool tensors on the device of ``superpoints`` when it is a tensor, else on the CPU.
    """
    fine = finite_points(fine_points, "fine_points")
    nodes = finite_points(superpoints, "superpoints")
    if num_points_in_patch < 1:
        raise ValueError(f"num_points_in_patch must be >= 1, got {num_points_in_patch}")
    if nodes.shape[0] == 0:
        raise ValueError("superpoints is empty: there is nothing to group the fine points around")
    num_fine, num_nodes, k = fine.shape[0], nodes.shape[0], int(num_points_in_patch)
    indices = np.full((num_nodes, k), num_fine, dtype=np.int64)
    if num_fine:
        distance, owner = cKDTree(nodes).query(fine, k=1)
        order = np.lexsort((distance, owner))  # by owner, then nearest first
        owner_sorted = owner[order]
        group_start = np.searchsorted(owner_sorted, owner_sorted, side="left")
        rank = np.arange(num_fine) - group_start
        keep = rank < k
        indices[owner_sorted[keep], rank[keep]] = order[keep]
    device = superpoints.device if isinstance(superpoints, torch.Tensor) else torch.device("cpu")
    index_tensor = torch.from_numpy(indices).to(device)
    return index_tensor, index_tensor < num_fine


def trim_patch_padding(index: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The patch table without its all-padding columns: (Ns, W) with W the size of the largest patch (at least 1).

    Members fill the leading slots of each row (nearest first), so the columns past the widest patch hold only
    padding. Every consumer masks padding out of its softmaxes, sums and marginals, so dropping those columns
    changes no value and saves the work on them: indoor patches hold about 15 of K = 64 members on average.
    """
    width = max(int(mask.sum(dim=1).max()), 1) if mask.numel() else 1
    return index[:, :width], mask[:, :width]
