"""The FLAT network: KPConv-FPN encoder, full geometric transformer, coarse matching, decoder, local geometric
self-attention and fine matching (paper Sec. 3), wired together.

The module stops at correspondences: robust estimation (LGR / RANSAC) and refinement live in
``flat_ros.registration`` so they can be used and tested without the network. ``forward`` never sees ground
truth: during training the caller passes the superpoint pairs used for fine matching (``coarse_pairs``), at
inference they are selected from the predicted coarse assignment (mutual nearest neighbours, score >= tau_c).

Overlap scores: the paper feeds "the concatenation of the transformer features and mu" to the decoder without
saying where the superpoint overlap scores mu come from. We predict them from the transformer features with a
linear head and a sigmoid, and the decoder outputs per-point overlap scores; both are supervised with a binary
cross-entropy against the ground-truth overlap (flat_ros.training.losses), an addition the paper does not specify.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from flat_ros.geometry.pyramid import Pyramid
from flat_ros.matching.coarse import CoarseMatcher
from flat_ros.matching.fine import FineMatcher
from flat_ros.matching.patches import group_points, trim_patch_padding
from flat_ros.model.backbone import KPConvFPN
from flat_ros.model.cross_geometry import CrossGeometry
from flat_ros.model.local_attention import LocalGeometricSelfAttention
from flat_ros.model.transformer import FullGeometricTransformer
from flat_ros.utils.concurrency import SEQUENTIAL, PairRunner
from flat_ros.utils.timing import StageTimer


@dataclass
class CloudBranch:
    """What the network computed for one cloud of the pair."""

    superpoints: torch.Tensor          # (Ns, 3)
    superpoint_feats: torch.Tensor     # (Ns, hidden) after the transformer
    superpoint_overlap: torch.Tensor   # (Ns,) mu in [0, 1]
    fine_points: torch.Tensor          # (Nf, 3)
    fine_feats: torch.Tensor           # (Nf, fine_dim) decoder output
    fine_overlap: torch.Tensor         # (Nf,) in [0, 1]
    patch_index: torch.Tensor          # (Ns, W) into fine points, padded with Nf; W <= K: the widest patch
    patch_mask: torch.Tensor           # (Ns, W) bool
    patch_feats: torch.Tensor          # (Ns, W, fine_dim) after local geometric self-attention

    def patch_points(self, pairs: torch.Tensor | None = None) -> torch.Tensor:
        """(Ns, W, 3) coordinates of the patch members (zeros where the mask is False), optionally of ``pairs``."""
        padded = torch.cat([self.fine_points, self.fine_points.new_zeros((1, 3))], dim=0)
        index = self.patch_index if pairs is None else self.patch_index[pairs]
        return padded[index]


@dataclass
class FlatOutput:
    """Network output for a pair (P = source, Q = target)."""

    source: CloudBranch
    target: CloudBranch
    geometry: CrossGeometry
    coarse_log_assignment: torch.Tensor   # (Ns+1, Ms+1) with dustbins
    coarse_pairs: torch.Tensor            # (B, 2) superpoint indices (source, target) used for fine matching
    coarse_scores: torch.Tensor           # (B,)
    fine_log_assignment: torch.Tensor     # (B, W+1, W+1)
    corr_source: torch.Tensor             # (C, 3) source points of the fine correspondences
    corr_target: torch.Tensor             # (C, 3)
    corr_scores: torch.Tensor             # (C,)
    corr_patch: torch.Tensor              # (C,) index into coarse_pairs of each correspondence
    target_encoding: list[torch.Tensor] | None = None   # the target's encoder stages, reusable for another source


class FLAT(nn.Module):
    """FLAT built from a preset dictionary (see config/indoor.yaml)."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        self.cfg = cfg
        hidden = int(cfg["transformer"]["hidden_dim"])
        fine_dim = int(cfg["backbone"]["fine_dim"])
        self.fine_stage = int(cfg["backbone"]["fine_stage"])
        self.patch_size = int(cfg["patches"]["num_points_in_patch"])
        self.backbone = KPConvFPN(cfg["backbone"], cfg["preprocessing"], decoder_input_dim=hidden + 1)
        self.transformer = FullGeometricTransformer(cfg["transformer"], cfg["cross_geometry"],
                                                    input_dim=int(cfg["backbone"]["coarse_dim"]))
        self.overlap_head = nn.Linear(hidden, 1)
        self.coarse_matcher = CoarseMatcher(cfg["coarse_matching"])
        self.local_attention = LocalGeometricSelfAttention(fine_dim, int(cfg["transformer"]["num_heads"]),
                                                           float(cfg["patches"]["local_attention_tau"]))
        self.fine_matcher = FineMatcher(cfg["fine_matching"])
        # The paper's losses (L_C + L_F) never look at the fine optimal-transport assignment, so its dustbin would
        # receive no gradient: it stays at the configured ``fine_matching.dustbin_init``.
        self.fine_matcher.sinkhorn.dustbin.requires_grad_(False)

    def _encode(self, pyramid: Pyramid) -> list[torch.Tensor]:
        ones = pyramid.points[0].new_ones((pyramid.points[0].shape[0], int(self.cfg["backbone"]["input_dim"])))
        return self.backbone.encode(ones, pyramid)

    def _branch(self, pyramid: Pyramid, encoded: list[torch.Tensor], feats: torch.Tensor) -> CloudBranch:
        overlap = torch.sigmoid(self.overlap_head(feats)).squeeze(-1)
        fine_feats, fine_overlap = self.backbone.decode(torch.cat([feats, overlap[:, None]], dim=-1), encoded,
                                                        pyramid)
        fine_points = pyramid.points[self.fine_stage]
        superpoints = pyramid.points[-1]
        index, mask = trim_patch_padding(*group_points(fine_points, superpoints, self.patch_size))
        padded_points = torch.cat([fine_points, fine_points.new_zeros((1, 3))], dim=0)
        padded_feats = torch.cat([fine_feats, fine_feats.new_zeros((1, fine_feats.shape[1]))], dim=0)
        patch_feats = self.local_attention(padded_points[index], padded_feats[index], mask)
        return CloudBranch(superpoints, feats, overlap, fine_points, fine_feats, fine_overlap, index, mask,
                           patch_feats)

    def encode_pair(self, source: Pyramid, target: Pyramid, timer: StageTimer | None = None,
                    runner: PairRunner = SEQUENTIAL, target_encoding: list[torch.Tensor] | None = None
                    ) -> tuple[CloudBranch, CloudBranch, CrossGeometry, torch.Tensor]:
        """Everything up to the coarse assignment: both branches (with patches), the cross geometry, and the
        (Ns+1, Ms+1) coarse log assignment. ``runner`` may process the two clouds' halves side by side;
        ``target_encoding`` (``FlatOutput.target_encoding`` of an earlier pass on the same target pyramid) skips the
        target's encoder: the encoder sees one cloud at a time, so only the transformer on needs the new source."""
        return self._encode_pair(source, target, timer, runner, target_encoding)[:4]

    def _encode_pair(self, source: Pyramid, target: Pyramid, timer: StageTimer | None, runner: PairRunner,
                     target_encoding: list[torch.Tensor] | None
                     ) -> tuple[CloudBranch, CloudBranch, CrossGeometry, torch.Tensor, list[torch.Tensor]]:
        """``encode_pair`` and the target's encoder stages."""
        timer = timer or StageTimer(source.points[0].device)
        with timer.stage("encoder"):
            if target_encoding is None:
                enc_p, enc_q = runner.both(self._encode, (source,), (target,))
            else:
                enc_p, enc_q = self._encode(source), target_encoding
        with timer.stage("transformer"):
            feats_p, feats_q, geometry = self.transformer(source.points[-1], target.points[-1], enc_p[-1],
                                                          enc_q[-1], runner)
        with timer.stage("decoder"):
            branch_p, branch_q = runner.both(self._branch, (source, enc_p, feats_p), (target, enc_q, feats_q))
        with timer.stage("matching"):
            log_assignment = self.coarse_matcher(feats_p, feats_q, geometry.eigen_features_p,
                                                 geometry.eigen_features_q)
        return branch_p, branch_q, geometry, log_assignment, enc_q

    def match_fine(self, branch_p: CloudBranch, branch_q: CloudBranch, coarse_pairs: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Fine optimal transport inside each patch pair; returns the (B, W+1, W+1) log assignment and the
        correspondences (source points, target points, scores, patch-pair index)."""
        pair_p, pair_q = coarse_pairs[:, 0], coarse_pairs[:, 1]
        fine_log = self.fine_matcher(branch_p.patch_feats[pair_p], branch_q.patch_feats[pair_q],
                                     branch_p.patch_mask[pair_p], branch_q.patch_mask[pair_q])
        corr = self.fine_matcher.extract(fine_log, branch_p.patch_points(pair_p), branch_q.patch_points(pair_q),
                                         branch_p.patch_mask[pair_p], branch_q.patch_mask[pair_q])
        return (fine_log, *corr)

    def forward(self, source: Pyramid, target: Pyramid, coarse_pairs: torch.Tensor | None = None,
                timer: StageTimer | None = None, runner: PairRunner = SEQUENTIAL,
                target_encoding: list[torch.Tensor] | None = None) -> FlatOutput:
        """Correspondences for a pair; ``coarse_pairs`` (B, 2) overrides the predicted superpoint matches.

        ``timer`` collects the seconds spent in the encoder, transformer, decoder and matching stages; ``runner``
        may run the per-cloud work of the two clouds concurrently (same results); ``target_encoding`` reuses the
        target's encoder stages of an earlier pass (see ``encode_pair``).
        """
        timer = timer or StageTimer(source.points[0].device)
        branch_p, branch_q, geometry, log_assignment, enc_q = self._encode_pair(source, target, timer, runner,
                                                                                target_encoding)
        with timer.stage("matching"):
            if coarse_pairs is None:
                idx_p, idx_q, scores = self.coarse_matcher.select(log_assignment)
                coarse_pairs = torch.stack([idx_p, idx_q], dim=1)
            else:
                scores = log_assignment[coarse_pairs[:, 0], coarse_pairs[:, 1]].exp().detach()
            fine_log, corr_p, corr_q, corr_scores, corr_patch = self.match_fine(branch_p, branch_q, coarse_pairs)
        return FlatOutput(branch_p, branch_q, geometry, log_assignment, coarse_pairs, scores, fine_log,
                          corr_p, corr_q, corr_scores, corr_patch, enc_q)
