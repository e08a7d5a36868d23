"""The multi-scale neighbour pyramid the KPConv-FPN runs on (pure geometry, computed once per cloud).

Stage 0 (the paper's stage 1) is the preprocessed input; stage ``s`` is the voxel-mean subsampling of stage
``s - 1`` at ``v * 2^s``. Each stage gets radius-neighbour lists within ``r_s = radius_factor * v * 2^s``, sorted by
distance and cut to a per-stage limit; ``subsampling[s]`` lists, for each point of stage ``s + 1``, its neighbours in
stage ``s`` within ``r_s`` (what a strided convolution and the max-pool shortcut gather); ``upsampling[s]`` lists, for
each point of stage ``s``, its neighbours in stage ``s + 1`` within ``2 r_s`` (column 0 is the nearest one, used by
the decoder's nearest-neighbour upsampling). This follows GeoTransformer's stack-mode precomputation: subsampling
uses stage ``s``'s radius and limit, upsampling twice that radius (its column count: see below).

Padding convention ("shadow row"): a list into a set of ``n`` points is padded with the index ``n``; consumers append
one extra row (zeros, or a masked value) so that padded entries gather something harmless.

Neighbour search uses scipy's cKDTree ``query(k, distance_upper_bound)``, which already returns distance-sorted
indices padded with ``n``: exactly this convention, vectorised and multi-threaded, with no Python loop over points.
(open3d's hybrid search was measured too: faster for the 38-neighbour lists, but its cost hardly falls with k, so
with one-column upsampling lists the two are on par and cKDTree needs no index remapping.)

Upsampling lists: the decoder's nearest-neighbour upsampling reads column 0 only, so ``upsampling_limit`` defaults
to 1 (GeoTransformer keeps ``neighbor_limits[s + 1]`` columns; on a 19k-point indoor cloud those cost a third of
the pyramid's time and are never read).

Coverage: every point of stage ``s + 1`` is a mean of points of stage ``s`` inside a cell of side ``2 v_s``, so its
nearest stage-``s`` point is within ``sqrt(3) v_s``; with ``radius_factor >= sqrt(3)`` no subsampling row and no
upsampling row is ever all padding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

from flat_ros.geometry.preprocess import as_point_array, grid_subsample


@dataclass
class Pyramid:
    """Points and neighbour index lists of every stage (see the module docstring for the conventions).

    ``points[s]``: (N_s, 3) float32; ``neighbors[s]``: (N_s, k_s) int64 into stage s, padded with N_s;
    ``subsampling[s]``: (N_{s+1}, k_s) int64 into stage s, padded with N_s; ``upsampling[s]``: (N_s, k_up) int64
    into stage s + 1, padded with N_{s+1}.
    """

    points: list[torch.Tensor]
    neighbors: list[torch.Tensor]
    subsampling: list[torch.Tensor]
    upsampling: list[torch.Tensor]

    @property
    def num_stages(self) -> int:
        """Number of stages S."""
        return len(self.points)

    def to(self, device: torch.device | str) -> "Pyramid":
        """A copy with every tensor on ``device``."""
        return Pyramid(*[[t.to(device) for t in getattr(self, name)]
                         for name in ("points", "neighbors", "subsampling", "upsampling")])


def stage_points(points: np.ndarray, voxel_size: float, num_stages: int) -> list[np.ndarray]:
    """The point sets of all stages: the input, then cascaded voxel means at ``voxel_size * 2^s``."""
    stages = [as_point_array(points)]
    for s in range(1, num_stages):
        stages.append(grid_subsample(stages[-1], voxel_size * 2 ** s))
    return stages


def radius_neighbors(queries: np.ndarray, support: cKDTree, radius: float, limit: int) -> np.ndarray:
    """For each query, up to ``limit`` indices of the support tree's points within ``radius``, nearest first,
    padded with the number of support points."""
    _, indices = support.query(queries, k=limit, distance_upper_bound=radius, workers=-1)
    return np.asarray(indices, dtype=np.int64).reshape(len(queries), limit)


def _check_arguments(points: np.ndarray, voxel_size: float, num_stages: int, radius_factor: float) -> np.ndarray:
    """Validate the shared pyramid arguments and return the cloud as float64."""
    array = as_point_array(points)
    if len(array) == 0:
        raise ValueError("cannot build a neighbour pyramid for an empty cloud")
    if not np.isfinite(array).all():
        raise ValueError("the cloud holds non-finite coordinates; preprocess it first")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if int(num_stages) != num_stages or num_stages < 1:
        raise ValueError(f"num_stages must be a positive integer, got {num_stages}")
    if not radius_factor > 0:
        raise ValueError(f"radius_factor must be positive, got {radius_factor}")
    return array


def build_pyramid(points: np.ndarray, voxel_size: float, num_stages: int, radius_factor: float,
                  neighbor_limits: Sequence[int], upsampling_limit: int = 1) -> Pyramid:
    """Build the S-stage pyramid of an already voxelised (N, 3) cloud (see the module docstring); the upsampling
    lists keep ``upsampling_limit`` columns."""
    array = _check_arguments(points, voxel_size, num_stages, radius_factor)
    limits = [int(k) for k in neighbor_limits]
    if len(limits) != num_stages or min(limits) < 1:
        raise ValueError(f"neighbor_limits needs {num_stages} positive integers, got {list(neighbor_limits)}")
    if int(upsampling_limit) != upsampling_limit or upsampling_limit < 1:
        raise ValueError(f"upsampling_limit must be a positive integer, got {upsampling_limit}")
    stages = stage_points(array, voxel_size, num_stages)
    trees = [cKDTree(points) for points in stages]        # one tree per stage serves all three kinds of list
    radii = [radius_factor * voxel_size * 2 ** s for s in range(num_stages)]
    neighbors = [radius_neighbors(stages[s], trees[s], radii[s], limits[s]) for s in range(num_stages)]
    subsampling = [radius_neighbors(stages[s + 1], trees[s], radii[s], limits[s]) for s in range(num_stages - 1)]
    upsampling = [radius_neighbors(stages[s], trees[s + 1], 2 * radii[s], int(upsampling_limit))
                  for s in range(num_stages - 1)]
    return Pyramid(points=[torch.from_numpy(p.astype(np.float32)) for p in stages],
                   neighbors=[torch.from_numpy(n) for n in neighbors],
                   subsampling=[torch.from_numpy(n) for n in subsampling],
                   upsampling=[torch.from_numpy(n) for n in upsampling])


def calibrate_neighbor_limits(clouds: Sequence[np.ndarray], voxel_size: float, num_stages: int,
                              radius_factor: float, percentile: float = 80) -> list[int]:
    """Per-stage neighbour caps: the ``percentile`` of the radius-neighbour counts (self included) over all points
    of all ``clouds`` at that stage, rounded up. Store the result in the preset's ``neighbor_limits``."""
    if len(clouds) == 0:
        raise ValueError("calibration needs at least one cloud")
    if not 0 <= percentile <= 100:
        raise ValueError(f"percentile must lie in [0, 100], got {percentile}")
    counts: list[list[np.ndarray]] = [[] for _ in range(num_stages)]
    for cloud in clouds:
        stages = stage_points(_check_arguments(cloud, voxel_size, num_stages, radius_factor), voxel_size, num_stages)
        for s, pts in enumerate(stages):
            radius = radius_factor * voxel_size * 2 ** s
            tree = cKDTree(pts)
            counts[s].append(np.asarray(tree.query_ball_point(pts, radius, return_length=True, workers=-1)))
    return [max(1, math.ceil(np.percentile(np.concatenate(c), percentile))) for c in counts]
