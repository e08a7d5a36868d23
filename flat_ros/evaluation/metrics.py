"""The registration metrics of the paper's experiments (Sec. 4) and the official 3DMatch protocol.

Per pair, under the ground truth T* = ``T_target_source``:

* RRE = arccos((tr(R^T R*) - 1) / 2) in degrees, RTE = |t - t*| in metres (the KITTI and 3DCSR criteria);
* RMSE = the mean over the source points of |T p - T* p|. This is the "RMSE" of GeoTransformer's 3DMatch
  evaluation, which despite its name averages the distances rather than their squares; we keep its definition so
  that the 0.2 m criterion means what it means there;
* inlier ratio (IR) = the fraction of putative correspondences (p, q) with |T* p - q| < threshold (0.1 m indoor);
* feature-matching recall (FMR) = the fraction of pairs with IR > 5%; registration recall (RR) = the fraction of
  pairs that meet their protocol's success criterion.

Protocols (success criteria): 3DMatch/3DLoMatch RMSE < 0.2 m; KITTI RRE < 5 deg and RTE < 2 m; 3DCSR RRE < 15 deg
and RTE < 6 m (as printed in the paper). A pair's ``category`` selects its protocol (see ``protocol_for_category``).

The official 3DMatch registration recall (``read_log``, ``read_info``, ``official_scene_recall``): per scene, the
ground-truth pairs of ``gt.log`` with j > i + 1 (consecutive fragments are excluded), success when the error
e^T I e / I[0, 0] < 0.2^2 with e = [t, q_xyz] of the residual transform inv(T_gt) T_est and I the pair's 6x6
information matrix from ``gt.info``; recall per scene, then averaged over scenes.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from flat_ros.geometry.preprocess import finite_points
from flat_ros.geometry.transforms import apply_transform, invert_transform, rotation_error_deg, translation_error

#: A pair's correspondences pass the feature-matching test when more than this fraction are inliers.
FMR_THRESHOLD = 0.05
#: The paper's Table 1 correspondence budgets.
SAMPLE_COUNTS = (5000, 2500, 1000, 500, 250)
#: Official 3DMatch threshold on the information-weighted error (metres, squared in the test).
OFFICIAL_ERROR_THRESHOLD = 0.2
#: Edges (degrees) of the bins of the ground-truth rotation angle in the rotation-robustness benchmark.
ROTATION_BINS_DEG = (0.0, 30.0, 60.0, 90.0, 120.0, 180.0)
#: Edges (degrees) of the bins of the ground-truth yaw between two LiDAR scans (turns, loops closed the other way).
YAW_BINS_DEG = (0.0, 30.0, 90.0, 180.0)


@dataclass(frozen=True)
class BenchmarkProtocol:
    """A benchmark's inlier threshold and success criterion; unset bounds are not tested."""

    name: str
    inlier_threshold: float
    max_rmse: float | None = None
    max_rre_deg: float | None = None
    max_rte: float | None = None

    def success(self, rre_deg: float, rte: float, rmse: float) -> bool:
        """True when every bound of the protocol holds (a non-finite error never succeeds)."""
        checks = ((self.max_rmse, rmse), (self.max_rre_deg, rre_deg), (self.max_rte, rte))
        return all(np.isfinite(value) and value < bound for bound, value in checks if bound is not None)


#: 3DMatch/3DLoMatch as the paper; KITTI's 0.6 m inlier threshold is our outdoor acceptance radius (the paper
#: reports no inlier ratio on KITTI); 3DCSR is indoor, so it keeps the indoor 0.1 m threshold.
PROTOCOLS: dict[str, BenchmarkProtocol] = {
    "3dmatch": BenchmarkProtocol("3dmatch", inlier_threshold=0.1, max_rmse=0.2),
    "kitti": BenchmarkProtocol("kitti", inlier_threshold=0.6, max_rre_deg=5.0, max_rte=2.0),
    "3dcsr": BenchmarkProtocol("3dcsr", inlier_threshold=0.1, max_rre_deg=15.0, max_rte=6.0),
}


def protocol_for_category(category: str) -> BenchmarkProtocol:
    """The protocol of a pairs-format ``category``: '3dcsr' in it -> 3DCSR, starting with 'indoor' -> 3DMatch,
    anything else -> KITTI (LiDAR)."""
    lowered = category.lower()
    if "3dcsr" in lowered:
        return PROTOCOLS["3dcsr"]
    if lowered.startswith("indoor"):
        return PROTOCOLS["3dmatch"]
    return PROTOCOLS["kitti"]


