"""Kernel Point Convolution (Thomas et al. 2019) and the residual blocks of the KPConv-FPN.

Kernel layout: rigid, deterministic and shared by every layer: one point at the centre and ``kernel_size - 1``
points spread evenly (Fibonacci lattice) on a sphere at 2/3 of the convolution radius. The reference optimises a
repulsive layout inside a ball of radius 0.66 r and rotates it at random per layer; a fixed, evenly spread layout at
the same radius keeps the receptive field and makes every run reproducible.

Influence of a neighbour x on kernel point k: ``max(0, 1 - |x - q - k| / sigma)`` with ``sigma = sigma_factor * v_s``.
The output of a query is ``sum_k sum_x h_k(x) f_x W_k`` divided by its number of real (non-padding) neighbours.

Shadow rows: neighbour lists are padded with the index ``n`` (the number of support points). Gathering appends one
zero feature row, and the influence of padded entries is masked to zero, so padding never contributes; the max-pool
shortcut gathers ``-inf`` there instead, so padding never wins a maximum.

Speed: influences depend on geometry only, so they are computed once per neighbour list (``KernelGeometry``) and
reused by every convolution of a stage; one convolution is then, per block of query rows, a batched (K x H) @ (H x C)
product followed by one (K*C) x C_out matrix product, with no (N, H, K, C) tensor ever formed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

# Kernel points lie on a sphere at this fraction of the convolution radius (the reference's 0.66).
KERNEL_SHELL = 2.0 / 3.0
LEAKY_SLOPE = 0.1
# Convolutions run over blocks of query rows whose gathered neighbour features hold about this many floats (4 MB):
# small enough for the cache and below glibc's mmap threshold, so buffers are reused instead of page-faulted anew;
# measured 2.3x faster than one (N, H, C) gather on a 19k-point cloud.
CHUNK_ELEMENTS = 1 << 20


def kernel_points(kernel_size: int, radius: float) -> torch.Tensor:
    """(kernel_size, 3) kernel points: the centre, then a Fibonacci lattice on a sphere of radius 2/3 * radius."""
    if int(kernel_size) != kernel_size or kernel_size < 2:
        raise ValueError(f"kernel_size must be an integer >= 2, got {kernel_size}")
    count = int(kernel_size) - 1
    i = torch.arange(count, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    azimuth = math.pi * (3.0 - math.sqrt(5.0)) * i
    ring = torch.sqrt(1.0 - z ** 2)
    shell = torch.stack([ring * torch.cos(azimuth), ring * torch.sin(azimuth), z], dim=1)
    points = torch.cat([torch.zeros(1, 3, dtype=torch.float64), shell * KERNEL_SHELL * radius])
    return points.float()


def row_chunk(elements_per_row: int) -> int:
    """Rows per chunk so that a chunk's temporaries stay near CHUNK_ELEMENTS floats."""
    return max(1, CHUNK_ELEMENTS // max(1, elements_per_row))


def gather(rows: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``rows[index]`` for an (M, C) table and an integer index of any shape (index_select: faster than fancy
    indexing on CPU)."""
    return rows.index_select(0, index.reshape(-1)).view(*index.shape, rows.shape[1])


def kernel_influence(q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor,
                     kernel: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N_q, K, H) linear influences ``max(0, 1 - |x - q - k| / sigma)`` of each query's H neighbours on each of the
    K kernel points; zero for padded neighbours (index ``len(s_points)``).

    Computed as ``|o|^2 + |k|^2 - 2 o.k`` with in-place element-wise steps, block by block of query rows so that the
    temporaries stay in cache (this is the largest single cost of the encoder at full resolution). The result is a
    transposed view of an (N_q, H, K) buffer, which ``torch.bmm`` consumes without a copy. Geometry only: call it
    without autograd (``KernelGeometry.build`` does).
    """
    padded = torch.cat([s_points, s_points.new_zeros((1, 3))], dim=0)
    count, width = neighbors.shape
    influence = q_points.new_empty((count, width, len(kernel)))
    kernel_t, kernel_sq = -2.0 * kernel.T, (kernel * kernel).sum(-1)
    rows = row_chunk(width * len(kernel))
    for start in range(0, count, rows):
        part = slice(start, start + rows)
        offsets = gather(padded, neighbors[part]) - q_points[part, None, :]           # (n, H, 3)
        block = influence[part]                                                      # (n, H, K), a view
        torch.matmul(offsets, kernel_t, out=block)
        block.add_((offsets * offsets).sum(-1, keepdim=True)).add_(kernel_sq)
        block.clamp_(min=0.0).sqrt_().mul_(-1.0 / sigma).add_(1.0).clamp_(min=0.0)
        block.mul_((neighbors[part] < len(s_points)).unsqueeze(-1))
    return influence.transpose(1, 2)


@dataclass
class KernelGeometry:
    """What every convolution over one neighbour list shares: the list, the kernel influences, 1 / real count."""

    neighbors: torch.Tensor        # (N_q, H) int64 into the support points, padded with N_s
    influence: torch.Tensor        # (N_q, K, H)
    inv_count: torch.Tensor        # (N_q, 1)
    num_support: int               # N_s

    @classmethod
    def build(cls, q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor, kernel: torch.Tensor,
              sigma: float) -> "KernelGeometry":
        """Precompute the geometry of one neighbour list (no gradient: points are inputs, not parameters)."""
        if neighbors.shape[0] != q_points.shape[0]:
            raise ValueError(f"neighbour list has {neighbors.shape[0]} rows for {q_points.shape[0]} query points")
        with torch.no_grad():
            influence = kernel_influence(q_points, s_points, neighbors, kernel, sigma)
            count = (neighbors < len(s_points)).sum(dim=1, keepdim=True).clamp(min=1)
        return cls(neighbors, influence, 1.0 / count.to(q_points.dtype), len(s_points))


class KPConv(nn.Module):
    """A rigid KPConv layer: (N_s, C_in) support features -> (N_q, C_out) query features (no bias; a norm follows)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        nn.init.kaiming_uniform_(self.weight.view(kernel_size * in_channels, out_channels).T, a=math.sqrt(5))

    def forward(self, feats: torch.Tensor, geometry: KernelGeometry) -> torch.Tensor:
        """Convolve support features over the geometry's neighbour lists (one output row per query point)."""
        kernel_size, in_channels, out_channels = self.weight.shape
        if feats.shape[0] != geometry.num_support:
            raise ValueError(f"KPConv got {feats.shape[0]} support features for {geometry.num_support} points")
        if geometry.influence.shape[1] != kernel_size:
            raise ValueError(f"KPConv has {kernel_size} kernel points, the geometry {geometry.influence.shape[1]}")
        padded = torch.cat([feats, feats.new_zeros((1, feats.shape[1]))], dim=0)
        weight = self.weight.reshape(kernel_size * in_channels, out_channels)
        rows = row_chunk(geometry.neighbors.shape[1] * max(in_channels, kernel_size))
        outputs = []
        for start in range(0, geometry.neighbors.shape[0], rows):
            part = slice(start, start + rows)
            weighted = torch.bmm(geometry.influence[part], gather(padded, geometry.neighbors[part]))  # (n, K, C)
            outputs.append(weighted.reshape(-1, kernel_size * in_channels) @ weight)
        return torch.cat(outputs) * geometry.inv_count


class PointGroupNorm(nn.Module):
    """GroupNorm over the points of one cloud: (N, C) features, statistics per group of channels over all N."""

    def __init__(self, groups: int, channels: int) -> None:
        super().__init__()
        if channels % groups:
            raise ValueError(f"group_norm={groups} does not divide a layer width of {channels} channels")
        self.norm = nn.GroupNorm(groups, channels)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.norm(feats.T.unsqueeze(0)).squeeze(0).T


class UnaryBlock(nn.Module):
    """Point-wise linear layer + GroupNorm (+ LeakyReLU(0.1) unless ``activation`` is False)."""

    def __init__(self, in_channels: int, out_channels: int, groups: int, activation: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = PointGroupNorm(groups, out_channels)
        self.activation = activation

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        out = self.norm(self.linear(feats))
        return F.leaky_relu(out, LEAKY_SLOPE) if self.activation else out


class ConvBlock(nn.Module):
    """KPConv + GroupNorm + LeakyReLU(0.1)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, kernel_size)
        self.norm = PointGroupNorm(groups, out_channels)

    def forward(self, feats: torch.Tensor, geometry: KernelGeometry) -> torch.Tensor:
        return F.leaky_relu(self.norm(self.conv(feats, geometry)), LEAKY_SLOPE)


def max_pool(feats: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """Per query, the channel-wise maximum over its real neighbours (padding is ignored; no neighbour gives 0).

    Accumulated one neighbour column at a time (a loop over the H columns, vectorised over all points), which never
    forms the (N, H, C) gather: 10x faster than gathering and reducing on a 19k-point cloud.
    """
    padded = torch.cat([feats, feats.new_full((1, feats.shape[1]), float("-inf"))], dim=0)
    pooled = padded.index_select(0, neighbors[:, 0])
    for column in range(1, neighbors.shape[1]):
        pooled = torch.maximum(pooled, padded.index_select(0, neighbors[:, column]))
    return torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))


class ResidualBlock(nn.Module):
    """Bottleneck residual block: unary (C_in -> C_out/4), KPConv block, unary (-> C_out, no activation), plus a
    shortcut (identity or unary without activation); LeakyReLU of the sum.

    ``strided``: the convolution maps stage s to stage s + 1 through a subsampling list, and the shortcut is a max
    pool over the same list.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int,
                 strided: bool = False) -> None:
        super().__init__()
        if out_channels % 4:
            raise ValueError(f"a residual block's width must be a multiple of 4, got {out_channels}")
        middle = out_channels // 4
        self.strided = strided
        self.reduce = UnaryBlock(in_channels, middle, groups) if in_channels != middle else nn.Identity()
        self.conv = ConvBlock(middle, middle, kernel_size, groups)
        self.expand = UnaryBlock(middle, out_channels, groups, activation=False)
        self.shortcut = (UnaryBlock(in_channels, out_channels, groups, activation=False)
                         if in_channels != out_channels else nn.Identity())

    def forward(self, feats: torch.Tensor, geometry: KernelGeometry) -> torch.Tensor:
        out = self.expand(self.conv(self.reduce(feats), geometry))
        skip = max_pool(feats, geometry.neighbors) if self.strided else feats
        return F.leaky_relu(out + self.shortcut(skip), LEAKY_SLOPE)
