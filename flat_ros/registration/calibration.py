"""A calibrated probability that a registration is right: the evidence a result holds, a small logistic model of
it, and the model file stored next to the weights it was fitted for.

Why: ``confidence`` is a raw score (0.003-0.33 on real and simulated pairs) on which no threshold can be set without
labelled data. ``p_correct`` is the probability that the answer meets the preset's success criterion (indoor: RMSE
< 0.2 m; LiDAR: RRE < 5 deg and RTE < 2 m), estimated from cheap evidence:

* ``log_inliers`` and ``inlier_ratio``: the RANSAC consensus of the learned matches;
* ``fit``: the share of the (preprocessed) source points within ``fit_radius`` of the target under the final
  transform;
* ``margin``: ``fit`` minus the fit of the runner-up, the best of the answers that differ from the chosen one
  (the next RANSAC hypothesis of its matches and the heading search's other candidates). A slide along a street or
  a flipped candidate fits almost as well as the truth: a small margin is the signature of ambiguity;
* ``icp_translation`` / ``icp_rotation``: how far the refinement moved the learned estimate (in voxels, degrees);
* ``overlap_gap``: how far the overlap head's predicted share of overlapping source superpoints is from ``fit``;
* ``log_covariance``: log10 of the largest eigenvalue of the pose covariance (a degenerate fit is large);
* ``slide_margin``: ``fit`` minus the best fit of the answer moved just beyond the success tolerance (LiDAR: 2 m
  along x or y, 5 deg about z; indoor: 0.2 m along x, y or z). When a wrong answer that close fits as well, the
  clouds cannot tell the answer from a wrong one: a street or a corridor seen by scans that slide along it.

The model is logistic regression on the standardised features, fitted with an L2 penalty; the coefficients of the
main evidence (``MONOTONE``) are held non-negative, so ``p_correct`` never falls when the fit, the margin or the
consensus grows. It is fitted by ``flat-ros calibrate`` (:mod:`flat_ros.registration.calibration_fit`) and stored as
JSON next to the weights (``<weights>.calibration.json``) with the SHA-256 of the weights file it was fitted for,
the fitting data's description and counts, and ``min_p_correct``: the gate chosen on the fitting data so that
accepted wrong answers are below 1 in 200 there.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from flat_ros.evaluation.metrics import PROTOCOLS
from flat_ros.geometry.transforms import axis_angle_to_matrix, rotation_error_deg

FEATURES = ("log_inliers", "inlier_ratio", "fit", "margin", "icp_translation", "icp_rotation", "overlap_gap",
            "log_covariance", "slide_margin")
#: Features whose coefficient is held >= 0: more of this evidence never lowers p_correct.
MONOTONE = ("log_inliers", "inlier_ratio", "fit", "margin", "slide_margin")
#: Two answers are the same (not a runner-up) when they differ by less than this rotation and this many voxels.
DISTINCT_ROTATION_DEG = 5.0
DISTINCT_TRANSLATION_VOXELS = 4.0
FORMAT_FAMILY = "flat_ros.calibration/"
FORMAT = FORMAT_FAMILY + "2"
SUFFIX = ".calibration.json"


class CalibrationError(ValueError):
    """A calibration file that is missing, unreadable or does not describe a model of FEATURES."""


class OutdatedCalibrationError(CalibrationError):
    """A calibration file of an earlier format (other features): usable by nothing, to be refitted."""


@dataclass(frozen=True)
class Evidence:
    """The features of one result (see the module notes); ``as_vector`` orders them as FEATURES."""

    log_inliers: float
    inlier_ratio: float
    fit: float
    margin: float
    icp_translation: float
    icp_rotation: float
    overlap_gap: float
    log_covariance: float
    slide_margin: float

    def as_vector(self) -> np.ndarray:
        """The features in FEATURES order."""
        return np.array([getattr(self, name) for name in FEATURES], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        """Plain values, for the result's JSON."""
        return {name: float(value) for name, value in asdict(self).items()}