def _transform(T: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite 4x4 transform, got shape {arr.shape}")
    return arr


def rre_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative rotation error in degrees."""
    return rotation_error_deg(_transform(T_est, "T_est")[:3, :3], _transform(T_gt, "T_gt")[:3, :3])


def rte(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative translation error in metres."""
    return translation_error(_transform(T_est, "T_est")[:3, 3], _transform(T_gt, "T_gt")[:3, 3])


def registration_rmse(T_est: np.ndarray, T_gt: np.ndarray, source: np.ndarray) -> float:
    """Mean over the source points of |T_est p - T_gt p| (GeoTransformer's 3DMatch "RMSE", see the module doc)."""
    points = finite_points(source, "source")
    if len(points) == 0:
        raise ValueError("registration_rmse needs at least one source point")
    moved_est = apply_transform(_transform(T_est, "T_est"), points)
    moved_gt = apply_transform(_transform(T_gt, "T_gt"), points)
    return float(np.linalg.norm(moved_est - moved_gt, axis=1).mean())


def rotation_angle_deg(T: np.ndarray) -> float:
    """The angle of the rotation of a transform, in degrees (0 to 180)."""
    return rotation_error_deg(_transform(T, "T")[:3, :3], np.eye(3))


def yaw_deg(T: np.ndarray) -> float:
    """The magnitude of the heading change about z of a transform, in degrees (0 to 180; z up, as LiDAR scans)."""
    R = _transform(T, "T")[:3, :3]
    return float(abs(np.degrees(np.arctan2(R[1, 0], R[0, 0]))))


@dataclass(frozen=True)
class BinRecall:
    """The cases whose angle falls in [low, high) (the last bin includes its upper edge) and how many succeeded."""

    low: float
    high: float
    cases: int
    successes: int

    @property
    def recall(self) -> float | None:
        """The share of successes, None for an empty bin."""
        return self.successes / self.cases if self.cases else None


def recall_by_bin(angles_deg: Sequence[float], successes: Sequence[bool], edges: Sequence[float]) -> list[BinRecall]:
    """Recall of the cases in each bin of ``edges`` (increasing degrees); angles outside every bin are an error."""
    angles = np.asarray(angles_deg, dtype=np.float64)
    ok = np.asarray(successes, dtype=bool)
    if angles.shape != ok.shape:
        raise ValueError(f"one success per angle is needed, got {angles.shape} and {ok.shape}")
    edges = np.asarray(edges, dtype=np.float64)
    if len(edges) < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"bin edges must be at least two increasing values, got {edges.tolist()}")
    outside = (angles < edges[0]) | (angles > edges[-1]) | ~np.isfinite(angles)
    if outside.any():
        raise ValueError(f"{int(outside.sum())} angles lie outside the bins {edges[0]:g}-{edges[-1]:g} deg")
    index = np.minimum(np.searchsorted(edges, angles, side="right") - 1, len(edges) - 2)
    return [BinRecall(float(edges[i]), float(edges[i + 1]), int(np.sum(index == i)), int(np.sum(ok[index == i])))
            for i in range(len(edges) - 1)]


