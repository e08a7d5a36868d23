"""Fine (point) matching inside every coarse pair of patches by dustbin optimal transport (paper Sec. 3.3).

For the b-th coarse pair, the K source-patch features and the K' target-patch features give a score matrix;
padded patch members are masked out and Sinkhorn with a learnable dustbin (shared ``sinkhorn.py``) gives a log
assignment. Two scores, chosen by ``fine_matching.feature_score``:

* ``unit_distance`` (the presets' choice): ``-|f_k/|f_k| - f_l/|f_l|| / temperature``. The paper matches the
  patches "in the manner of the coarse level", whose cost is this distance of normalised features, and its fine
  loss (the circle loss) trains exactly this distance, while nothing trains the raw feature norms or the fine
  assignment.
* ``dot`` (GeoTransformer): ``f_k . f_l / sqrt(C)`` on the raw features; GeoTransformer trains it through a loss
  on the fine assignment itself, which FLAT does not have.

``extract`` keeps the best-scoring entry of every row and of every column of the real block (the dustbin is not a
candidate), takes the union over rows and columns without duplicates, and concatenates the pairs of all patches.
Each correspondence remembers its patch pair, which local-to-global registration needs to form one hypothesis per
pair.
"""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from flat_ros.config import config_value
from flat_ros.matching.coarse import unit_distance
from flat_ros.matching.sinkhorn import DustbinSinkhorn

SECTION = "fine_matching"
FEATURE_SCORES = ("unit_distance", "dot")


def _check_patches(feats_or_points: torch.Tensor, mask: torch.Tensor, name: str) -> None:
    """Raise ValueError unless ``feats_or_points`` is (B, K, C) and ``mask`` is its (B, K) bool mask."""
    if feats_or_points.ndim != 3:
        raise ValueError(f"{name} must have shape (B, K, C), got {tuple(feats_or_points.shape)}")
    if tuple(mask.shape) != tuple(feats_or_points.shape[:2]) or mask.dtype != torch.bool:
        raise ValueError(f"the mask of {name} must be a bool tensor of shape {tuple(feats_or_points.shape[:2])}, "
                         f"got {mask.dtype} {tuple(mask.shape)}")


class FineMatcher(nn.Module):
    """Patch-to-patch matcher built from the ``fine_matching`` section of a preset.

    Keys: ``sinkhorn_iterations``, ``min_score`` (fine correspondences scoring below it are dropped),
    ``dustbin_init`` (initial dustbin score, learnable), ``feature_score`` (``unit_distance`` or ``dot``, see the
    module docstring) and ``temperature`` (fixed, > 0; used by ``unit_distance``).
    """

    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        self.min_score = float(config_value(cfg, SECTION, "min_score"))
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"fine_matching.min_score must lie in [0, 1], got {self.min_score}")
        self.feature_score = str(config_value(cfg, SECTION, "feature_score"))
        if self.feature_score not in FEATURE_SCORES:
            raise ValueError(f"fine_matching.feature_score must be one of {FEATURE_SCORES}, "
                             f"got '{self.feature_score}'")
        self.temperature = float(config_value(cfg, SECTION, "temperature"))
        if not self.temperature > 0.0:
            raise ValueError(f"fine_matching.temperature must be positive, got {self.temperature}")
        self.sinkhorn = DustbinSinkhorn(int(config_value(cfg, SECTION, "sinkhorn_iterations")),
                                        float(config_value(cfg, SECTION, "dustbin_init")))

    def forward(self, feats_p: torch.Tensor, feats_q: torch.Tensor, mask_p: torch.Tensor,
                mask_q: torch.Tensor) -> torch.Tensor:
        """Log assignment (B, K + 1, K' + 1) for patch features (B, K, C), (B, K', C) and masks (B, K), (B, K')."""
        _check_patches(feats_p, mask_p, "feats_p")
        _check_patches(feats_q, mask_q, "feats_q")
        if feats_p.shape[0] != feats_q.shape[0] or feats_p.shape[2] != feats_q.shape[2]:
            raise ValueError("source and target patches must agree in batch size and channels, got "
                             f"{tuple(feats_p.shape)} and {tuple(feats_q.shape)}")
        if self.feature_score == "dot":
            scores = torch.einsum("bkc,blc->bkl", feats_p, feats_q) / math.sqrt(feats_p.shape[2])
        else:
            scores = -unit_distance(feats_p, feats_q) / self.temperature
        return self.sinkhorn(scores, mask_p, mask_q)

    @torch.no_grad()
    def extract(self, log_assignment: torch.Tensor, points_p: torch.Tensor, points_q: torch.Tensor,
                mask_p: torch.Tensor, mask_q: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Fine correspondences (source points (n, 3), target points (n, 3), scores (n,), patch-pair index (n,)).

        ``points_p`` (B, K, 3) and ``points_q`` (B, K', 3) are the patch members' coordinates, ``mask_p`` and
        ``mask_q`` their validity. Ordered by patch pair, then by source row, then by target column. Works on the
        log assignment (the maxima are the same) and exponentiates only the kept entries; exact ties for a
        row's or column's maximum keep every tied entry.
        """
        _check_patches(points_p, mask_p, "points_p")
        _check_patches(points_q, mask_q, "points_q")
        batch, k, k2 = points_p.shape[0], points_p.shape[1], points_q.shape[1]
        if tuple(log_assignment.shape) != (batch, k + 1, k2 + 1):
            raise ValueError(f"log_assignment must have shape {(batch, k + 1, k2 + 1)}, "
                             f"got {tuple(log_assignment.shape)}")
        valid = mask_p[:, :, None] & mask_q[:, None, :]
        real = log_assignment[:, :-1, :-1].masked_fill(~valid, float("-inf"))
        selected = (real == real.amax(dim=2, keepdim=True)) | (real == real.amax(dim=1, keepdim=True))
        selected &= valid
        if self.min_score > 0.0:
            selected &= real >= math.log(self.min_score)
        pair, row, col = selected.nonzero(as_tuple=True)
        scores = real[pair, row, col].exp()
        return points_p[pair, row], points_q[pair, col], scores, pair