def gather_evidence(inliers: int, inlier_ratio: float, fit: float, runner_up_fit: float, icp_translation: float,
                    icp_rotation_deg: float, predicted_overlap: float, covariance: np.ndarray,
                    voxel_size: float, slid_fit: float) -> Evidence:
    """Evidence from the raw figures of a result (``runner_up_fit`` 0 when there is no distinct runner-up;
    ``slid_fit``: the best fit of the answer moved by the success tolerance, :func:`tolerance_moves`)."""
    eigen = np.linalg.eigvalsh(0.5 * (np.asarray(covariance, dtype=float) + np.asarray(covariance, dtype=float).T))
    largest = float(np.max(eigen)) if np.isfinite(eigen).all() else 1e3
    return Evidence(log_inliers=math.log1p(max(inliers, 0)), inlier_ratio=float(inlier_ratio), fit=float(fit),
                    margin=float(fit - runner_up_fit), icp_translation=float(icp_translation / voxel_size),
                    icp_rotation=float(icp_rotation_deg), overlap_gap=abs(float(predicted_overlap) - float(fit)),
                    log_covariance=math.log10(max(largest, 1e-12)), slide_margin=float(fit - slid_fit))


def success_protocol(cfg: dict[str, Any]) -> str:
    """The success criterion p_correct estimates for a preset: its ``protocol`` key (``kitti``: RRE < 5 deg and
    RTE < 2 m; ``3dmatch``: RMSE < 0.2 m), or for a preset without one ``kitti`` when its name says outdoor."""
    protocol = cfg.get("protocol") or ("kitti" if "outdoor" in str(cfg.get("preset", "")) else "3dmatch")
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, got {protocol!r}")
    return str(protocol)


def tolerance_moves(protocol: str) -> list[np.ndarray]:
    """Rigid moves (4x4, applied on the target side) that carry an answer just beyond the protocol's success
    tolerance: along each horizontal axis by the largest translation error (and about z by the largest rotation
    error) for LiDAR; along each axis by the largest RMSE indoors (where the sensor has no up axis)."""
    criterion = PROTOCOLS[protocol]
    moves = []
    shift = criterion.max_rte if criterion.max_rte is not None else criterion.max_rmse
    axes = (0, 1) if criterion.max_rre_deg is not None else (0, 1, 2)
    for axis in axes:
        for sign in (-1.0, 1.0):
            move = np.eye(4)
            move[axis, 3] = sign * float(shift)
            moves.append(move)
    if criterion.max_rre_deg is not None:
        for sign in (-1.0, 1.0):
            move = np.eye(4)
            move[:3, :3] = axis_angle_to_matrix(np.array([0.0, 0.0, math.radians(sign * criterion.max_rre_deg)]))
            moves.append(move)
    return moves


def distinct(T_a: np.ndarray, T_b: np.ndarray, voxel_size: float) -> bool:
    """Whether two transforms are different answers rather than the same one refined differently."""
    rotation = rotation_error_deg(T_a[:3, :3], T_b[:3, :3])
    translation = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    return rotation > DISTINCT_ROTATION_DEG or translation > DISTINCT_TRANSLATION_VOXELS * voxel_size


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * z))


