"""Room axes: candidate rotations of an indoor pair from the dominant directions of its surfaces, each scored by how
well the two clouds overlap at the best shift.

Why: the indoor network was trained without rotation augmentation and expects up to about 50 degrees between two
fragments, but a camera is held any way. Rooms are built of floors, walls and furniture faces at right angles, so
each fragment's dominant surface directions form a frame (its room axes), and when two fragments see the same
walls, the rotation between them is one of the 24 ways to lay one frame onto the other. Each of those rotations is
scored by the best overlap of the two clouds' occupancy grids over every shift (one FFT correlation, as the
outdoor bird's-eye candidates do in the plane: :mod:`flat_ros.registration.bev_correlation`). The heading search
shows the network the source turned by the best of them, so that the network sees the small rotation it was
trained on. The correlation's poses are not weighed themselves: on simulated rooms, refined by ICP, they won by fit
where KISS-Matcher was right, and a room turned by 90 degrees fits about as well as the truth. The view is an option
of the indoor preset (``heading_search.room_axes``), off by default: the indoor model card says what it gains on
real turned fragments and what it costs.

The axes are found from normals alone: the direction most normals lie within ``AXIS_TOLERANCE_DEG`` of (either
sign), then the one most of the normals square to it lie along. A fragment without a dominant direction (a
sphere, scattered clutter) has no axes and gives no candidate.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import fft
from scipy.ndimage import gaussian_filter

from flat_ros.geometry.registrability import surface_normals
from flat_ros.geometry.transforms import make_transform
from flat_ros.registration.bev_correlation import circular_shift, occupancy
from flat_ros.registration.section_values import section_values

#: Normals within this angle of a direction (either sign) count for it (degrees).
AXIS_TOLERANCE_DEG = 10.0
#: Normals within this angle of square to the first axis are the candidates for the second (degrees).
SQUARE_TOLERANCE_DEG = 15.0
#: Fewer normals than this along an axis, or a smaller share of them: the cloud has no dominant direction there
#: (normals spread evenly over the sphere put 1.5 % within 10 degrees of any direction).
MIN_AXIS_NORMALS = 30
MIN_AXIS_SHARE = 0.05
#: Directions tried per axis: an evenly strided subset of the normals themselves.
MAX_TRIED_DIRECTIONS = 300
#: Normals estimated per cloud (an evenly strided subset of its points): enough to find two directions.
AXIS_NORMALS = 2000
#: Threads of each FFT (the network is idle meanwhile).
FFT_WORKERS = 2
#: Largest grid side (cells): the cell grows with the clouds' extent so that one correlation stays cheap.
MAX_GRID_CELLS = 64

#: The preset key of these settings, inside ``heading_search``.
KEY = "room_axes"
NAME = f"heading_search.{KEY}"


def _signed_permutations() -> np.ndarray:
    """The 24 rotations that map the coordinate axes onto themselves (signed permutation matrices, det +1)."""
    found = []
    for order in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            G = np.zeros((3, 3))
            G[range(3), order] = signs
            if np.linalg.det(G) > 0:
                found.append(G)
    return np.stack(found)


AXIS_SYMMETRIES = _signed_permutations()


@dataclass(frozen=True)
class AxisCandidate:
    """A candidate T_target_source (a rotation laying the source's room axes onto the target's, and the shift at
    which the turned source's occupied cells best land on the target's) and the share of them that do."""

    T_target_source: np.ndarray
    score: float


@dataclass(frozen=True)
class RoomAxes:
    """The ``heading_search.room_axes`` settings: the finest grid cell (m) and how many of the best rotations the
    search shows the network as views."""

    cell: float
    views: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cell) and self.cell > 0.0):
            raise ValueError(f"{NAME}.cell must be > 0 (m), got {self.cell}")
        if not 1 <= self.views <= len(AXIS_SYMMETRIES):
            raise ValueError(f"{NAME}.views must be an integer in [1, {len(AXIS_SYMMETRIES)}], got {self.views}")

    @classmethod
    def from_section(cls, section: Any) -> "RoomAxes | None":
        """The settings from the preset's mapping (None or absent: no room-axis candidates); unknown or missing
        keys are errors."""
        values = section_values(section, NAME, ("cell",), ("views",))
        return None if values is None else cls(**values)

    def candidates_of(self, source: np.ndarray, target: np.ndarray, normal_radius: float) -> list[AxisCandidate]:
        """:func:`axis_candidates` of two clouds with these settings."""
        return axis_candidates(source, target, self.cell, normal_radius)


def _dominant_direction(normals: np.ndarray) -> np.ndarray | None:
    """The unit direction most of ``normals`` lie within AXIS_TOLERANCE_DEG of (either sign), refined as the
    principal direction of those normals; None when fewer than MIN_AXIS_NORMALS or MIN_AXIS_SHARE of them do."""
    if len(normals) < MIN_AXIS_NORMALS:
        return None
    tried = normals[::-(-len(normals) // MAX_TRIED_DIRECTIONS)]
    near = np.abs(normals @ tried.T) > math.cos(math.radians(AXIS_TOLERANCE_DEG))
    counts = near.sum(axis=0)
    best = int(np.argmax(counts))
    if counts[best] < max(MIN_AXIS_NORMALS, MIN_AXIS_SHARE * len(normals)):
        return None
    members = normals[near[:, best]]
    return np.linalg.eigh(members.T @ members)[1][:, -1]


def room_axes(points: np.ndarray, normal_radius: float) -> np.ndarray | None:
    """The room axes of a cloud (N, 3) as the columns of a rotation matrix: its dominant surface direction, the
    dominant one square to it, and their cross product; None when it has no two such directions."""
    normals = surface_normals(np.asarray(points, dtype=np.float64), normal_radius, AXIS_NORMALS)
    first = _dominant_direction(normals)
    if first is None:
        return None
    square = normals[np.abs(normals @ first) < math.sin(math.radians(SQUARE_TOLERANCE_DEG))]
    square = square - np.outer(square @ first, first)
    square /= np.linalg.norm(square, axis=1, keepdims=True)
    second = _dominant_direction(square)
    if second is None:
        return None
    second = second - (second @ first) * first
    second /= np.linalg.norm(second)
    return np.stack([first, second, np.cross(first, second)], axis=1)


def axis_rotations(source_axes: np.ndarray, target_axes: np.ndarray) -> np.ndarray:
    """The 24 rotations (24, 3, 3) that lay the source's axes onto the target's in every order and sense."""
    return target_axes @ AXIS_SYMMETRIES @ source_axes.T


def axis_candidates(source: np.ndarray, target: np.ndarray, cell: float,
                    normal_radius: float) -> list[AxisCandidate]:
    """Every rotation of :func:`axis_rotations` with the shift at which the turned source best overlaps the
    target, best first (``source``, ``target``: (n, 3) points). The grid is centred on each cloud's centroid, its
    cell ``cell`` or, for clouds wider than MAX_GRID_CELLS cells, coarser; the target's grid is blurred by a cell
    so that a pose between grid steps still scores. Empty when either cloud is empty or has no room axes."""
    if not (math.isfinite(cell) and cell > 0 and normal_radius > 0):
        raise ValueError(f"axis_candidates needs cell > 0 and normal_radius > 0, got {cell} and {normal_radius}")
    if not len(source) or not len(target):
        return []
    source_axes, target_axes = room_axes(source, normal_radius), room_axes(target, normal_radius)
    if source_axes is None or target_axes is None:
        return []
    source_centre, target_centre = source.mean(axis=0), target.mean(axis=0)
    reach = max(float(np.abs(source - source_centre).max()), float(np.abs(target - target_centre).max()))
    cell = max(cell, 2.0 * (reach + cell) / (MAX_GRID_CELLS - 2))
    side = min(2 ** math.ceil(math.log2(2.0 * reach / cell + 2.0)), MAX_GRID_CELLS)
    target_grid = gaussian_filter(occupancy(target - target_centre, cell, side), sigma=1.0, mode="wrap")
    target_spectrum = fft.rfftn(target_grid, workers=FFT_WORKERS)
    found = []
    for R in axis_rotations(source_axes, target_axes):
        source_grid = occupancy((source - source_centre) @ R.T, cell, side)
        occupied = float(source_grid.sum())
        if occupied == 0.0:
            continue
        spectrum = target_spectrum * np.conj(fft.rfftn(source_grid, workers=FFT_WORKERS))
        correlation = fft.irfftn(spectrum, s=source_grid.shape, workers=FFT_WORKERS)
        peak = np.unravel_index(int(np.argmax(correlation)), correlation.shape)
        shift = circular_shift(np.array(peak), side, cell)
        found.append(AxisCandidate(make_transform(R, target_centre + shift - R @ source_centre),
                                   float(correlation[peak]) / occupied))
    found.sort(key=lambda candidate: -candidate.score)
    return found
