"""Bird's-eye correlation: candidate poses of a level LiDAR scan pair from the overlap of their occupancy grids seen
from above, over every yaw.

Why: on real LiDAR pairs the network's answer often fails in one of two ways a search over poses in the ground
plane can undo: the source turned by a large yaw (a hand-held sensor, a loop driven the other way), or the right
rotation with the scan left where it was (a road lined by parallel banks, where the ground rings of a spinning
LiDAR fit a zero motion). For a sensor with z up (REP 103), the pose between two scans is mostly a yaw and a shift
in x and y, and the walls, poles and facades a scan sees (:mod:`flat_ros.geometry.surfaces`) form a plan of the
place. So the source's plan, turned by each yaw in turn, is slid over the target's by one FFT correlation, and the
peaks are the shifts at which most of the source's occupied cells land on the target's. The target's plan is
blurred by a cell so that a shift or a yaw between grid steps still scores.

The candidates are coarse (a cell, half a yaw step): they are meant to be refined by ICP and weighed by their fit,
as the heading search does (:mod:`flat_ros.registration.heading_search`). Their support is the source points that
lie within a cell of a target point under the candidate, as matches: what the calibration counts as consensus.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter, maximum_filter
from scipy.spatial import cKDTree

from flat_ros.geometry.transforms import (apply_transform, axis_angle_to_matrix, make_transform,
                                          rotation_error_deg, translation_error)
from flat_ros.registration.result import Correspondences
from flat_ros.registration.section_values import section_values

#: Largest grid side (cells): bounds the FFT's cost whatever the clouds' extent (at 0.5 m cells: +-128 m).
MAX_GRID_CELLS = 512
#: Peaks kept per yaw: the best shift and the best one away from it (a street's slide is the usual rival).
PEAKS_PER_YAW = 2
#: Most candidates a search may weigh (each costs an ICP).
MAX_CANDIDATES = 20
#: Side of the window (cells) a peak is the largest in.
PEAK_WINDOW_CELLS = 9


#: The preset key of these settings, inside ``heading_search``.
KEY = "bev_correlation"
NAME = f"heading_search.{KEY}"


@dataclass(frozen=True)
class BevCorrelation:
    """The ``heading_search.bev_correlation`` settings: the grid cell (m), the yaw step (degrees) and how many
    candidates the search weighs."""

    cell: float
    yaw_step_deg: float
    candidates: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cell) and self.cell > 0.0):
            raise ValueError(f"{NAME}.cell must be > 0 (m), got {self.cell}")
        if not (math.isfinite(self.yaw_step_deg) and 0.0 < self.yaw_step_deg <= 180.0):
            raise ValueError(f"{NAME}.yaw_step_deg must be in (0, 180], got {self.yaw_step_deg}")
        if not 1 <= self.candidates <= MAX_CANDIDATES:
            raise ValueError(f"{NAME}.candidates must be an integer in [1, {MAX_CANDIDATES}], got {self.candidates}")

    @classmethod
    def from_section(cls, section: Any) -> "BevCorrelation | None":
        """The settings from the preset's mapping (None or absent: no bird's-eye candidates); unknown or missing
        keys are errors."""
        values = section_values(section, NAME, ("cell", "yaw_step_deg"), ("candidates",))
        return None if values is None else cls(**values)

    def candidates_of(self, source: np.ndarray, target: np.ndarray) -> list["BevCandidate"]:
        """:func:`bev_candidates` of two clouds with these settings."""
        return bev_candidates(source, target, self.cell, self.yaw_step_deg, self.candidates)


@dataclass(frozen=True)
class BevCandidate:
    """A candidate T_target_source (yaw about z and a shift in x, y) and the share of the source's occupied cells
    it lays on the target's (blurred) occupied cells."""

    T_target_source: np.ndarray
    score: float


def _grid_side(source: np.ndarray, target: np.ndarray, cell: float) -> int:
    """The side (cells, a power of two) of a square grid centred on the origin that holds both clouds' xy."""
    reach = max(float(np.abs(cloud[:, :2]).max()) if len(cloud) else 0.0 for cloud in (source, target))
    side = 2 ** math.ceil(math.log2(max(2.0 * reach / cell + 2.0, 8.0)))
    return min(side, MAX_GRID_CELLS)


