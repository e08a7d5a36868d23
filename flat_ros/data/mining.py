"""Training pairs mined from a posed scan sequence: pseudo ground truth from the poses, refined and checked by ICP.

API. ``mine_pairs(scans, poses, indices, stamps_s, separation_m=(5, 30), revisit_min_gap_s=30, ...)`` takes the
scans of one recording (arrays, or paths read by ``load_cloud``), their world <- scan poses (N, 4, 4) and the scan
indices that may be paired. Candidates are every pair of those scans whose positions lie ``separation_m`` apart, and
every *revisit*: two scans at least ``revisit_min_gap_s`` apart in time and at most ``separation_m[1]`` apart in
space. Up to ``max_pairs`` candidates, drawn by ``seed`` evenly over separation bins and revisits, have their
pose-composed transform T_target_source = P_target^-1 P_source refined by open3d point-to-plane ICP
(``FitChecks``: 0.3 m voxels, 1 m correspondence distance); a pair is kept only if ICP converges (a second pass
from its result moves it by less than ``converge_m`` / ``converge_deg``), its fitness (share of source points
within ``fitness_radius_m`` of the target) reaches ``min_fitness``, ICP moves the prior by less than
``max_move_m`` / ``max_move_deg``, and the overlapping surfaces constrain translation in every direction
(smallest eigenvalue of the mean n n^T of their normals at least ``min_translation_constraint``). The result,
``MinedPairs``, holds the kept pairs and the counts: candidates, refined, kept, not refined (over ``max_pairs``)
and rejected by reason (``REJECTIONS``). ``write_pairs_dir(directory, batches)`` writes mined pairs of one or
more recordings in the repository's pairs format (``flat_ros/data/pairs_format.py``: ``pairs.json`` plus
``clouds/<sequence>_<index>.npy``), which ``PairsDirDataset``, ``flat-ros benchmark`` and training read.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence, Union

import numpy as np
from scipy.spatial import cKDTree

from flat_ros.geometry.preprocess import grid_subsample
from flat_ros.geometry.registrability import translation_constraint
from flat_ros.geometry.transforms import apply_transform, invert_transform, is_rigid, rotation_error_deg
from flat_ros.io.files import load_cloud, save_cloud
from flat_ros.registration.refine import refine

#: A scan as mine_pairs takes it: the points, or a cloud file to read.
ScanInput = Union[np.ndarray, str, Path]
#: Why a refined candidate was not kept, in the order the checks run.
REJECTIONS = ("icp_failed", "not_converged", "low_fitness", "large_correction", "degenerate")
#: Poses may be orthonormal to about this much (odometry files written with 6-9 digits).
POSE_RIGID_TOLERANCE = 1e-3
#: Separation bins over which candidates are drawn evenly (revisits are one more bin).
SEPARATION_BINS = 5


@dataclass(frozen=True)
class FitChecks:
    """ICP refinement and the checks a mined pair must pass (defaults: those that built the real val_pairs)."""

    voxel_size: float = 0.3
    max_correspondence_m: float = 1.0
    max_iterations: int = 50
    converge_iterations: int = 10
    converge_m: float = 0.02
    converge_deg: float = 0.1
    fitness_radius_m: float = 0.5
    min_fitness: float = 0.3
    max_move_m: float = 1.0
    max_move_deg: float = 3.0
    min_translation_constraint: float = 0.05
    normal_radius_m: float = 1.0

    def __post_init__(self) -> None:
        positive = ("voxel_size", "max_correspondence_m", "converge_m", "converge_deg", "fitness_radius_m",
                    "max_move_m", "max_move_deg", "normal_radius_m")
        bad = [name for name in positive if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0)]
        if bad or self.max_iterations < 1 or self.converge_iterations < 1:
            raise ValueError(f"FitChecks: {', '.join(bad) or 'iterations'} must be positive")
        if not 0.0 <= self.min_fitness <= 1.0 or not 0.0 <= self.min_translation_constraint <= 1.0 / 3.0:
            raise ValueError("FitChecks: min_fitness must be in [0, 1] and min_translation_constraint in [0, 1/3]")

    def refinement_section(self, iterations: int) -> dict[str, Any]:
        """The ``refinement`` section that ``flat_ros.registration.refine.refine`` reads (no verification: the
        checks here judge ICP's result instead)."""
        return {"voxel_size": self.voxel_size, "max_correspondence_distance": self.max_correspondence_m,
                "max_iterations": int(iterations), "open3d_variant": "point_to_plane", "verify": False,
                "verify_support_radius": self.max_correspondence_m, "verify_min_support": 0.0}


@dataclass
class MinedPair:
    """One kept pair: scan indices, the refined ground truth, its prior and what the checks measured."""

    source_index: int
    target_index: int
    T_target_source: np.ndarray
    T_prior: np.ndarray
    separation_m: float
    time_gap_s: float
    revisit: bool
    fitness: float
    move_m: float
    move_deg: float
    translation_constraint: float


@dataclass
class MinedPairs:
    """The pairs mining kept and the account of every candidate: ``candidates`` = ``refined`` +
    ``not_refined``, and ``refined`` = kept + the sum of ``rejected``."""

    pairs: list[MinedPair] = field(default_factory=list)
    candidates: int = 0
    revisit_candidates: int = 0
    refined: int = 0
    not_refined: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: {reason: 0 for reason in REJECTIONS})

    def counts(self) -> dict[str, Any]:
        """The counts as plain JSON values (what reports print)."""
        return {"candidates": self.candidates, "revisit_candidates": self.revisit_candidates,
                "refined": self.refined, "not_refined_over_max_pairs": self.not_refined, "kept": len(self.pairs),
                "kept_revisits": sum(p.revisit for p in self.pairs), "rejected": dict(self.rejected)}


