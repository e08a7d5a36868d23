"""The paper's training losses (Sec. 3.5): L = L_C + L_F, plus the overlap-score loss we add.

* ``coarse_matching_loss``: overlap-weighted cross-entropy on the Sinkhorn assignment (eq. 11). The weight of
  entry (i, j) is the ground-truth overlap ratio r_ij (eq. 10) on the N x M block and 0 on the dustbin row and
  column, so L_C = -sum W log Gamma / sum W.
* ``fine_circle_loss``: the circle loss on the fine features of ground-truth patch pairs, symmetric over P and Q.
* ``overlap_loss``: the paper feeds overlap scores to the decoder but never says how they are trained. We use a
  class-balanced binary cross-entropy against the ground-truth point overlap (as Predator does for its overlap
  scores): low-overlap pairs have far more negatives than positives, and an unbalanced BCE would learn "no
  overlap" everywhere.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

#: Floor under squared feature distances before the square root, so identical features give a finite gradient.
_DISTANCE_EPS = 1e-12


def _full_precision(tensor: torch.Tensor) -> torch.Tensor:
    """``tensor`` in float32 unless it is float64: half precision breaks sqrt near 0 and large exponents."""
    return tensor if tensor.dtype == torch.float64 else tensor.float()


def _no_autocast(device: torch.device) -> torch.autocast:
    """A region where mixed-precision autocast is off, so the losses are computed at full precision."""
    return torch.autocast(device_type=device.type, enabled=False)


def _check_finite(tensor: torch.Tensor, name: str) -> None:
    """A ValueError naming ``name`` when the tensor holds NaN or inf (bad input must never become a NaN loss)."""
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} contains NaN or infinite values")


def coarse_matching_loss(log_assignment: torch.Tensor, overlap_targets: torch.Tensor) -> torch.Tensor:
    """Eq. 11: -sum_ij W_ij log Gamma_ij / sum_ij W_ij with W = r on the N x M block and 0 on the dustbins.

    ``log_assignment`` (N+1, M+1) is the log of the Sinkhorn assignment with its dustbin row and column last
    (entries of zero weight may be -inf, e.g. masked ones); ``overlap_targets`` (N, M) is r_ij in [0, 1].
    """
    if log_assignment.ndim != 2 or overlap_targets.ndim != 2:
        raise ValueError("log_assignment must be (N+1, M+1) and overlap_targets (N, M), got "
                         f"{tuple(log_assignment.shape)} and {tuple(overlap_targets.shape)}")
    n, m = overlap_targets.shape
    if tuple(log_assignment.shape) != (n + 1, m + 1):
        raise ValueError(f"log_assignment must be (N+1, M+1) = ({n + 1}, {m + 1}) for overlap targets of shape "
                         f"({n}, {m}), got {tuple(log_assignment.shape)}")
    _check_finite(overlap_targets, "overlap_targets")
    if (overlap_targets < 0).any() or (overlap_targets > 1).any():
        raise ValueError("overlap_targets must be overlap ratios in [0, 1]")
    with _no_autocast(log_assignment.device):
        block = _full_precision(log_assignment)[:n, :m]
        weights = overlap_targets.to(device=block.device, dtype=block.dtype)
        total = weights.sum()
        if total <= 0:
            raise ValueError("overlap_targets are all zero: no patch pair overlaps under the ground truth, so the "
                             "coarse loss is undefined for this pair")
        positive = weights > 0
        if not torch.isfinite(block[positive]).all():
            raise ValueError("log_assignment is not finite where the ground truth has overlap")
        weighted = torch.where(positive, weights * block, torch.zeros_like(block))
        return -weighted.sum() / total


def _transform_points(points: torch.Tensor, T: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Apply a 4x4 transform to (..., 3) points (the ground truth is data: no gradient flows through it)."""
    T = torch.as_tensor(T, dtype=points.dtype, device=points.device)
    if tuple(T.shape) != (4, 4) or not torch.isfinite(T).all():
        raise ValueError(f"T must be a finite 4x4 transform, got shape {tuple(T.shape)}")
    return points @ T[:3, :3].T + T[:3, 3]