def occupancy(points: np.ndarray, cell: float, side: int) -> np.ndarray:
    """A grid of ``side`` cells along each axis of ``points`` (n, d), centred on the origin: 1 in every cell holding
    a point, else 0 (points outside are left out)."""
    index = np.floor(points / cell).astype(np.int64) + side // 2
    inside = ((index >= 0) & (index < side)).all(axis=1)
    grid = np.zeros((side,) * points.shape[1], dtype=np.float32)
    grid[tuple(index[inside].T)] = 1.0
    return grid


def circular_shift(index: np.ndarray, side: int, cell: float) -> np.ndarray:
    """The shift (m) that cell ``index`` of a circular correlation over ``side`` cells stands for: indices past
    half the side are negative shifts."""
    return ((np.asarray(index) + side // 2) % side - side // 2) * cell


def _peaks(correlation: np.ndarray, count: int) -> list[tuple[int, int, float]]:
    """The ``count`` highest local maxima of a circular correlation (cells that are the largest within
    PEAK_WINDOW_CELLS): a shift along a ridge next to a peak is the same answer, a second maximum on the ridge a
    rival (a street's slide)."""
    local = correlation == maximum_filter(correlation, size=PEAK_WINDOW_CELLS, mode="wrap")
    rows, cols = np.nonzero(local)
    values = correlation[rows, cols]
    best = np.argsort(-values)[:count]
    return [(int(rows[k]), int(cols[k]), float(values[k])) for k in best]


def _same(a: BevCandidate, b: BevCandidate, yaw_step_deg: float, cell: float) -> bool:
    """Whether two candidates are one pose: yaws within a step and shifts within half a peak window."""
    turn = rotation_error_deg(a.T_target_source[:3, :3], b.T_target_source[:3, :3])
    shift = translation_error(a.T_target_source[:2, 3], b.T_target_source[:2, 3])
    return turn <= yaw_step_deg * 1.01 and shift <= PEAK_WINDOW_CELLS // 2 * cell


def bev_candidates(source: np.ndarray, target: np.ndarray, cell: float, yaw_step_deg: float,
                   count: int) -> list[BevCandidate]:
    """The ``count`` best distinct candidates T_target_source of the source's plan on the target's, best first,
    over yaws 0, ``yaw_step_deg``, ... below 360 (``source``, ``target``: (n, 3) points, e.g. those on steep
    surfaces). Empty when either cloud is."""
    if not (cell > 0 and 0 < yaw_step_deg <= 180 and count >= 1):
        raise ValueError(f"bev_candidates needs cell > 0, 0 < yaw_step_deg <= 180 and count >= 1, got {cell}, "
                         f"{yaw_step_deg} and {count}")
    if not len(source) or not len(target):
        return []
    side = _grid_side(source, target, cell)
    target_grid = gaussian_filter(occupancy(target[:, :2], cell, side), sigma=1.0, mode="wrap")
    target_spectrum = np.fft.rfft2(target_grid)
    yaw_step = math.radians(yaw_step_deg)
    found: list[BevCandidate] = []
    for yaw in np.arange(0.0, 2.0 * math.pi - 1e-9, yaw_step):
        turn = make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, yaw])), np.zeros(3))
        source_grid = occupancy(source[:, :2] @ turn[:2, :2].T, cell, side)
        occupied = float(source_grid.sum())
        if occupied == 0.0:
            continue
        # correlation[k] = sum_x target[x + k] source[x]: the source's plan shifted by k cells onto the target's
        correlation = np.fft.irfft2(target_spectrum * np.conj(np.fft.rfft2(source_grid)), s=(side, side))
        for i, j, value in _peaks(correlation, PEAKS_PER_YAW):
            T = turn.copy()
            T[:2, 3] = circular_shift(np.array([i, j]), side, cell)
            found.append(BevCandidate(T, value / occupied))
    found.sort(key=lambda candidate: -candidate.score)
    kept: list[BevCandidate] = []
    for candidate in found:
        if not any(_same(candidate, other, yaw_step_deg, cell) for other in kept):
            kept.append(candidate)
            if len(kept) == count:
                break
    return kept


def support(source: np.ndarray, target: cKDTree, T: np.ndarray, radius: float) -> Correspondences:
    """The source points within ``radius`` of a target point under ``T`` (``target``: the target's KD-tree, built
    once per pair), paired with those target points: the matches a candidate rests on."""
    distance, index = target.query(apply_transform(T, source), k=1, distance_upper_bound=radius)
    near = distance < radius
    return Correspondences(source[near], np.asarray(target.data)[index[near]], 1.0 - distance[near] / radius)
