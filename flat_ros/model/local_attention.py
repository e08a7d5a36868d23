"""FLAT's local geometric self-attention inside each patch (Sec. 3.3, "Local Geometric Self-attention").

For a patch of K points with features f: squared distances ``D_kl = |p_k - p_l|^2``; distance weights
``R = DS(-D / tau)``, the dual softmax (softmax over rows times softmax over columns) so that nearer members weigh
more, ``tau`` a temperature in m^2 (``patches.local_attention_tau``); then per head
``beta_kl = r_kl * softmax_l(f_k W^Q (f_l W^K)^T / sqrt(d_head))`` and ``f'_k = sum_l beta_kl / sum_j beta_kj
f_l W^V``, followed by an output projection, a residual connection and LayerNorm. The paper writes the sum over
``f_l`` itself and ``sqrt(b)``; we project the values with ``W^V`` and split heads, as in the global blocks.

Padding: members where ``mask`` is False take part in no softmax and no sum (they never contribute), and their
own rows are returned unchanged; a patch with no valid member is returned unchanged.
"""
from __future__ import annotations

import math

import torch
from torch import nn

_TINY = 1e-12


def _masked_softmax(logits: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over ``dim`` restricted to ``mask``; exactly 0 outside it and for all-masked slices (never NaN)."""
    filled = logits.masked_fill(~mask, torch.finfo(logits.dtype).min)
    return torch.softmax(filled, dim=dim) * mask


class LocalGeometricSelfAttention(nn.Module):
    """Distance-weighted multi-head self-attention over padded patches (see the module docstring)."""

    def __init__(self, dim: int, num_heads: int, tau: float) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"feature width {dim} is not divisible by num_heads {num_heads}")
        if tau <= 0:
            raise ValueError(f"local_attention_tau must be > 0, got {tau}")
        self.dim, self.num_heads, self.head_dim, self.tau = int(dim), int(num_heads), dim // num_heads, float(tau)
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.output = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    def distance_weights(self, patch_points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``R`` (B, K, K): dual softmax of ``-D / tau`` over the valid members of each patch."""
        pair = mask[:, :, None] & mask[:, None, :]
        logits = -torch.cdist(patch_points, patch_points).square() / self.tau
        return _masked_softmax(logits, pair, dim=2) * _masked_softmax(logits, pair, dim=1)

    def forward(self, patch_points: torch.Tensor, patch_feats: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """patch_points (B, K, 3), patch_feats (B, K, C), mask (B, K) bool -> refined features (B, K, C)."""
        if patch_points.dim() != 3 or patch_points.shape[-1] != 3:
            raise ValueError(f"patch_points must be (B, K, 3), got {tuple(patch_points.shape)}")
        b, k = patch_points.shape[:2]
        if patch_feats.shape != (b, k, self.dim):
            raise ValueError(f"patch_feats must be ({b}, {k}, {self.dim}), got {tuple(patch_feats.shape)}")
        if mask.shape != (b, k) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a ({b}, {k}) bool tensor, got {tuple(mask.shape)} {mask.dtype}")
        points = patch_points.masked_fill(~mask[..., None], 0.0)
        feats = patch_feats.masked_fill(~mask[..., None], 0.0)
        weights_r = self.distance_weights(points, mask)                            # (B, K, K)

        def heads(x: torch.Tensor) -> torch.Tensor:
            return x.view(b, k, self.num_heads, self.head_dim).transpose(1, 2)    # (B, H, K, d)

        q, key, v = heads(self.query(feats)), heads(self.key(feats)), heads(self.value(feats))
        scores = q @ key.transpose(-1, -2) / math.sqrt(self.head_dim)
        attention = _masked_softmax(scores, mask[:, None, None, :], dim=-1)
        beta = weights_r[:, None] * attention
        beta = beta / beta.sum(dim=-1, keepdim=True).clamp_min(_TINY)
        attended = (beta @ v).transpose(1, 2).reshape(b, k, self.dim)
        refined = self.norm(feats + self.output(attended))
        return torch.where(mask[..., None], refined, patch_feats)