def _points(scan: ScanInput, where: str) -> np.ndarray:
    """The finite points of a scan given as an array or a cloud file."""
    if isinstance(scan, (str, Path)):
        return load_cloud(scan)
    points = np.asarray(scan, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{where}: expected an (N, 3) array of points, got shape {points.shape}")
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        raise ValueError(f"{where}: the scan holds no finite point")
    return points


def _checked_inputs(scans: Sequence[ScanInput], poses: np.ndarray, indices: Sequence[int],
                    stamps_s: Sequence[float] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(scans):
        raise ValueError(f"mine_pairs: need one 4x4 pose per scan, got {len(scans)} scans and poses of shape "
                         f"{poses.shape}")
    indices = np.asarray(sorted(set(int(i) for i in indices)), dtype=np.int64)
    if len(indices) and (indices[0] < 0 or indices[-1] >= len(scans)):
        raise ValueError(f"mine_pairs: indices must lie in 0..{len(scans) - 1}, got {indices[0]}..{indices[-1]}")
    bad = [int(i) for i in indices if not is_rigid(poses[i], tol=POSE_RIGID_TOLERANCE)]
    if bad:
        raise ValueError(f"mine_pairs: {len(bad)} poses are not rigid transforms (first: scan {bad[0]})")
    stamps = np.arange(len(scans), dtype=np.float64) if stamps_s is None else np.asarray(stamps_s, dtype=float)
    if stamps.shape != (len(scans),) or not np.isfinite(stamps).all():
        raise ValueError(f"mine_pairs: need one finite stamp per scan, got {stamps.shape}")
    return poses, indices, stamps


def candidate_pairs(positions: np.ndarray, stamps_s: np.ndarray, indices: np.ndarray,
                    separation_m: tuple[float, float], revisit_min_gap_s: float) -> list[tuple[int, int, bool]]:
    """(source, target, revisit) for every pair of ``indices`` that is ``separation_m`` apart, or a revisit (at
    least ``revisit_min_gap_s`` apart in time, at most the largest separation in space); the source is the later
    scan."""
    lo, hi = separation_m
    if not 0.0 <= lo < hi:
        raise ValueError(f"separation_m must be (lo, hi) with 0 <= lo < hi, got {separation_m}")
    tree = cKDTree(positions[indices])
    found = []
    for a, b in sorted(tree.query_pairs(hi, output_type="set")):
        i, j = int(indices[a]), int(indices[b])
        distance = float(np.linalg.norm(positions[i] - positions[j]))
        revisit = abs(stamps_s[j] - stamps_s[i]) >= revisit_min_gap_s
        if revisit or distance >= lo:
            found.append((j, i, bool(revisit)) if stamps_s[j] >= stamps_s[i] else (i, j, bool(revisit)))
    return found


def _draw(candidates: list[tuple[int, int, bool]], positions: np.ndarray, separation_m: tuple[float, float],
          max_pairs: int | None, rng: np.random.Generator) -> list[tuple[int, int, bool]]:
    """Up to ``max_pairs`` candidates, round-robin over separation bins and the revisits, random within each."""
    if max_pairs is None or len(candidates) <= max_pairs:
        return candidates
    lo, hi = separation_m
    edges = np.linspace(lo, hi, SEPARATION_BINS + 1)
    bins: list[list[int]] = [[] for _ in range(SEPARATION_BINS + 1)]
    for number, (i, j, revisit) in enumerate(candidates):
        distance = float(np.linalg.norm(positions[i] - positions[j]))
        slot = SEPARATION_BINS if revisit else min(int(np.searchsorted(edges, distance, "right")) - 1,
                                                   SEPARATION_BINS - 1)
        bins[slot].append(number)
    queues = [list(rng.permutation(b)) for b in bins if b]
    chosen: list[int] = []
    while len(chosen) < max_pairs:
        for queue in queues:
            if queue and len(chosen) < max_pairs:
                chosen.append(int(queue.pop()))
    return [candidates[number] for number in sorted(chosen)]


def check_pair(source: np.ndarray, target: np.ndarray, T_prior: np.ndarray,
               checks: FitChecks) -> tuple[str, dict[str, Any]]:
    """Refine ``T_prior`` by ICP and run the fit checks: (rejection reason or '', measurements with the refined
    transform under 'T')."""
    try:
        first = refine(source, target, T_prior, "open3d", checks.refinement_section(checks.max_iterations))
        again = refine(source, target, first.T_after, "open3d", checks.refinement_section(checks.converge_iterations))
    except ValueError as error:
        return "icp_failed", {"error": str(error)}
    T = first.T_after
    delta = T @ invert_transform(T_prior)
    measured: dict[str, Any] = {"T": T, "move_m": float(np.linalg.norm(delta[:3, 3])),
                                "move_deg": rotation_error_deg(delta[:3, :3], np.eye(3))}
    if again.translation_change >= checks.converge_m or again.rotation_change_deg >= checks.converge_deg:
        return "not_converged", measured
    source_down, target_down = (grid_subsample(points, checks.voxel_size) for points in (source, target))
    distance, _ = cKDTree(target_down).query(apply_transform(T, source_down), k=1,
                                             distance_upper_bound=checks.fitness_radius_m)
    overlapping = np.isfinite(distance)
    measured["fitness"] = float(np.mean(overlapping))
    if measured["fitness"] < checks.min_fitness:
        return "low_fitness", measured
    if measured["move_m"] >= checks.max_move_m or measured["move_deg"] >= checks.max_move_deg:
        return "large_correction", measured
    measured["translation_constraint"] = translation_constraint(source_down[overlapping], checks.normal_radius_m)
    if measured["translation_constraint"] < checks.min_translation_constraint:
        return "degenerate", measured
    return "", measured


def mine_pairs(scans: Sequence[ScanInput], poses: np.ndarray, indices: Sequence[int] | None = None,
               stamps_s: Sequence[float] | None = None, separation_m: tuple[float, float] = (5.0, 30.0),
               revisit_min_gap_s: float = 30.0, max_pairs: int | None = 300, seed: int = 0,
               checks: FitChecks = FitChecks()) -> MinedPairs:
    """Mine, refine and check training pairs among ``scans[indices]`` (all scans when None); see the module notes.

    ``stamps_s`` are the scans' times in seconds (default: the scan number, so a revisit then needs
    ``revisit_min_gap_s`` scans between the two). Raises ValueError for mismatched inputs or non-rigid poses.
    """
    indices = range(len(scans)) if indices is None else indices
    poses, indices, stamps = _checked_inputs(scans, poses, indices, stamps_s)
    if max_pairs is not None and max_pairs < 1:
        raise ValueError(f"mine_pairs: max_pairs must be at least 1 (or None), got {max_pairs}")
    positions = poses[:, :3, 3]
    candidates = candidate_pairs(positions, stamps, indices, separation_m, revisit_min_gap_s)
    drawn = _draw(candidates, positions, separation_m, max_pairs, np.random.default_rng(seed))
    mined = MinedPairs(candidates=len(candidates), revisit_candidates=sum(c[2] for c in candidates),
                       refined=len(drawn), not_refined=len(candidates) - len(drawn))
    cache: dict[int, np.ndarray] = {}

    def scan(index: int) -> np.ndarray:
        if index not in cache:
            cache[index] = _points(scans[index], f"scan {index}")
        return cache[index]

    for i, j, revisit in drawn:
        T_prior = invert_transform(poses[j]) @ poses[i]
        reason, measured = check_pair(scan(i), scan(j), T_prior, checks)
        if reason:
            mined.rejected[reason] += 1
            continue
        mined.pairs.append(MinedPair(i, j, measured["T"], T_prior, float(np.linalg.norm(positions[i] - positions[j])),
                                     float(abs(stamps[i] - stamps[j])), revisit, measured["fitness"],
                                     measured["move_m"], measured["move_deg"], measured["translation_constraint"]))
    return mined


def write_pairs_dir(directory: str | Path,
                    batches: Iterable[tuple[str, Sequence[ScanInput], MinedPairs]],
                    category: str = "outdoor-mined") -> int:
    """Write the mined pairs of each (sequence name, its scans, its MinedPairs) batch as a pairs-format directory;
    every scan a pair uses is saved once as ``clouds/<name>_<index>.npy`` (float32). Returns the number of pairs.

    Raises ValueError when ``directory/pairs.json`` already exists or two batches share a name.
    """
    directory = Path(directory)
    listing = directory / "pairs.json"
    if listing.exists():
        raise ValueError(f"{listing} already exists; mined pairs are never written over another set")
    (directory / "clouds").mkdir(parents=True, exist_ok=True)
    entries: list[dict[str, Any]] = []
    names: set[str] = set()
    for name, scans, mined in batches:
        if name in names:
            raise ValueError(f"write_pairs_dir: two batches are named {name!r}")
        names.add(name)
        written: set[int] = set()
        for pair in mined.pairs:
            for index in (pair.source_index, pair.target_index):
                if index not in written:
                    save_cloud(directory / "clouds" / f"{name}_{index:06d}.npy",
                               _points(scans[index], f"{name} scan {index}").astype(np.float32))
                    written.add(index)
            entries.append({
                "id": f"{name}_{pair.source_index:06d}_{pair.target_index:06d}", "category": category,
                "source": f"clouds/{name}_{pair.source_index:06d}.npy",
                "target": f"clouds/{name}_{pair.target_index:06d}.npy",
                "T_target_source": np.asarray(pair.T_target_source).tolist(),
                "gt_source": "poses refined by point-to-plane ICP", "sequence": name,
                "source_index": pair.source_index, "target_index": pair.target_index,
                "separation_m": round(pair.separation_m, 3), "time_gap_s": round(pair.time_gap_s, 3),
                "revisit": pair.revisit, "icp_fitness": round(pair.fitness, 4),
                "icp_move_m": round(pair.move_m, 4), "icp_move_deg": round(pair.move_deg, 4),
                "translation_constraint": round(pair.translation_constraint, 4)})
    listing.write_text(json.dumps(entries, indent=1) + "\n", encoding="utf-8")
    return len(entries)
