"""The result type every registrar returns, so the node, the CLI and the evaluation tools read one structure."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

#: Covariance floor and cap (per diagonal entry, m^2 / rad^2) so that a published covariance is never 0 or inf.
COVARIANCE_FLOOR = 1e-6
COVARIANCE_CAP = 1e3


@dataclass
class Correspondences:
    """Matched point pairs: source[i] (source frame) corresponds to target[i] (target frame) with scores[i]."""

    source: np.ndarray
    target: np.ndarray
    scores: np.ndarray

    @classmethod
    def empty(cls) -> "Correspondences":
        """No correspondences (a failed or degenerate registration)."""
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0,)))

    def __len__(self) -> int:
        return int(self.source.shape[0])

    def residuals(self, T: np.ndarray) -> np.ndarray:
        """(n,) distances between each source point moved by T (T_target_source) and its target point."""
        return np.linalg.norm(self.source @ T[:3, :3].T + T[:3, 3] - self.target, axis=1)

    def consensus(self, T: np.ndarray, distance: float) -> tuple[np.ndarray, float]:
        """The matches T maps within ``distance`` (a mask) and their RMS residual (inf when there are none)."""
        return consensus_of(self.residuals(T), distance)


def consensus_of(residual: np.ndarray, distance: float) -> tuple[np.ndarray, float]:
    """The residuals below ``distance`` (a mask) and their RMS (inf when there are none), for callers that need
    the residuals themselves too."""
    inliers = residual < distance
    rmse = float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else float("inf")
    return inliers, rmse


@dataclass
class RefinementInfo:
    """What an ICP refinement did to the learned estimate.

    ``T_after`` is the transform the stage hands on: ICP's, or ``T_before`` (orthonormalised) when verification
    found that ICP's transform fits the clouds less closely or leaves the learned matches (``kept_initial``, and
    ``rejection`` says why; empty when ICP's transform is kept). ``fitness``, ``rmse``, the changes and the
    covariance describe ``T_after``; ``close_fit_before`` / ``close_fit_after`` are the fractions of source points
    within one voxel of a target point under the start and under ICP's own result, ``support_before`` /
    ``support_after`` the learned matches within the support radius under each (None without matches).
    """

    method: str
    T_before: np.ndarray
    T_after: np.ndarray
    fitness: float
    rmse: float
    covariance: np.ndarray
    translation_change: float
    rotation_change_deg: float
    close_fit_before: float
    close_fit_after: float
    rejection: str = ""
    support_before: int | None = None
    support_after: int | None = None

    @property
    def kept_initial(self) -> bool:
        """True when verification handed the start on instead of ICP's transform."""
        return bool(self.rejection)


