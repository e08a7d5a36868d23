"""FLAT's fully-geometric cross-attention (Sec. 3.3): the cross embedding r_ij and the bidirectional block.

``r_ij = sinusoid((1 - s_ij) / sigma_rho) W^D + max_x sinusoid(theta^x_ij / sigma_theta) W^A`` from the GW
similarity s and the cross angles of :class:`flat_ros.model.cross_geometry.CrossGeometry`; sigma_rho and
sigma_theta (degrees) are learnable and kept > 0 by an exp parametrisation. The Q <- P direction uses its own
``r_ji``: the distance term is symmetric (the transpose), the angle term is not (its maximum runs over the
neighbours of q_j) and is computed separately.

As GeoTransformer does for its self-attention embedding, one embedding module (W^D, W^A, sigma_rho, sigma_theta)
serves every cross block and is evaluated once per pair; each block has its own ``W^R`` (the block's
``embedding_proj``), ``W^Q``, ``W^K``, ``W^V``. Attention ``softmax_j(f_pi W^Q (f_qj W^K + r_ij W^R)^T / sqrt(d))``
uses the head width d of the multi-head split (the paper writes sqrt(b) for its single-head formula).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from flat_ros.model.cross_geometry import CrossGeometry
from flat_ros.model.embedding import SinusoidLookup
from flat_ros.model.self_attention import GeometricAttentionBlock
from flat_ros.utils.concurrency import SEQUENTIAL, PairRunner


class CrossGeometricEmbedding(nn.Module):
    """``(r_pq (N, M, e), r_qp (M, N, e))`` for a pair's :class:`CrossGeometry` (see the module docstring)."""

    def __init__(self, hidden_dim: int, embedding_dim: int, sigma_rho_init: float, sigma_theta_init_deg: float,
                 table_size: int) -> None:
        super().__init__()
        if sigma_rho_init <= 0 or sigma_theta_init_deg <= 0:
            raise ValueError(f"sigma_rho_init and sigma_theta_init must be > 0, got {sigma_rho_init}, "
                             f"{sigma_theta_init_deg}")
        self.log_sigma_rho = nn.Parameter(torch.tensor(math.log(sigma_rho_init)))
        self.log_sigma_theta = nn.Parameter(torch.tensor(math.log(sigma_theta_init_deg)))
        self.distance = SinusoidLookup(hidden_dim, embedding_dim, table_size)
        self.angle = SinusoidLookup(hidden_dim, embedding_dim, table_size)

    @property
    def sigma_rho(self) -> torch.Tensor:
        """The current (positive) scale of the distance term."""
        return self.log_sigma_rho.exp()

    @property
    def sigma_theta(self) -> torch.Tensor:
        """The current (positive) scale of the angle term, in degrees."""
        return self.log_sigma_theta.exp()

    def forward(self, geometry: CrossGeometry, runner: PairRunner = SEQUENTIAL) -> tuple[torch.Tensor, torch.Tensor]:
        """Embeddings for P <- Q (rows = P) and for Q <- P (rows = Q); ``runner`` may compute the two angle terms
        concurrently."""
        dtype = geometry.similarity.dtype
        distance = self.distance((1.0 - geometry.similarity) / self.sigma_rho.to(dtype))
        sigma_theta = self.sigma_theta.to(dtype)
        angle_pq, angle_qp = runner.both(self._angle_term, (geometry.angles_pq, sigma_theta),
                                         (geometry.angles_qp, sigma_theta))
        return angle_pq.add_(distance), angle_qp.add_(distance.transpose(0, 1))   # in place: no second N x M x e

    def _angle_term(self, angles: torch.Tensor, sigma_theta: torch.Tensor) -> torch.Tensor:
        """``max_x sinusoid(theta^x / sigma_theta) W^A`` of one direction's (k, rows, cols) angles in radians."""
        return self.angle.max_over(torch.rad2deg(angles) / sigma_theta)


class FullyGeometricCrossAttention(nn.Module):
    """One cross-attention block applied in both directions with shared weights (as GeoTransformer's cross
    blocks): P attends over Q with ``r_pq`` and Q over P with ``r_qp``, both from the block's input features.
    Passing ``None`` embeddings gives vanilla cross-attention (the ablation the benchmark compares against)."""

    def __init__(self, hidden_dim: int, num_heads: int, embedding_dim: int) -> None:
        super().__init__()
        self.block = GeometricAttentionBlock(hidden_dim, num_heads, embedding_dim)

    def forward(self, feats_p: torch.Tensor, feats_q: torch.Tensor, r_pq: torch.Tensor | None,
                r_qp: torch.Tensor | None, runner: PairRunner = SEQUENTIAL) -> tuple[torch.Tensor, torch.Tensor]:
        """Updated (N, hidden) and (M, hidden) features (the two directions concurrently if ``runner`` says so)."""
        return runner.both(self.block, (feats_p, feats_q, r_pq), (feats_q, feats_p, r_qp))