def correspondence_residuals(source: np.ndarray, target: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """|T* p - q| for each correspondence (source[i], target[i])."""
    src, tgt = finite_points(source, "correspondence source"), finite_points(target, "correspondence target")
    if src.shape != tgt.shape:
        raise ValueError(f"correspondence source and target must have the same shape, got {src.shape} and "
                         f"{tgt.shape}")
    return np.linalg.norm(apply_transform(_transform(T_gt, "T_gt"), src) - tgt, axis=1)


def inlier_ratio(source: np.ndarray, target: np.ndarray, T_gt: np.ndarray, threshold: float) -> float:
    """Fraction of correspondences with residual < ``threshold`` under the ground truth (0 when there are none)."""
    if not threshold > 0:
        raise ValueError(f"the inlier threshold must be positive, got {threshold}")
    residuals = correspondence_residuals(source, target, T_gt)
    return float(np.mean(residuals < threshold)) if len(residuals) else 0.0


def feature_matching_recall(inlier_ratios: Iterable[float], threshold: float = FMR_THRESHOLD) -> float:
    """Fraction of pairs whose inlier ratio exceeds ``threshold`` (5%)."""
    ratios = np.asarray(list(inlier_ratios), dtype=np.float64)
    if ratios.size == 0:
        raise ValueError("feature_matching_recall needs at least one pair")
    return float(np.mean(ratios > threshold))


def top_k_correspondences(source: np.ndarray, target: np.ndarray, scores: np.ndarray,
                          k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``k`` highest-scoring correspondences (all of them when there are fewer), best first.

    This is how the paper's Table 1 "samples" 5000 ... 250 correspondences from a method's putative set.
    """
    if k < 1:
        raise ValueError(f"the number of sampled correspondences must be at least 1, got {k}")
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 1 or len(scores) != len(source) or len(source) != len(target):
        raise ValueError(f"source, target and scores must have one row per correspondence, got {len(source)}, "
                         f"{len(target)} and shape {scores.shape}")
    order = np.argsort(-scores, kind="stable")[:k]
    return np.asarray(source)[order], np.asarray(target)[order], scores[order]


# ------------------------------------------------------------------------------------------ official 3DMatch
@dataclass(frozen=True)
class LogEntry:
    """One block of a 3DMatch/Redwood ``.log`` or ``.info`` file: fragments i, j of n, and its matrix.

    In ``gt.log`` the 4x4 moves fragment j onto fragment i (T_i_j: j is the source, i the target); in ``gt.info``
    the 6x6 is the information matrix of that pair.
    """

    i: int
    j: int
    n: int
    matrix: np.ndarray


def _read_blocks(path: str | Path, size: int) -> list[LogEntry]:
    """Blocks of a header line "i j n" followed by ``size`` rows of ``size`` numbers."""
    path = Path(path)
    lines = [line.split() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    if len(lines) % (size + 1):
        raise ValueError(f"{path}: {len(lines)} non-empty lines is not a whole number of blocks of "
                         f"1 header + {size} matrix rows")
    entries = []
    for start in range(0, len(lines), size + 1):
        header, rows = lines[start], lines[start + 1:start + 1 + size]
        try:
            i, j, n = (int(value) for value in header)
            matrix = np.array([[float(value) for value in row] for row in rows], dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path}: block at line {start + 1} is not 'i j n' followed by numbers") from None
        if matrix.shape != (size, size) or not np.isfinite(matrix).all():
            raise ValueError(f"{path}: block at line {start + 1} must hold a finite {size}x{size} matrix")
        entries.append(LogEntry(i, j, n, matrix))
    return entries


def read_log(path: str | Path) -> list[LogEntry]:
    """Parse a ``gt.log`` (or a method's ``est.log``): blocks of "i j n" and a 4x4 transform."""
    return _read_blocks(path, 4)


def read_info(path: str | Path) -> list[LogEntry]:
    """Parse a ``gt.info``: blocks of "i j n" and a 6x6 information matrix."""
    return _read_blocks(path, 6)


def official_transformation_error(T_est: np.ndarray, T_gt: np.ndarray, information: np.ndarray) -> float:
    """e^T I e / I[0, 0] with e = [t, q_xyz] of inv(T_gt) T_est (q with w >= 0): an approximate squared RMSE."""
    info = np.asarray(information, dtype=np.float64)
    if info.shape != (6, 6) or not info[0, 0] > 0:
        raise ValueError("the information matrix must be 6x6 with a positive first entry")
    residual = invert_transform(_transform(T_gt, "T_gt")) @ _transform(T_est, "T_est")
    quaternion = Rotation.from_matrix(residual[:3, :3]).as_quat()        # x, y, z, w
    if quaternion[3] < 0:
        quaternion = -quaternion
    error = np.concatenate([residual[:3, 3], quaternion[:3]])
    return float(error @ info @ error / info[0, 0])


@dataclass(frozen=True)
class SceneRecall:
    """The official recall of one scene: successful / evaluated ground-truth pairs (j > i + 1)."""

    scene: str
    evaluated: int
    successful: int

    @property
    def recall(self) -> float:
        return self.successful / self.evaluated if self.evaluated else 0.0


def official_scene_recall(scene: str, gt_log: Sequence[LogEntry], gt_info: Sequence[LogEntry],
                          estimates: Mapping[tuple[int, int], np.ndarray]) -> SceneRecall:
    """Official recall of a scene; ``estimates`` maps (i, j) to the estimated T_i_j. A missing estimate fails."""
    information = {(entry.i, entry.j): entry.matrix for entry in gt_info}
    evaluated = successful = 0
    for entry in gt_log:
        if entry.j <= entry.i + 1:
            continue
        if (entry.i, entry.j) not in information:
            raise ValueError(f"scene {scene}: gt.info has no information matrix for pair ({entry.i}, {entry.j})")
        evaluated += 1
        estimate = estimates.get((entry.i, entry.j))
        if estimate is None:
            continue
        error = official_transformation_error(estimate, entry.matrix, information[(entry.i, entry.j)])
        successful += int(error < OFFICIAL_ERROR_THRESHOLD ** 2)
    return SceneRecall(scene, evaluated, successful)


def official_registration_recall(scenes: Sequence[SceneRecall]) -> float:
    """The mean of the per-scene recalls over scenes that have evaluated pairs."""
    recalls = [scene.recall for scene in scenes if scene.evaluated]
    if not recalls:
        raise ValueError("no scene has a ground-truth pair with j > i + 1 to evaluate")
    return float(np.mean(recalls))
