"""GeoTransformer's geometric self-attention (Qin et al. 2022), used as is by FLAT (Sec. 3.3), plus the attention
block that FLAT's cross-attention shares.

Geometric structure embedding of one cloud: for superpoints i, j,
``r_ij = Linear_D(sinusoid(d_ij / sigma_d)) + max_x Linear_A(sinusoid(angle_ijx / sigma_a))``, x over the
``angle_k`` nearest other superpoints of i and ``angle_ijx`` the angle at p_i between ``p_x - p_i`` and
``p_j - p_i`` (degrees, 0 for j = i). As in GeoTransformer it is computed once per cloud and shared by all
self-attention blocks; each block projects it with its own ``W_P``.

Memory: both terms go through :class:`flat_ros.model.embedding.SinusoidLookup`, so the N x N x k x width tensor of
the reference implementation never exists, and the embedding width (``transformer.embedding_dim``) is a
bottleneck narrower than the hidden width: the per-channel maximum over k is the costliest step of the
transformer and scales with it. The block folds ``W_P`` into the query (``q . (r W_P) = (q W_P^T) . r``), so the
projected N x N x hidden embedding is never formed either.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from flat_ros.model.embedding import SinusoidLookup


def triplet_angles(points: torch.Tensor, k: int, distances: torch.Tensor) -> torch.Tensor:
    """(k, N, N) angles in degrees at p_i between ``p_x - p_i`` (x = i's slot-th nearest other point) and
    ``p_j - p_i``; 0 where either vector vanishes. With fewer than k other points the nearest one is repeated.
    ``distances`` is the (N, N) distance matrix of ``points`` (the embedding's distance term needs it too), which
    ranks the neighbours.

    From the float64 Gram matrix of the centred points, one (N, N) slot at a time: the dot product of the two
    vectors and the norm of their cross product (``|a|^2 |b|^2 - (a . b)^2``) give the angle by ``atan2``, which
    stays accurate for small angles; nothing of size k x N x N x 3 is formed.
    """
    n = points.shape[0]
    if n < 2:
        raise ValueError(f"triplet angles need at least 2 points, got {n}")
    dist = distances.clone().fill_diagonal_(math.inf)
    near = dist.topk(min(k, n - 1), dim=1, largest=False).indices                 # (N, k')
    if near.shape[1] < k:
        near = torch.cat([near, near[:, :1].expand(n, k - near.shape[1])], dim=1)
    centred = (points - points.mean(dim=0)).double()
    gram = centred @ centred.T
    sq = gram.diagonal()
    to_j_sq = (sq[:, None] - 2.0 * gram + sq[None, :]).clamp_min_(0)              # |p_j - p_i|^2
    rows = torch.arange(n, device=points.device)
    angles = points.new_empty((k, n, n))
    for slot, x in enumerate(near.T):
        g_xi = gram[x, rows]
        to_x_sq = (sq[x] - 2.0 * g_xi + sq).clamp_min_(0)                          # |p_x - p_i|^2
        # <p_x - p_i, p_j - p_i> = G[x, j] - G[i, j] + (G[i, i] - G[x, i])
        dot = torch.index_select(gram, 0, x).sub_(gram).add_((sq - g_xi)[:, None])
        sine = torch.addcmul(dot.square().neg_(), to_x_sq[:, None], to_j_sq).clamp_min_(0).sqrt_()
        angles[slot] = torch.rad2deg(torch.atan2(sine, dot))
    return angles


class GeometricStructureEmbedding(nn.Module):
    """Self-attention embedding ``r_ij`` (N, N, embedding_dim) of one cloud (see the module docstring)."""

    def __init__(self, hidden_dim: int, embedding_dim: int, sigma_d: float, sigma_a_deg: float, angle_k: int,
                 table_size: int) -> None:
        super().__init__()
        if sigma_d <= 0 or sigma_a_deg <= 0 or angle_k < 1:
            raise ValueError(f"need sigma_d > 0, sigma_a > 0, angle_k >= 1; got {sigma_d}, {sigma_a_deg}, {angle_k}")
        self.sigma_d, self.sigma_a, self.angle_k = float(sigma_d), float(sigma_a_deg), int(angle_k)
        self.distance = SinusoidLookup(hidden_dim, embedding_dim, table_size)
        self.angle = SinusoidLookup(hidden_dim, embedding_dim, table_size)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``r`` for the (N, 3) superpoints of one cloud."""
        points = points.detach()
        with torch.no_grad():
            distances = torch.cdist(points, points)
            angles = triplet_angles(points, self.angle_k, distances)
        # in place: the N x N x width sum is the largest tensor of the embedding (no second one is allocated)
        return self.angle.max_over(angles / self.sigma_a).add_(self.distance(distances / self.sigma_d))


class GeometricAttentionBlock(nn.Module):
    """Multi-head attention of queries ``x`` over ``context`` with an optional geometric embedding, then the
    residual + LayerNorm and feed-forward + residual + LayerNorm of GeoTransformer (post-norm).

    Score of head h: ``(q_i . k_j + q_i . (r_ij W_P)) / sqrt(d_head)``; values carry no embedding. Used for
    self-attention (``context = x``, GeoTransformer's ``r``) and for FLAT's cross-attention (``r`` = the cross
    embedding, ``W_P`` = the paper's ``W^R``); ``embedding=None`` gives plain attention. ``W_P`` has no bias: a bias
    would add a per-query constant that the softmax removes.
    """

    def __init__(self, hidden_dim: int, num_heads: int, embedding_dim: int) -> None:
        super().__init__()
        if hidden_dim % num_heads:
            raise ValueError(f"hidden_dim {hidden_dim} is not divisible by num_heads {num_heads}")
        self.num_heads, self.head_dim = int(num_heads), hidden_dim // num_heads
        self.query = nn.Linear(hidden_dim, hidden_dim)
        self.key = nn.Linear(hidden_dim, hidden_dim)
        self.value = nn.Linear(hidden_dim, hidden_dim)
        self.embedding_proj = nn.Linear(embedding_dim, hidden_dim, bias=False)
        self.output = nn.Linear(hidden_dim, hidden_dim)
        self.norm = nn.LayerNorm(hidden_dim)
        self.feed_forward = nn.Sequential(nn.Linear(hidden_dim, 2 * hidden_dim), nn.ReLU(),
                                          nn.Linear(2 * hidden_dim, hidden_dim))
        self.ff_norm = nn.LayerNorm(hidden_dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor, embedding: torch.Tensor | None) -> torch.Tensor:
        """x (N, hidden) attends over context (M, hidden); embedding (N, M, embedding_dim) or None -> (N, hidden)."""
        n, m = x.shape[0], context.shape[0]
        q = self.query(x).view(n, self.num_heads, self.head_dim)
        k = self.key(context).view(m, self.num_heads, self.head_dim)
        v = self.value(context).view(m, self.num_heads, self.head_dim)
        scores = torch.einsum("nhd,mhd->hnm", q, k)
        if embedding is not None:
            if embedding.shape[:2] != (n, m):
                raise ValueError(f"embedding of shape {tuple(embedding.shape)} does not match {n} x {m} points")
            proj = self.embedding_proj.weight.view(self.num_heads, self.head_dim, -1)
            q_geo = torch.einsum("nhd,hde->nhe", q, proj)                           # q W_P^T per head
            scores = scores + torch.einsum("nhe,nme->hnm", q_geo, embedding)
        weights = torch.softmax(scores / math.sqrt(self.head_dim), dim=-1)
        attended = torch.einsum("hnm,mhd->nhd", weights, v).reshape(n, -1)
        x = self.norm(x + self.output(attended))
        return self.ff_norm(x + self.feed_forward(x))
