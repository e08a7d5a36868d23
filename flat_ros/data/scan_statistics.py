"""The statistics of a LiDAR scan that a network sees, to compare simulated scans with real ones.

Every figure is taken after the preset's own preprocessing (range crop, then voxel means; the outdoor preset:
1.5-60 m, 0.6 m voxels), so a real scan that arrives 0.1 m voxelised and a simulated one at full density are
compared as the network receives them. Per scan: the point count; the share of points in range bins; the ground
plane (a seeded RANSAC over points below the sensor, normal within 25 degrees of the sensor's z axis), the share
of points on it and the sensor's height above it; the elevation of the points seen from the sensor (the vertical
field of view and the beam pattern); the mean nearest-neighbour spacing in range bins (density against range); the
local shape of each point's neighbourhood by PCA (linear, planar, scattered: the scattered share is the
vegetation-like, unstructured part); and the height of the points above the ground. :func:`summarise` takes the
median of each figure over many scans.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from flat_ros.geometry.preprocess import preprocess_cloud
from flat_ros.io.files import LOAD_SUFFIXES, load_cloud

#: Range bin edges (m) of the range histogram and of the density-against-range figures.
RANGE_EDGES = (1.5, 5.0, 10.0, 20.0, 40.0, 60.0)
#: Elevation bin edges (degrees) of the beam pattern.
ELEVATION_EDGES = (-50.0, -30.0, -20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0, 50.0)
#: Height bin edges (m above the fitted ground) of the height distribution.
HEIGHT_EDGES = (-1.0, 0.3, 1.0, 2.0, 4.0, 8.0, 30.0)
#: A point is on the ground when it lies within this distance (m) of the fitted plane.
GROUND_TOLERANCE = 0.3
#: Largest angle (degrees) between the ground plane's normal and the sensor's z axis.
GROUND_MAX_TILT_DEG = 25.0
#: Neighbours of the local PCA (within PCA_RADIUS metres; fewer than PCA_MIN_NEIGHBORS: the point is isolated).
PCA_NEIGHBORS = 12
PCA_RADIUS_VOXELS = 4.0
PCA_MIN_NEIGHBORS = 6


@dataclass(frozen=True)
class Preprocessing:
    """The preset's preprocessing the statistics are taken after."""

    voxel_size: float = 0.6
    range_crop: tuple[float, float] = (1.5, 60.0)

    @classmethod
    def from_preset(cls, cfg: dict) -> "Preprocessing":
        """The ``preprocessing`` section of a preset config (``flat_ros.config.load_config``)."""
        pre = cfg["preprocessing"]
        crop = pre.get("range_crop")
        return cls(float(pre["voxel_size"]), tuple(float(v) for v in crop) if crop else (0.0, np.inf))


def _bin_shares(values: np.ndarray, edges: Sequence[float], name: str) -> dict[str, float]:
    """Share of ``values`` in each bin of ``edges`` (values outside all bins are counted in none)."""
    counts, _ = np.histogram(values, bins=np.asarray(edges, dtype=float))
    total = max(len(values), 1)
    return {f"{name} {lo:g}..{hi:g}": float(c / total) for lo, hi, c in zip(edges[:-1], edges[1:], counts)}