@dataclass
class CalibrationModel:
    """A fitted logistic model of FEATURES, the gate chosen with it, and what it was fitted on."""

    preset: str
    protocol: str
    fit_radius: float
    voxel_size: float
    mean: list[float]
    scale: list[float]
    coef: list[float]
    intercept: float
    min_p_correct: float
    weights_sha256: str
    data: dict[str, Any] = field(default_factory=dict)
    features: tuple[str, ...] = FEATURES
    #: Whether the fits of the evidence counted steep-surface points only (``heading_search.steep_surfaces``).
    steep_surfaces: bool = False

    def __post_init__(self) -> None:
        if tuple(self.features) != FEATURES:
            raise CalibrationError(f"calibration features {list(self.features)} are not {list(FEATURES)}")
        arrays = (self.mean, self.scale, self.coef)
        if any(len(a) != len(FEATURES) for a in arrays) or not np.isfinite(np.concatenate(arrays)).all():
            raise CalibrationError(f"calibration mean, scale and coef must be {len(FEATURES)} finite numbers each")
        if min(self.scale) <= 0 or not math.isfinite(self.intercept):
            raise CalibrationError("calibration scales must be > 0 and the intercept finite")
        if not 0.0 <= self.min_p_correct <= 1.0:
            raise CalibrationError(f"calibration min_p_correct must lie in [0, 1], got {self.min_p_correct}")
        if not (self.fit_radius > 0 and self.voxel_size > 0):
            raise CalibrationError("calibration fit_radius and voxel_size must be > 0")
        if not isinstance(self.steep_surfaces, bool):
            raise CalibrationError(f"calibration steep_surfaces must be true or false, got {self.steep_surfaces!r}")

    def probabilities(self, X: np.ndarray) -> np.ndarray:
        """p_correct of each row of an (n, len(FEATURES)) feature matrix."""
        z = (np.asarray(X, dtype=np.float64) - np.asarray(self.mean)) / np.asarray(self.scale)
        return _sigmoid(z @ np.asarray(self.coef) + self.intercept)

    def p_correct(self, evidence: Evidence) -> float:
        """The probability that the result with this evidence meets the preset's success criterion."""
        return float(self.probabilities(evidence.as_vector()[None, :])[0])

    def to_dict(self) -> dict[str, Any]:
        """The JSON document of the model."""
        out = asdict(self)
        out["features"] = list(self.features)
        return {"format": FORMAT, **out}

    def save(self, path: str | Path) -> Path:
        """Write the model as JSON (indented: it is read by people too)."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "CalibrationModel":
        """Read a model file; CalibrationError naming the file and the problem when it is not one."""
        path = Path(path)
        try:
            document = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise CalibrationError(f"calibration file {path} cannot be read: {error}") from None
        version = str(document.get("format", "")) if isinstance(document, dict) else ""
        if version.startswith(FORMAT_FAMILY) and version != FORMAT:
            raise OutdatedCalibrationError(f"calibration file {path} is a {document['format']} document, not "
                                           f"{FORMAT}")
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            raise CalibrationError(f"calibration file {path} is not a {FORMAT} document")
        document.pop("format")
        try:
            document["features"] = tuple(document.get("features", ()))
            return cls(**document)
        except (TypeError, ValueError) as error:
            raise CalibrationError(f"calibration file {path}: {error}") from None


def calibration_path(weights: str | Path) -> Path:
    """Where the calibration of a weights file lives: next to it, ``<stem>.calibration.json``."""
    weights = Path(weights)
    return weights.with_name(weights.stem + SUFFIX)


def checked_min_p_correct(value: Any) -> float | None:
    """A ``min_p_correct`` setting: a probability in [0, 1], or None for the calibration file's choice."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"min_p_correct must be a probability in [0, 1] or null (the calibration's), got {value!r}")
    return float(value)