@dataclass
class RegistrationResult:
    """Outcome of registering a source cloud onto a target cloud.

    ``T_target_source`` maps source points into the target frame (q = R p + t). ``success`` is False when the
    registrar could not produce a trustworthy estimate; ``reason`` then says why and the transform is identity
    (never NaN). ``inlier_mask`` flags the correspondences consistent with the final transform.
    ``source_heading_deg`` is the turn about z the network saw the source at: 0 unless FLAT's heading search
    replaced the estimate (:mod:`flat_ros.registration.heading_search`), and ``input_scale`` the scale both clouds
    were shown to the network at (1 unless the search kept a scaled view); the transform is always of the clouds
    as given. ``time_budget_s`` is the latency budget the registrar ran under (None: none) and ``heading_search``,
    when the search ran, how far it got (``views_run`` of ``views_total`` network views, candidates scored and
    pruned, ``stopped_by_budget``, ``stopped_when_trusted``, and ``chosen``: ``first``, ``network`` or the classical
    registration whose answer was kept; None when it did not run). ``p_correct`` is the calibrated probability that the
    answer meets the preset's success criterion (:mod:`flat_ros.registration.calibration`; 0 for a failure, None
    when the registrar has no calibration), ``evidence`` the features it was computed from, and ``accepted`` the
    verdict of the default gate: success and ``p_correct >= min_p_correct`` (success alone without a calibration;
    never when ``trained`` is False: a network without trained weights produced the answer).
    """

    T_target_source: np.ndarray
    correspondences: Correspondences
    inlier_mask: np.ndarray
    inlier_rmse: float
    timings: dict[str, float]
    device: str
    method: str
    success: bool = True
    reason: str = ""
    confidence: float = 0.0
    T_learned: np.ndarray | None = None
    refinement: RefinementInfo | None = None
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * COVARIANCE_CAP)
    num_source_points: int = 0
    num_target_points: int = 0
    warnings: list[str] = field(default_factory=list)
    source_heading_deg: float = 0.0
    input_scale: float = 1.0
    time_budget_s: float | None = None
    heading_search: dict[str, int | bool | str] | None = None
    p_correct: float | None = None
    accepted: bool = False
    min_p_correct: float | None = None
    evidence: dict[str, float] | None = None
    trained: bool = True

    @property
    def inliers(self) -> int:
        """Number of inlier correspondences."""
        return int(np.count_nonzero(self.inlier_mask))

    @property
    def inlier_ratio(self) -> float:
        """Fraction of correspondences that are inliers (0 when there are none)."""
        n = len(self.correspondences)
        return self.inliers / n if n else 0.0

    @property
    def seconds(self) -> float:
        """Total registration time (sum of the stage timings)."""
        return float(sum(self.timings.values()))

    @property
    def status(self) -> str:
        """'ok' or 'failed'."""
        return "ok" if self.success else "failed"

    @classmethod
    def failed(cls, reason: str, method: str, device: str = "cpu", timings: dict[str, float] | None = None,
               num_source_points: int = 0, num_target_points: int = 0) -> "RegistrationResult":
        """A result that carries no estimate: identity transform, no correspondences, maximal covariance."""
        return cls(T_target_source=np.eye(4), correspondences=Correspondences.empty(),
                   inlier_mask=np.zeros((0,), dtype=bool), inlier_rmse=float("inf"), timings=dict(timings or {}),
                   device=device, method=method, success=False, reason=reason, confidence=0.0, p_correct=0.0,
                   num_source_points=num_source_points, num_target_points=num_target_points)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable summary (no per-correspondence arrays)."""
        out: dict[str, Any] = {
            "status": self.status,
            "success": self.success,
            "reason": self.reason,
            "method": self.method,
            "device": self.device,
            "T_target_source": np.asarray(self.T_target_source, dtype=float).tolist(),
            "num_correspondences": len(self.correspondences),
            "inliers": self.inliers,
            "inlier_ratio": self.inlier_ratio,
            "inlier_rmse": self.inlier_rmse if np.isfinite(self.inlier_rmse) else None,
            "confidence": self.confidence,
            "seconds": self.seconds,
            "timings": dict(self.timings),
            "covariance": np.asarray(self.covariance, dtype=float).tolist(),
            "num_source_points": self.num_source_points,
            "num_target_points": self.num_target_points,
            "warnings": list(self.warnings),
            "source_heading_deg": self.source_heading_deg,
            "input_scale": self.input_scale,
            "p_correct": self.p_correct,
            "accepted": self.accepted,
            "min_p_correct": self.min_p_correct,
            "evidence": None if self.evidence is None else dict(self.evidence),
            "time_budget_s": self.time_budget_s,
            "heading_search": None if self.heading_search is None else dict(self.heading_search),
            "trained": self.trained,
        }
        if self.T_learned is not None:
            out["T_learned"] = np.asarray(self.T_learned, dtype=float).tolist()
        if self.refinement is not None:
            r = self.refinement
            out["refinement"] = {"method": r.method, "fitness": r.fitness, "rmse": r.rmse,
                                 "translation_change": r.translation_change,
                                 "rotation_change_deg": r.rotation_change_deg, "close_fit_before": r.close_fit_before,
                                 "close_fit_after": r.close_fit_after, "kept_initial": r.kept_initial,
                                 "rejection": r.rejection, "support_before": r.support_before,
                                 "support_after": r.support_after}
        return out


class Registrar(Protocol):
    """Anything that registers a source cloud onto a target cloud."""

    name: str
    device: str

    def register(self, source: np.ndarray, target: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """Estimate T_target_source for two (N, 3) clouds in metres, each in its own frame."""
        ...