def fit_ground(points: np.ndarray, rng: np.random.Generator, iterations: int = 200
               ) -> tuple[np.ndarray, float] | None:
    """The ground plane (unit normal n with n_z > 0, offset d: n.p + d = 0) by RANSAC over points below the sensor.

    Candidate planes through three random points below the sensor whose normal is within ``GROUND_MAX_TILT_DEG``
    of z are scored by their inliers within ``GROUND_TOLERANCE``; the best is refined by least squares on its
    inliers. None when fewer than 30 points lie below the sensor or no candidate is level enough.
    """
    below = points[points[:, 2] < 0.0]
    if len(below) < 30:
        return None
    triples = below[rng.integers(0, len(below), size=(iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    normals = normals / np.maximum(norms, 1e-12)[:, None] * np.sign(normals[:, 2:3] + 1e-12)
    level = (norms > 1e-9) & (normals[:, 2] >= np.cos(np.radians(GROUND_MAX_TILT_DEG)))
    if not level.any():
        return None
    normals, offsets = normals[level], -np.einsum("ij,ij->i", normals[level], triples[level, 0])
    scores = (np.abs(below @ normals.T + offsets) < GROUND_TOLERANCE).sum(axis=0)
    best = int(np.argmax(scores))
    inliers = below[np.abs(below @ normals[best] + offsets[best]) < GROUND_TOLERANCE]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
    normal = normal if normal[2] > 0 else -normal
    return normal, float(-normal @ centre)


def _local_shapes(points: np.ndarray, radius: float) -> dict[str, float]:
    """Shares of points whose neighbourhood is dominantly linear, planar or scattered (and isolated ones)."""
    k = min(PCA_NEIGHBORS, len(points))
    distance, index = cKDTree(points).query(points, k=k, distance_upper_bound=radius)
    valid = np.isfinite(distance)
    enough = valid.sum(axis=1) >= PCA_MIN_NEIGHBORS
    neighbours = points[np.where(valid, index, 0)]
    weights = valid[..., None].astype(float)
    count = np.maximum(weights.sum(axis=1), 1.0)
    centred = (neighbours - ((neighbours * weights).sum(axis=1) / count)[:, None, :]) * weights
    covariance = np.einsum("nki,nkj->nij", centred, centred) / count[..., None]
    eigen = np.linalg.eigvalsh(covariance)[:, ::-1]   # l1 >= l2 >= l3
    l1 = np.maximum(eigen[:, 0], 1e-12)
    shape = np.stack([(eigen[:, 0] - eigen[:, 1]) / l1, (eigen[:, 1] - eigen[:, 2]) / l1, eigen[:, 2] / l1], axis=1)
    label = np.argmax(shape, axis=1)
    total = len(points)
    return {"linear share": float(np.sum(enough & (label == 0)) / total),
            "planar share": float(np.sum(enough & (label == 1)) / total),
            "scattered (vegetation-like) share": float(np.sum(enough & (label == 2)) / total),
            "isolated share": float(np.sum(~enough) / total)}


def _spacing_by_range(points: np.ndarray, ranges: np.ndarray) -> dict[str, float]:
    """Mean distance to the nearest other point, per range bin (NaN for an empty bin)."""
    nearest = cKDTree(points).query(points, k=2)[0][:, 1]
    out = {}
    for lo, hi in zip(RANGE_EDGES[:-1], RANGE_EDGES[1:]):
        inside = (ranges >= lo) & (ranges < hi)
        out[f"spacing m {lo:g}..{hi:g} m"] = float(nearest[inside].mean()) if inside.any() else float("nan")
    return out


def scan_statistics(points: np.ndarray, preprocessing: Preprocessing = Preprocessing(), seed: int = 0
                    ) -> dict[str, float]:
    """The statistics of one scan (sensor frame, sensor at the origin, z up) after ``preprocessing``.

    Raises ValueError when fewer than 20 points are left after the preprocessing (no statistic means anything).
    """
    cloud = preprocess_cloud(points, preprocessing.voxel_size, None, preprocessing.range_crop).astype(np.float64)
    if len(cloud) < 20:
        raise ValueError(f"scan_statistics: only {len(cloud)} points left after the range crop "
                         f"{preprocessing.range_crop} and {preprocessing.voxel_size} m voxels; need at least 20")
    ranges = np.linalg.norm(cloud, axis=1)
    elevation = np.degrees(np.arcsin(np.clip(cloud[:, 2] / ranges, -1.0, 1.0)))
    stats: dict[str, float] = {"points": float(len(cloud)), "median range m": float(np.median(ranges))}
    stats.update(_bin_shares(ranges, RANGE_EDGES, "range m"))
    stats["elevation p1 deg"], stats["elevation p99 deg"] = (float(v) for v in np.percentile(elevation, [1, 99]))
    stats["vertical fov deg"] = stats["elevation p99 deg"] - stats["elevation p1 deg"]
    stats.update(_bin_shares(elevation, ELEVATION_EDGES, "elevation deg"))
    stats.update(_spacing_by_range(cloud, ranges))
    stats.update(_local_shapes(cloud, PCA_RADIUS_VOXELS * preprocessing.voxel_size))
    ground = fit_ground(cloud, np.random.default_rng(seed))
    if ground is None:
        height = np.full(len(cloud), np.nan)
        stats["ground share"], stats["sensor height m"] = 0.0, float("nan")
    else:
        normal, offset = ground
        height = cloud @ normal + offset
        stats["ground share"] = float(np.mean(np.abs(height) < GROUND_TOLERANCE))
        stats["sensor height m"] = offset
    stats.update(_bin_shares(height, HEIGHT_EDGES, "height m"))
    return stats


def summarise(per_scan: Iterable[dict[str, float]]) -> dict[str, float]:
    """The median of every statistic over the scans (NaN entries ignored), plus the number of scans."""
    rows = list(per_scan)
    if not rows:
        raise ValueError("summarise: no scans")
    summary = {"scans": float(len(rows))}
    for key in rows[0]:
        values = np.array([row[key] for row in rows], dtype=float)
        summary[key] = float(np.nanmedian(values)) if np.isfinite(values).any() else float("nan")
    return summary


def sequence_scan_paths(directory: str | Path, role: str = "train", limit: int | None = None) -> list[Path]:
    """The scan files of a real sequence directory (``scans/`` beside a ``meta.json``, as in ../shared/data/
    real_lidar) or of a plain directory of scans, sorted by name; ``limit`` keeps that many evenly spaced.

    ``role='train'`` keeps only the scan indices the sequence's ``meta.json`` marks for training (its ``roles``),
    so that the simulator is never tuned on validation scans; a sequence without a train range is an error then.
    ``role='all'`` keeps every scan.
    """
    root = Path(directory)
    scans_dir = root / "scans" if (root / "scans").is_dir() else root
    if not scans_dir.is_dir():
        raise FileNotFoundError(f"{root}: no such scan directory")
    paths = sorted(p for p in scans_dir.iterdir() if p.suffix.lower() in LOAD_SUFFIXES)
    if not paths:
        raise ValueError(f"{scans_dir}: no scan files ({', '.join(LOAD_SUFFIXES)})")
    if role not in ("train", "all"):
        raise ValueError(f"role must be 'train' or 'all', got {role!r}")
    meta_path = root / "meta.json"
    if role == "train" and meta_path.is_file():
        train = json.loads(meta_path.read_text(encoding="utf-8")).get("roles", {}).get("train")
        if not train:
            raise ValueError(f"{root}: meta.json marks no train scans; pass role 'all' to measure every scan")
        lo, hi = int(train[0]), int(train[1])
        paths = paths[lo:hi + 1]
    if limit is not None and len(paths) > limit:
        paths = [paths[i] for i in np.linspace(0, len(paths) - 1, limit).round().astype(int)]
    return paths


def files_statistics(paths: Sequence[Path], preprocessing: Preprocessing = Preprocessing()) -> dict[str, float]:
    """:func:`summarise` over the scans in ``paths`` (each a point cloud file in its sensor frame)."""
    return summarise(scan_statistics(load_cloud(path), preprocessing, seed=i) for i, path in enumerate(paths))


def markdown_table(columns: dict[str, dict[str, float]]) -> str:
    """A Markdown table: one row per statistic, one column per summary (name -> :func:`summarise` output)."""
    if not columns:
        raise ValueError("markdown_table: no columns")
    names = list(columns)
    keys = list(dict.fromkeys(key for summary in columns.values() for key in summary))
    lines = ["| statistic | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in keys:
        cells = []
        for name in names:
            value = columns[name].get(key, float("nan"))
            cells.append("-" if not np.isfinite(value) else f"{value:.0f}" if abs(value) >= 100 else f"{value:.2f}")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
