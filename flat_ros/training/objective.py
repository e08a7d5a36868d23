"""The training objective of one pair as an nn.Module, so DistributedDataParallel can wrap it whole.

Ground truth enters here and only here: it selects the superpoint pairs whose patches supervise the fine loss
(pairs with overlap ratio >= ``min_pair_overlap``, a seeded random subset of ``num_fine_pairs``) and builds the
targets of the coarse, fine and overlap losses. The inlier ratio of the network's own predicted correspondences
is reported alongside (no gradient) as the live quality figure of the progress bar.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from flat_ros.model.flat import FLAT
from flat_ros.training.losses import FlatLoss
from flat_ros.training.targets import gt_patch_pairs, overlap_targets


class TrainingObjective(nn.Module):
    """Loss terms (and the live inlier ratio) of a prepared sample: {'source', 'target' (Pyramids),
    'T_target_source' (4, 4) tensor, 'index' (int)}."""

    def __init__(self, model: FLAT, cfg: dict[str, Any], training_cfg: dict[str, Any]) -> None:
        super().__init__()
        self.model = model
        self.loss = FlatLoss.from_config(cfg)
        self.positive_radius = float(cfg["loss"]["positive_radius"])
        self.inlier_radius = float(cfg["estimation"]["acceptance_radius"])
        self.num_fine_pairs = int(training_cfg["num_fine_pairs"])
        self.min_pair_overlap = float(training_cfg["min_pair_overlap"])

    def forward(self, sample: dict[str, Any]) -> dict[str, torch.Tensor]:
        """{'loss', 'coarse', 'fine', 'overlap', 'omega', 'inlier_ratio'} for one pair."""
        T = sample["T_target_source"]
        branch_p, branch_q, _, log_assignment = self.model.encode_pair(sample["source"], sample["target"])
        targets = overlap_targets(branch_p.fine_points, branch_q.fine_points, branch_p.patch_index,
                                  branch_p.patch_mask, branch_q.patch_index, branch_q.patch_mask, T,
                                  self.positive_radius)
        confident = targets.coarse * (targets.coarse >= self.min_pair_overlap)
        generator = torch.Generator().manual_seed(int(sample["index"]))
        pairs = gt_patch_pairs(confident if (confident > 0).any() else targets.coarse, self.num_fine_pairs,
                               generator)
        pair_p, pair_q = pairs[:, 0], pairs[:, 1]
        terms = self.loss(log_assignment, targets.coarse, branch_p.patch_feats[pair_p], branch_q.patch_feats[pair_q],
                          branch_p.patch_points(pair_p), branch_q.patch_points(pair_q), branch_p.patch_mask[pair_p],
                          branch_q.patch_mask[pair_q], T,
                          overlaps=[(branch_p.superpoint_overlap, targets.superpoint_p),
                                    (branch_q.superpoint_overlap, targets.superpoint_q),
                                    (branch_p.fine_overlap, targets.fine_p),
                                    (branch_q.fine_overlap, targets.fine_q)])
        terms["loss"] = terms.pop("total")
        terms["inlier_ratio"] = self._live_inlier_ratio(branch_p, branch_q, log_assignment.detach(), T)
        return terms

    @torch.no_grad()
    def _live_inlier_ratio(self, branch_p: Any, branch_q: Any, log_assignment: torch.Tensor,
                           T: torch.Tensor) -> torch.Tensor:
        idx_p, idx_q, _ = self.model.coarse_matcher.select(log_assignment)
        if idx_p.numel() == 0:
            return log_assignment.new_zeros(())
        _, src, tgt, _, _ = self.model.match_fine(branch_p, branch_q, torch.stack([idx_p, idx_q], dim=1))
        if src.shape[0] == 0:
            return log_assignment.new_zeros(())
        T = T.to(src)
        residual = torch.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - tgt, dim=1)
        return (residual < self.inlier_radius).float().mean()
