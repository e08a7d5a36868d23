"""Batched weighted Procrustes (Kabsch): the rigid T minimising sum_i w_i |R p_i + t - q_i|^2.

Used by local-to-global registration (one hypothesis per patch pair, all solved in one batched SVD) and to refit
RANSAC's estimate on its inliers. Solved in float64 whatever the input dtype, because the cross-covariance of
nearby points loses digits in float32.

Defined results where the problem is not: when the weights of a problem sum to (numerically) zero the transform is
the identity; when the points are degenerate (collinear, coincident) the SVD still returns a proper rotation
(reflections are always fixed), just not a unique one. Gradients are not supported through degenerate SVDs.
"""
from __future__ import annotations

import torch

#: Total weight below which a problem has no data and the identity is returned.
MIN_TOTAL_WEIGHT = 1e-9


def weighted_procrustes(source: torch.Tensor, target: torch.Tensor,
                        weights: torch.Tensor | None = None) -> torch.Tensor:
    """Rigid transforms (B, 4, 4) mapping source (B, N, 3) onto target (B, N, 3) under weights (B, N) >= 0.

    Unbatched input (N, 3) / (N,) gives a single (4, 4). ``weights=None`` weighs all points equally. Returned in
    float64 on the input's device.
    """
    unbatched = source.ndim == 2
    if unbatched:
        source, target = source[None], target[None]
        weights = None if weights is None else weights[None]
    if source.ndim != 3 or source.shape[-1] != 3 or source.shape != target.shape:
        raise ValueError("source and target must both have shape (B, N, 3) or (N, 3), got "
                         f"{tuple(source.shape)} and {tuple(target.shape)}")
    src = source.to(torch.float64)
    tgt = target.to(torch.float64)
    if not (torch.isfinite(src).all() and torch.isfinite(tgt).all()):
        raise ValueError("weighted_procrustes got NaN or infinite points or weights")
    # equal weights: plain means, and every problem has data (fewer ops: RANSAC fits its samples by the thousand)
    if weights is None and src.shape[1]:
        src_centre, tgt_centre = src.mean(dim=1), tgt.mean(dim=1)
        cross = torch.bmm((src - src_centre[:, None]).transpose(1, 2), tgt - tgt_centre[:, None])
        has_data = None                  # no problem without data: no identity to substitute
    else:
        if weights is None:
            weights = torch.ones(src.shape[:2], dtype=torch.float64, device=src.device)
        if tuple(weights.shape) != tuple(src.shape[:2]):
            raise ValueError(f"weights must have shape {tuple(src.shape[:2])}, got {tuple(weights.shape)}")
        w = weights.to(torch.float64)
        if not torch.isfinite(w).all():
            raise ValueError("weighted_procrustes got NaN or infinite points or weights")
        if (w < 0).any():
            raise ValueError("weighted_procrustes needs non-negative weights")
        total = w.sum(dim=1, keepdim=True)
        has_data = total[:, 0] > MIN_TOTAL_WEIGHT
        w = w / total.clamp(min=MIN_TOTAL_WEIGHT)
        src_centre = (w[:, :, None] * src).sum(dim=1)
        tgt_centre = (w[:, :, None] * tgt).sum(dim=1)
        cross = torch.bmm((w[:, :, None] * (src - src_centre[:, None])).transpose(1, 2), tgt - tgt_centre[:, None])
    u, _, vh = torch.linalg.svd(cross)
    v = vh.transpose(1, 2)
    v = torch.cat([v[:, :, :2], v[:, :, 2:] * _det3(v @ u.transpose(1, 2))[:, None, None]], dim=2)
    rotation = v @ u.transpose(1, 2)     # reflections fixed: the last singular direction flipped where det < 0
    translation = tgt_centre - torch.einsum("bij,bj->bi", rotation, src_centre)

    last_row = rotation.new_zeros(src.shape[0], 1, 4)
    last_row[:, :, 3] = 1.0
    transform = torch.cat([torch.cat([rotation, translation[:, :, None]], dim=2), last_row], dim=1)
    if has_data is not None:
        identity = torch.eye(4, dtype=torch.float64, device=src.device).expand_as(transform)
        transform = torch.where(has_data[:, None, None], transform, identity)
    return transform[0] if unbatched else transform


def _det3(matrices: torch.Tensor) -> torch.Tensor:
    """Determinants of (B, 3, 3) matrices as the triple product of their rows: ``torch.det`` factorises each
    matrix (LU) and costs about 0.5 ms per small batch on CPU, most of a RANSAC hypothesis batch's time."""
    return (matrices[:, 0] * torch.linalg.cross(matrices[:, 1], matrices[:, 2], dim=-1)).sum(dim=-1)
