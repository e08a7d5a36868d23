"""Which scans of a sequence to register against which: the pair policies of bag evaluation and loop checking.

Every single-topic policy returns (target, source) index pairs with target < source (the later scan is
registered onto the earlier one), sorted, without duplicates. Policies that need motion take sensor positions
(M, 3) from the ground truth or from odometry.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

POLICIES = ("consecutive", "every_k", "keyframes", "loops")


@dataclass(frozen=True)
class Pair:
    """Register scan ``source`` onto scan ``target`` (indices into the cloud sequence)."""

    target: int
    source: int


def consecutive(num_scans: int) -> list[Pair]:
    """Each scan against the one before it."""
    return [Pair(i, i + 1) for i in range(max(num_scans - 1, 0))]


def every_kth(num_scans: int, k: int) -> list[Pair]:
    """Keep every k-th scan (0, k, 2k, ...) and register each kept scan onto the previous kept one."""
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    kept = list(range(0, num_scans, k))
    return [Pair(a, b) for a, b in zip(kept, kept[1:])]


def keyframes_by_distance(positions: np.ndarray, min_distance: float) -> list[Pair]:
    """A new keyframe whenever the sensor has moved ``min_distance`` from the last one; consecutive keyframes pair."""
    positions = _positions(positions)
    if min_distance <= 0:
        raise ValueError(f"the keyframe distance must be positive, got {min_distance}")
    keyframes = [0] if len(positions) else []
    for index in range(1, len(positions)):
        if np.linalg.norm(positions[index] - positions[keyframes[-1]]) >= min_distance:
            keyframes.append(index)
    return [Pair(a, b) for a, b in zip(keyframes, keyframes[1:])]


def loop_candidates(positions: np.ndarray, stamps_ns: Sequence[int], radius: float, min_time_gap_s: float,
                    max_per_source: int = 1) -> list[Pair]:
    """Revisits: scans within ``radius`` metres of an earlier scan recorded at least ``min_time_gap_s`` before.

    Each source scan keeps its ``max_per_source`` nearest such earlier scans (a loop-closure front end proposes a
    few candidates, not every neighbour).
    """
    positions = _positions(positions)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if len(stamps) != len(positions):
        raise ValueError(f"{len(positions)} positions but {len(stamps)} stamps")
    if radius <= 0 or min_time_gap_s < 0 or max_per_source < 1:
        raise ValueError("loop candidates need radius > 0, min_time_gap_s >= 0 and max_per_source >= 1")
    tree = cKDTree(positions)
    gap_ns = int(round(min_time_gap_s * 1e9))
    pairs = []
    for source, near in enumerate(tree.query_ball_point(positions, r=radius)):
        earlier = [t for t in near if stamps[source] - stamps[t] >= gap_ns and t < source]
        earlier.sort(key=lambda t: (np.linalg.norm(positions[source] - positions[t]), t))
        pairs.extend(Pair(t, source) for t in earlier[:max_per_source])
    return sorted(pairs, key=lambda p: (p.source, p.target))


def build_pairs(policy: str, positions: np.ndarray, stamps_ns: Sequence[int], k: int = 1,
                keyframe_distance: float = 1.0, loop_radius: float = 10.0, loop_min_gap_s: float = 30.0,
                loop_max_per_source: int = 1) -> list[Pair]:
    """Dispatch on the policy name (one of ``POLICIES``)."""
    if policy == "consecutive":
        return consecutive(len(stamps_ns))
    if policy == "every_k":
        return every_kth(len(stamps_ns), k)
    if policy == "keyframes":
        return keyframes_by_distance(positions, keyframe_distance)
    if policy == "loops":
        return loop_candidates(positions, stamps_ns, loop_radius, loop_min_gap_s, loop_max_per_source)
    raise ValueError(f"unknown pair policy '{policy}'; choose one of {', '.join(POLICIES)}")


def synchronized(source_stamps_ns: Sequence[int], target_stamps_ns: Sequence[int],
                 tolerance_ns: int) -> list[Pair]:
    """Two topics: each source scan with the target scan nearest in stamp, when within ``tolerance_ns``.

    Indices refer to each topic's own sequence (``target`` into the target topic).
    """
    targets = np.asarray(target_stamps_ns, dtype=np.int64)
    if not len(targets):
        return []
    order = np.argsort(targets, kind="stable")
    sorted_targets = targets[order]
    pairs = []
    for source, stamp in enumerate(np.asarray(source_stamps_ns, dtype=np.int64)):
        at = int(np.searchsorted(sorted_targets, stamp))
        options = [i for i in (at - 1, at) if 0 <= i < len(sorted_targets)]
        best = min(options, key=lambda i: (abs(int(sorted_targets[i]) - int(stamp)), i))
        if abs(int(sorted_targets[best]) - int(stamp)) <= tolerance_ns:
            pairs.append(Pair(int(order[best]), source))
    return pairs


def _positions(positions: np.ndarray) -> np.ndarray:
    positions = np.asarray(positions, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 3 or not np.isfinite(positions).all():
        raise ValueError(f"positions must be a finite (M, 3) array, got shape {positions.shape}")
    return positions
