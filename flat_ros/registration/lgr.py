"""Local-to-global registration (GeoTransformer's LGR) from patch-grouped fine correspondences.

1. Local: every patch pair with at least ``min_correspondences`` correspondences yields one hypothesis, the
   score-weighted Procrustes fit of its own correspondences; all hypotheses are solved in one batched SVD.
2. Global: each hypothesis is scored by the number of *all* correspondences it maps within
   ``acceptance_radius``; the best one wins (ties: the first patch pair).
3. Refinement: ``rounds`` times, the inliers of the current estimate are refitted with weights score x inlier.

When no patch pair has enough correspondences (but the whole set has at least 3), the single hypothesis is the
weighted fit of all correspondences. The inlier mask returned is that of the final transform.
"""
from __future__ import annotations

import numpy as np
import torch

from flat_ros.registration.procrustes import MIN_TOTAL_WEIGHT, weighted_procrustes

#: Upper bound on hypotheses x correspondences residuals evaluated at once (memory: 8 bytes each).
_RESIDUAL_CHUNK = 4_000_000


def _residual_features(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-correspondence factors (n, 17) of the expanded squared residual: p, q, q p^T, |p|^2 + |q|^2, 1."""
    outer = (target[:, :, None] * source[:, None, :]).reshape(-1, 9)
    squared = (source * source).sum(dim=1, keepdim=True) + (target * target).sum(dim=1, keepdim=True)
    return torch.cat([source, target, outer, squared, torch.ones_like(squared)], dim=1)


def _squared_residuals(transforms: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """|R p + t - q|^2 of every correspondence under every transform (H, 4, 4): shape (H, n).

    Expanded as 2 (R^T t).p - 2 t.q - 2 <R, q p^T> + (|p|^2 + |q|^2) + |t|^2, i.e. a single (H, 17) x (17, n)
    product: no (H, n, 3) tensor of moved points is formed. float64 keeps the cancellation harmless (it can make a
    zero residual come out as a tiny negative number, which compares correctly).
    """
    rotation, translation = transforms[:, :3, :3], transforms[:, :3, 3]
    coefficients = torch.cat([2.0 * torch.einsum("hji,hj->hi", rotation, translation), -2.0 * translation,
                              -2.0 * rotation.reshape(-1, 9), torch.ones_like(translation[:, :1]),
                              (translation * translation).sum(dim=1, keepdim=True)], dim=1)
    return coefficients @ features.T


def _count_inliers(transforms: torch.Tensor, features: torch.Tensor, radius: float) -> torch.Tensor:
    """Inlier count (H,) of each hypothesis, evaluated in chunks of hypotheses to bound memory."""
    step = max(1, _RESIDUAL_CHUNK // max(features.shape[0], 1))
    counts = [(_squared_residuals(transforms[i:i + step], features) < radius ** 2).sum(dim=1)
              for i in range(0, transforms.shape[0], step)]
    return torch.cat(counts)


def _patch_batches(source: torch.Tensor, target: torch.Tensor, scores: torch.Tensor, pair_index: torch.Tensor,
                   min_correspondences: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Correspondences regrouped per patch pair as padded (H, L, 3), (H, L, 3), weights (H, L).

    Only pairs with at least ``min_correspondences`` members are kept (H of them); padding has weight 0.
    """
    pairs, inverse, counts = torch.unique(pair_index, return_inverse=True, return_counts=True)
    order = torch.argsort(inverse, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(order.shape[0], device=source.device) - starts[inverse[order]]
    length = int(counts.max())
    src = source.new_zeros(pairs.shape[0], length, 3)
    tgt = target.new_zeros(pairs.shape[0], length, 3)
    weight = scores.new_zeros(pairs.shape[0], length)
    src[inverse[order], slot] = source[order]
    tgt[inverse[order], slot] = target[order]
    weight[inverse[order], slot] = scores[order]
    keep = counts >= min_correspondences
    return src[keep], tgt[keep], weight[keep]


def local_to_global(source: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray,
                    scores: torch.Tensor | np.ndarray, pair_index: torch.Tensor | np.ndarray,
                    acceptance_radius: float, rounds: int, min_correspondences: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """T_target_source (4, 4) float64 and the inlier mask (n,) from n correspondences source[i] -> target[i].

    ``scores`` (n,) >= 0 weigh the fits; ``pair_index`` (n,) names the patch pair of each correspondence. Config:
    ``estimation.acceptance_radius``, ``estimation.lgr_rounds``, ``estimation.lgr_min_correspondences``.
    Computed on the device of ``source`` when it is a tensor.
    """
    src = torch.as_tensor(source).to(torch.float64)
    device = src.device
    tgt = torch.as_tensor(target, device=device).to(torch.float64)
    weight = torch.as_tensor(scores, device=device).to(torch.float64)
    pairs = torch.as_tensor(pair_index, device=device).to(torch.int64)
    if src.ndim != 2 or src.shape[1] != 3 or tgt.shape != src.shape:
        raise ValueError(f"source and target must both be (n, 3), got {tuple(src.shape)} and {tuple(tgt.shape)}")
    n = src.shape[0]
    if tuple(weight.shape) != (n,) or tuple(pairs.shape) != (n,):
        raise ValueError(f"scores and pair_index must have shape ({n},), got {tuple(weight.shape)} and "
                         f"{tuple(pairs.shape)}")
    if n < 3:
        raise ValueError(f"local-to-global registration needs at least 3 correspondences, got {n}")
    if not acceptance_radius > 0 or rounds < 0 or min_correspondences < 3:
        raise ValueError("need acceptance_radius > 0, rounds >= 0 and min_correspondences >= 3, got "
                         f"{acceptance_radius}, {rounds}, {min_correspondences}")

    if not (torch.isfinite(src).all() and torch.isfinite(tgt).all() and torch.isfinite(weight).all()):
        raise ValueError("local-to-global registration got NaN or infinite points or scores")
    if (weight < 0).any():
        raise ValueError("local-to-global registration needs non-negative scores")
    # Centred copies keep the expanded residuals well conditioned even for clouds far from their frame's origin.
    source_centre, target_centre = src.mean(dim=0), tgt.mean(dim=0)
    src, tgt = src - source_centre, tgt - target_centre

    patch_src, patch_tgt, patch_w = _patch_batches(src, tgt, weight, pairs, min_correspondences)
    if patch_src.shape[0]:
        hypotheses = weighted_procrustes(patch_src, patch_tgt, patch_w)
    else:
        hypotheses = weighted_procrustes(src, tgt, weight)[None]
    features = _residual_features(src, tgt)
    best = int(_count_inliers(hypotheses, features, acceptance_radius).argmax())
    transform = hypotheses[best]

    def inliers_of(candidate: torch.Tensor) -> torch.Tensor:
        return _squared_residuals(candidate[None], features)[0] < acceptance_radius ** 2

    for _ in range(rounds):
        inliers = inliers_of(transform)
        if int(inliers.sum()) < 3 or float((weight * inliers).sum()) <= MIN_TOTAL_WEIGHT:
            break
        transform = weighted_procrustes(src, tgt, weight * inliers)
    inliers = inliers_of(transform)
    result = transform.clone()
    result[:3, 3] = transform[:3, 3] + target_centre - transform[:3, :3] @ source_centre
    return result.cpu().numpy(), inliers.cpu().numpy()
