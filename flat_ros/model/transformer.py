"""FLAT's full geometric transformer (Sec. 3.3): input projection, alternating geometric self-attention and
fully-geometric cross-attention blocks (``transformer.blocks``, [self, cross] x 3 by default), output projection.

It owns the learnable alpha of the intra-cloud costs (exp-parametrised, > 0), computes the pair's
:class:`CrossGeometry` once per forward (GW plan, eigen features, cross angles) and the two embeddings once per
forward (self: per cloud; cross: per direction), and shares them across blocks. Self blocks apply the same weights
to both clouds, as in GeoTransformer; cross blocks update both clouds from the block's input features.
"""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from flat_ros.model.cross_attention import CrossGeometricEmbedding, FullyGeometricCrossAttention
from flat_ros.model.cross_geometry import CrossGeometry, compute_cross_geometry
from flat_ros.model.self_attention import GeometricAttentionBlock, GeometricStructureEmbedding
from flat_ros.utils.concurrency import SEQUENTIAL, PairRunner

BLOCK_KINDS = ("self", "cross")


class FullGeometricTransformer(nn.Module):
    """Built from the ``transformer`` and ``cross_geometry`` config sections and the superpoint feature width."""

    def __init__(self, transformer_cfg: dict[str, Any], cross_geometry_cfg: dict[str, Any], input_dim: int) -> None:
        super().__init__()
        hidden, heads = int(transformer_cfg["hidden_dim"]), int(transformer_cfg["num_heads"])
        embedding_dim, table = int(transformer_cfg["embedding_dim"]), int(transformer_cfg["embedding_table_size"])
        self.block_kinds = [str(kind) for kind in transformer_cfg["blocks"]]
        unknown = [kind for kind in self.block_kinds if kind not in BLOCK_KINDS]
        if unknown or not self.block_kinds:
            raise ValueError(f"transformer.blocks must be a non-empty list of {BLOCK_KINDS}, got "
                             f"{transformer_cfg['blocks']}")
        alpha_init = float(cross_geometry_cfg["alpha_init"])
        if alpha_init <= 0:
            raise ValueError(f"cross_geometry.alpha_init must be > 0, got {alpha_init}")
        self.cross_geometry_cfg = dict(cross_geometry_cfg)
        self.input_dim, self.hidden_dim = int(input_dim), hidden
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))
        self.input_proj = nn.Linear(self.input_dim, hidden)
        self.self_embedding = GeometricStructureEmbedding(
            hidden, embedding_dim, float(transformer_cfg["sigma_d"]), float(transformer_cfg["sigma_a"]),
            int(transformer_cfg["angle_k"]), table)
        self.cross_embedding = CrossGeometricEmbedding(
            hidden, embedding_dim, float(cross_geometry_cfg["sigma_rho_init"]),
            float(cross_geometry_cfg["sigma_theta_init"]), table)
        self.blocks = nn.ModuleList(
            GeometricAttentionBlock(hidden, heads, embedding_dim) if kind == "self"
            else FullyGeometricCrossAttention(hidden, heads, embedding_dim) for kind in self.block_kinds)
        self.output_proj = nn.Linear(hidden, hidden)

    @property
    def alpha(self) -> torch.Tensor:
        """The current (positive) weight of the normal term in the intra-cloud costs."""
        return self.log_alpha.exp()

    def _check_inputs(self, points_p: torch.Tensor, points_q: torch.Tensor, feats_p: torch.Tensor,
                      feats_q: torch.Tensor) -> None:
        """ValueError unless points are (N, 3) / (M, 3) and features (N, input_dim) / (M, input_dim)."""
        for points, feats, name in ((points_p, feats_p, "p"), (points_q, feats_q, "q")):
            if points.dim() != 2 or points.shape[1] != 3:
                raise ValueError(f"points_{name} must be (N, 3), got {tuple(points.shape)}")
            if feats.dim() != 2 or feats.shape != (points.shape[0], self.input_dim):
                raise ValueError(f"feats_{name} must be ({points.shape[0]}, {self.input_dim}), "
                                 f"got {tuple(feats.shape)}")
            if not torch.isfinite(feats).all():
                raise ValueError(f"feats_{name} contains NaN or infinite values")

    def forward(self, points_p: torch.Tensor, points_q: torch.Tensor, feats_p: torch.Tensor, feats_q: torch.Tensor,
                runner: PairRunner = SEQUENTIAL) -> tuple[torch.Tensor, torch.Tensor, CrossGeometry]:
        """Transformer features (N, hidden), (M, hidden) of the superpoints of P and Q, and the pair's geometry.
        ``runner`` may run the two clouds' (or directions') independent halves concurrently."""
        self._check_inputs(points_p, points_q, feats_p, feats_q)
        geometry = compute_cross_geometry(points_p, points_q, self.alpha, self.cross_geometry_cfg, runner)
        out_p, out_q = self.encode(points_p, points_q, feats_p, feats_q, geometry, runner)
        return out_p, out_q, geometry

    def encode(self, points_p: torch.Tensor, points_q: torch.Tensor, feats_p: torch.Tensor, feats_q: torch.Tensor,
               geometry: CrossGeometry | None, runner: PairRunner = SEQUENTIAL) -> tuple[torch.Tensor, torch.Tensor]:
        """The blocks on given geometry; ``geometry=None`` runs the cross blocks as vanilla cross-attention (no r_ij),
        the ablation of FLAT's contribution."""
        self._check_inputs(points_p, points_q, feats_p, feats_q)
        dtype = feats_p.dtype
        r_p, r_q = (r.to(dtype) for r in runner.both(self.self_embedding, (points_p,), (points_q,)))
        r_pq = r_qp = None
        if geometry is not None:
            r_pq, r_qp = (r.to(dtype) for r in self.cross_embedding(geometry, runner))
        x_p, x_q = self.input_proj(feats_p), self.input_proj(feats_q)
        for block in self.blocks:
            if isinstance(block, FullyGeometricCrossAttention):
                x_p, x_q = block(x_p, x_q, r_pq, r_qp, runner)
            else:
                x_p, x_q = runner.both(block, (x_p, x_p, r_p), (x_q, x_q, r_q))
        return self.output_proj(x_p), self.output_proj(x_q)