def load_for_weights(weights: str | Path | None) -> tuple[CalibrationModel | None, str]:
    """The calibration stored next to ``weights`` and a warning for the result: none without weights, without a
    file or with a file of an earlier format (p_correct is then unavailable), or one saying the file was fitted for
    other weights (it is used, but its probabilities may be off). A file that exists but is not a model raises
    CalibrationError."""
    if weights is None:
        return None, ""
    path = calibration_path(weights)
    if not path.is_file():
        return None, (f"no calibration {path.name} next to the weights: p_correct is not available and the "
                      "min_p_correct gate is off (fit one with flat-ros calibrate)")
    try:
        model = CalibrationModel.load(path)
    except OutdatedCalibrationError as error:
        return None, (f"{error}: p_correct is not available and the min_p_correct gate is off until it is refitted "
                      "(flat-ros calibrate)")
    digest = file_sha256(weights)
    if model.weights_sha256 != digest:
        return model, (f"calibration {path.name} was fitted for other weights (sha256 {model.weights_sha256[:12]}, "
                       f"these are {digest[:12]}): p_correct may be off; refit with flat-ros calibrate")
    return model, ""


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex), read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Logistic regression of labels ``y`` (0/1) on ``X`` (n, len(FEATURES)): (mean, scale, coef, intercept).

    The features are standardised, the coefficients penalised by ``l2`` / 2 |w|^2 (the intercept is not) and the
    MONOTONE coefficients held >= 0 (L-BFGS-B with bounds). Raises ValueError when both labels are not present.
    """
    from scipy.optimize import minimize

    X, y = np.asarray(X, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != len(FEATURES) or len(y) != len(X):
        raise ValueError(f"fit_logistic: X must be (n, {len(FEATURES)}) and y (n,), got {X.shape} and {y.shape}")
    if not (0 < y.sum() < len(y)):
        raise ValueError(f"fit_logistic: needs right and wrong answers, got {int(y.sum())} right of {len(y)}")
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    Z = (X - mean) / scale

    def loss(params: np.ndarray) -> tuple[float, np.ndarray]:
        w, b = params[:-1], params[-1]
        z = Z @ w + b
        nll = float(np.sum(np.logaddexp(0.0, z) - y * z)) + 0.5 * l2 * float(w @ w)
        residual = _sigmoid(z) - y
        return nll, np.concatenate([Z.T @ residual + l2 * w, [residual.sum()]])

    bounds = [(0.0, None) if name in MONOTONE else (None, None) for name in FEATURES] + [(None, None)]
    solution = minimize(loss, np.zeros(len(FEATURES) + 1), jac=True, method="L-BFGS-B", bounds=bounds)
    return mean, scale, solution.x[:-1], float(solution.x[-1])


def choose_min_p_correct(p: Sequence[float], right: Sequence[bool], max_wrong_share: float = 1.0 / 200) -> float:
    """The lowest gate at which accepted wrong answers are at most ``max_wrong_share`` of the answers (and of the
    accepted ones): the threshold is just above the p_correct of a wrong answer, so those at or below it are
    rejected. 1.0 when no gate below 1 keeps the wrong answers that rare."""
    p, right = np.asarray(p, dtype=np.float64), np.asarray(right, dtype=bool)
    for gate in np.unique(np.concatenate([[0.0], p[~right]])):
        accepted = p > gate if gate > 0 else p >= 0.0
        wrong = int(np.sum(accepted & ~right))
        if wrong <= max_wrong_share * max(len(p), 1) and wrong <= max_wrong_share * max(int(accepted.sum()), 1):
            return float(np.nextafter(gate, 1.0)) if gate > 0 else 0.0
    return 1.0


def reliability_bins(p: Sequence[float], right: Sequence[bool], bins: int = 10) -> list[dict[str, float]]:
    """Per equal-width p_correct bin: its range, count, mean p_correct and share right (empty bins left out)."""
    p, right = np.asarray(p, dtype=np.float64), np.asarray(right, dtype=np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    index = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    out = []
    for k in range(bins):
        members = index == k
        if members.any():
            out.append({"low": float(edges[k]), "high": float(edges[k + 1]), "count": int(members.sum()),
                        "mean_p_correct": float(p[members].mean()), "share_right": float(right[members].mean())})
    return out


def expected_calibration_error(p: Sequence[float], right: Sequence[bool], bins: int = 10) -> float:
    """ECE: the count-weighted mean |share right - mean p_correct| over equal-width bins (nan without answers)."""
    table = reliability_bins(p, right, bins)
    total = sum(row["count"] for row in table)
    if not total:
        return float("nan")
    return float(sum(row["count"] * abs(row["share_right"] - row["mean_p_correct"]) for row in table) / total)


def calibration_summary(p: Sequence[float], right: Sequence[bool], accepted: Sequence[bool]) -> dict[str, Any]:
    """How a set of answers scored: their count, ECE, the accepted wrong and right ones and all right ones."""
    right_a, accepted_a = np.asarray(right, dtype=bool), np.asarray(accepted, dtype=bool)
    return {"answers": int(len(right_a)), "ece": expected_calibration_error(p, right_a),
            "accepted_wrong": int(np.sum(accepted_a & ~right_a)), "accepted_right": int(np.sum(accepted_a & right_a)),
            "right": int(right_a.sum())}


def save_reliability_diagram(p: Sequence[float], right: Sequence[bool], path: str | Path, title: str,
                             bins: int = 10) -> Path:
    """A reliability diagram PNG: share right against mean p_correct per bin (marker area ~ count), the diagonal,
    and the ECE in the title."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    table = reliability_bins(p, right, bins)
    figure = Figure(figsize=(4.5, 4.5))
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(1, 1, 1)
    axes.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1)
    if table:
        counts = np.array([row["count"] for row in table], dtype=float)
        axes.plot([row["mean_p_correct"] for row in table], [row["share_right"] for row in table], color="C0")
        axes.scatter([row["mean_p_correct"] for row in table], [row["share_right"] for row in table],
                     s=20 + 180 * counts / counts.max(), color="C0", zorder=3)
    axes.set_xlim(0, 1)
    axes.set_ylim(0, 1)
    axes.set_xlabel("mean p_correct")
    axes.set_ylabel("share right")
    axes.set_title(f"{title}\nECE {expected_calibration_error(p, right, bins):.3f}, {len(np.asarray(p))} answers",
                   fontsize=9)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, dpi=110)
    return path