def _masked_logsumexp(values: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Row-wise log-sum-exp over the entries where ``mask`` is True, and whether each row had any.

    Rows without entries get a placeholder of 0 (callers select them away); their inputs are replaced by zeros
    first so that no NaN gradient comes out of an all -inf row.
    """
    any_entry = mask.any(dim=-1)
    safe = torch.where(any_entry[..., None], values.masked_fill(~mask, float("-inf")), torch.zeros_like(values))
    return torch.logsumexp(safe, dim=-1), any_entry


def _circle_direction(feature_dist: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                      positive_margin: float, negative_margin: float, scale: torch.Tensor) -> torch.Tensor:
    """L_F^P for one direction: anchors are rows with a positive, averaged per patch pair, then over patch pairs.

    log(1 + xi_s) with xi_s = sum_pos exp(beta_p (d - Delta_p)) * sum_neg exp(beta_n (Delta_n - d)) is computed
    as softplus(LSE_pos + LSE_neg). An anchor without negatives has xi_s = 0 and contributes log 1 = 0.
    """
    frozen = feature_dist.detach()
    beta_p = scale * frozen
    beta_n = scale * (2.0 - frozen)
    lse_pos, is_anchor = _masked_logsumexp(beta_p * (feature_dist - positive_margin), positive)
    lse_neg, has_negative = _masked_logsumexp(beta_n * (negative_margin - feature_dist), negative)
    per_anchor = torch.where(has_negative, F.softplus(lse_pos + lse_neg), torch.zeros_like(lse_pos))
    anchors = is_anchor.to(per_anchor.dtype)
    count = anchors.sum(dim=-1)                                      # (B,) anchors per patch pair
    per_pair = (per_anchor * anchors).sum(dim=-1) / count.clamp(min=1.0)
    used = count > 0
    if not used.any():
        raise ValueError("no anchor point has a positive within positive_radius in any patch pair: the patch pairs "
                         "given to the fine loss do not overlap under the ground truth")
    return per_pair[used].mean()


def fine_circle_loss(feats_p: torch.Tensor, feats_q: torch.Tensor, points_p: torch.Tensor, points_q: torch.Tensor,
                     mask_p: torch.Tensor, mask_q: torch.Tensor, T: torch.Tensor | np.ndarray,
                     positive_radius: float, negative_radius: float, positive_margin: float = 0.1,
                     negative_margin: float = 1.4, log_scale: torch.Tensor | float = 24.0) -> torch.Tensor:
    """The paper's fine matching loss L_F = (L_F^P + L_F^Q) / 2 over B ground-truth patch pairs.

    ``feats_*`` (B, K, C) are the patch features, ``points_*`` (B, K, 3) the patch points in their own frames,
    ``mask_*`` (B, K) bool the valid slots, ``T`` = T_target_source. For an anchor s of G_p (a point with at least
    one positive), positives are the points of the partner patch G_q within ``positive_radius`` of T s, negatives
    those beyond ``negative_radius``. d = |f_s/|f_s| - f_k/|f_k|| in [0, 2]; the per-example weights are
    beta_p = omega d and beta_n = omega (2 - d) as printed, with ``log_scale`` = omega >= 1 (config key
    ``loss.log_scale``; it is the scale itself, not its logarithm). As in the Circle Loss paper the weights are
    constants for the gradient (d is detached inside beta), while omega keeps its gradient so it can be learned.

    The printed formula also carries a factor r_s^k in the positive exponent that the text never defines; it
    resembles GeoTransformer's overlap-aware coarse circle loss, whose per-positive factor is a patch overlap
    ratio. At the fine level every positive is a single point pair, so we take that factor as 1.
    """
    if feats_p.ndim != 3 or feats_q.ndim != 3 or feats_p.shape[0] != feats_q.shape[0] \
            or feats_p.shape[2] != feats_q.shape[2]:
        raise ValueError("feats_p and feats_q must be (B, K, C) with the same B and C, got "
                         f"{tuple(feats_p.shape)} and {tuple(feats_q.shape)}")
    for name, points, feats in (("points_p", points_p, feats_p), ("points_q", points_q, feats_q)):
        if tuple(points.shape) != (*feats.shape[:2], 3):
            raise ValueError(f"{name} must be {(*feats.shape[:2], 3)}, got {tuple(points.shape)}")
    for name, mask, feats in (("mask_p", mask_p, feats_p), ("mask_q", mask_q, feats_q)):
        if tuple(mask.shape) != tuple(feats.shape[:2]) or mask.dtype != torch.bool:
            raise ValueError(f"{name} must be a bool tensor of shape {tuple(feats.shape[:2])}, got "
                             f"{mask.dtype} {tuple(mask.shape)}")
    if not 0 < positive_radius < negative_radius:
        raise ValueError(f"radii must satisfy 0 < positive_radius < negative_radius, got {positive_radius}, "
                         f"{negative_radius}")
    _check_finite(feats_p, "feats_p")
    _check_finite(feats_q, "feats_q")
    with _no_autocast(feats_p.device):
        feats_p, feats_q = _full_precision(feats_p), _full_precision(feats_q)
        scale = torch.as_tensor(log_scale, device=feats_p.device).to(feats_p.dtype)
        if not torch.isfinite(scale) or scale < 1:
            raise ValueError(f"the circle-loss scale omega must be >= 1, got {float(scale)}")
        moved = _transform_points(_full_precision(points_p.detach()), T)
        spatial = torch.cdist(moved, points_q.detach().to(moved.dtype))          # (B, K, K')
        valid = mask_p[:, :, None] & mask_q[:, None, :]
        positive = valid & (spatial < positive_radius)
        negative = valid & (spatial > negative_radius)
        cosine = F.normalize(feats_p, dim=-1) @ F.normalize(feats_q, dim=-1).transpose(1, 2)
        feature_dist = torch.sqrt((2.0 - 2.0 * cosine).clamp(min=_DISTANCE_EPS))
        loss_p = _circle_direction(feature_dist, positive, negative, positive_margin, negative_margin, scale)
        loss_q = _circle_direction(feature_dist.transpose(1, 2), positive.transpose(1, 2),
                                   negative.transpose(1, 2), positive_margin, negative_margin, scale)
        return 0.5 * (loss_p + loss_q)


def overlap_loss(pred: torch.Tensor, target: torch.Tensor, balanced: bool = True) -> torch.Tensor:
    """Binary cross-entropy of overlap scores ``pred`` (N,) in [0, 1] against ``target`` (N,) in {0, 1}.

    With ``balanced`` each class present contributes half of the loss (per-class mean), so that a pair with 10%
    overlap is not learned as "nothing overlaps". Computed in float32 outside autocast (BCE is not autocast-safe;
    the other losses are computed outside autocast too).
    """
    if pred.ndim != 1 or tuple(target.shape) != tuple(pred.shape):
        raise ValueError(f"pred and target must both be (N,), got {tuple(pred.shape)} and {tuple(target.shape)}")
    if pred.numel() == 0:
        raise ValueError("overlap_loss needs at least one prediction")
    _check_finite(pred, "overlap pred")
    if (pred < 0).any() or (pred > 1).any():
        raise ValueError("overlap predictions must be probabilities in [0, 1]")
    with _no_autocast(pred.device):
        pred32 = pred.float()
        target32 = target.to(device=pred.device, dtype=torch.float32)
        if ((target32 != 0) & (target32 != 1)).any():
            raise ValueError("overlap targets must be 0 or 1")
        if not balanced:
            return F.binary_cross_entropy(pred32, target32)
        positives = target32.sum()
        negatives = target32.numel() - positives
        classes = float(positives > 0) + float(negatives > 0)
        weight = torch.where(target32 > 0, 1.0 / positives.clamp(min=1.0), 1.0 / negatives.clamp(min=1.0))
        return F.binary_cross_entropy(pred32, target32, weight=weight, reduction="sum") / classes


class CircleScale(nn.Module):
    """The learned circle-loss scale omega = 1 + softplus(rho) >= 1, initialised to ``initial`` (> 1)."""

    def __init__(self, initial: float = 24.0) -> None:
        super().__init__()
        if not math.isfinite(initial) or initial <= 1:
            raise ValueError(f"the initial circle-loss scale must be > 1, got {initial}")
        excess = initial - 1.0
        # Inverse softplus, written to stay finite for large scales: log(expm1(x)) = x + log(1 - exp(-x)).
        self.rho = nn.Parameter(torch.tensor(excess + math.log(-math.expm1(-excess))))

    def forward(self) -> torch.Tensor:
        """The current omega (a scalar tensor with gradient)."""
        return 1.0 + F.softplus(self.rho)


@dataclass(frozen=True)
class LossWeights:
    """Weights of the terms of the total loss. The paper's L = L_C + L_F; the overlap term is our addition."""

    coarse: float = 1.0
    fine: float = 1.0
    overlap: float = 1.0


@dataclass(frozen=True)
class LossSettings:
    """The ``loss`` section of a preset (radii in metres, margins in feature distance)."""

    positive_radius: float
    negative_radius: float
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    log_scale: float = 24.0
    weights: LossWeights = LossWeights()

    @classmethod
    def from_config(cls, section: dict[str, Any]) -> "LossSettings":
        """Read ``cfg['loss']`` (see config/indoor.yaml); L_C and L_F keep the paper's unit weights."""
        try:
            return cls(positive_radius=float(section["positive_radius"]),
                       negative_radius=float(section["negative_radius"]),
                       positive_margin=float(section["positive_margin"]),
                       negative_margin=float(section["negative_margin"]),
                       log_scale=float(section["log_scale"]),
                       weights=LossWeights(overlap=float(section["overlap_weight"])))
        except KeyError as error:
            raise ValueError(f"the loss section of the preset lacks the key {error}") from error


def total_loss(terms: dict[str, torch.Tensor], weights: LossWeights) -> dict[str, torch.Tensor]:
    """``terms`` ('coarse', 'fine', optional 'overlap') plus 'total' = their weighted sum."""
    missing = {"coarse", "fine"} - terms.keys()
    if missing:
        raise ValueError(f"total_loss needs the terms {sorted(missing)}")
    total = weights.coarse * terms["coarse"] + weights.fine * terms["fine"]
    if "overlap" in terms:
        total = total + weights.overlap * terms["overlap"]
    return {**terms, "total": total}


class FlatLoss(nn.Module):
    """The whole training loss of a pair, holding the learned circle scale omega (add it to the optimiser)."""

    def __init__(self, settings: LossSettings) -> None:
        super().__init__()
        self.settings = settings
        self.circle_scale = CircleScale(settings.log_scale)

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> "FlatLoss":
        """Build from a whole preset (``load_config('indoor')``) or from its ``loss`` section."""
        return cls(LossSettings.from_config(cfg.get("loss", cfg)))

    def forward(self, log_assignment: torch.Tensor, coarse_targets: torch.Tensor, feats_p: torch.Tensor,
                feats_q: torch.Tensor, points_p: torch.Tensor, points_q: torch.Tensor, mask_p: torch.Tensor,
                mask_q: torch.Tensor, T: torch.Tensor | np.ndarray,
                overlaps: Sequence[tuple[torch.Tensor, torch.Tensor]] = ()) -> dict[str, torch.Tensor]:
        """Named terms 'coarse', 'fine', ('overlap': mean over the given (pred, target) pairs), 'total', 'omega'.

        The fine arguments are those of ``fine_circle_loss`` for the ground-truth patch pairs; ``overlaps`` lists
        e.g. the superpoint and fine overlap scores of both clouds with their targets. 'omega' is detached (for
        logging only).
        """
        s = self.settings
        omega = self.circle_scale()
        terms = {"coarse": coarse_matching_loss(log_assignment, coarse_targets),
                 "fine": fine_circle_loss(feats_p, feats_q, points_p, points_q, mask_p, mask_q, T,
                                          s.positive_radius, s.negative_radius, s.positive_margin,
                                          s.negative_margin, omega)}
        if overlaps:
            terms["overlap"] = torch.stack([overlap_loss(pred, target) for pred, target in overlaps]).mean()
        out = total_loss(terms, s.weights)
        out["omega"] = omega.detach()
        return out
