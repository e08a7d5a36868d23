"""Decide whether a registration result can be trusted, against thresholds the user tunes per data set.

A wrong transform accepted into a map (a false loop closure) does far more damage than a rejected right one, and
fitness or RMSE values that are good on one sensor are poor on another, so every check here is a threshold the node
exposes as a live parameter. The verdict always carries the reason, so that rejections can be explained and counted.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from flat_ros.registration.result import COVARIANCE_CAP, COVARIANCE_FLOOR, RegistrationResult
from flat_ros.registration.validation import degeneracy

#: Names of the checks, in the order they are evaluated (also the keys of the rejection counters).
CHECKS = ("registration_failed", "untrained", "min_p_correct", "min_inliers", "min_inlier_ratio", "max_rmse",
          "min_confidence", "min_fitness", "max_icp_translation", "max_icp_rotation", "degenerate")


@dataclass(frozen=True)
class QualityThresholds:
    """Acceptance thresholds; a zero (or, for the maxima, an infinite) value switches a check off.

    ``min_fitness``, ``max_icp_translation`` and ``max_icp_rotation_deg`` only apply when the result was refined.
    ``reject_degenerate`` refuses results whose inlier correspondences are collinear or coincide, which leave a
    rotation unobserved whatever the inlier count says. ``min_p_correct`` is the default gate on the calibrated
    probability that the answer is right (:mod:`flat_ros.registration.calibration`): None takes the gate the
    result carries (its registrar's preset and calibration), 0 switches it off; a result without a p_correct (no
    calibration for its weights) is not held by it.
    """

    min_inliers: int = 10
    min_inlier_ratio: float = 0.0
    max_rmse: float = float("inf")
    min_confidence: float = 0.0
    min_fitness: float = 0.0
    max_icp_translation: float = float("inf")
    max_icp_rotation_deg: float = float("inf")
    reject_degenerate: bool = True
    min_p_correct: float | None = None

    def __post_init__(self) -> None:
        if self.min_p_correct is not None and not 0.0 <= self.min_p_correct <= 1.0:
            raise ValueError(f"min_p_correct must lie in [0, 1] (None: the result's default gate), got "
                             f"{self.min_p_correct}")
        if self.min_inliers < 0:
            raise ValueError(f"min_inliers must be >= 0, got {self.min_inliers}")
        for name in ("min_inlier_ratio", "min_confidence", "min_fitness"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value}")
        for name in ("max_rmse", "max_icp_translation", "max_icp_rotation_deg"):
            value = getattr(self, name)
            if np.isnan(value) or value <= 0:
                raise ValueError(f"{name} must be positive (inf disables it), got {value}")


@dataclass(frozen=True)
class QualityReport:
    """The verdict on one result and the figures it was based on (NaN-free: missing figures are reported as -1)."""

    accepted: bool
    reason: str
    failed_checks: tuple[str, ...]
    inliers: int
    inlier_ratio: float
    rmse: float
    confidence: float
    fitness: float
    icp_translation: float
    icp_rotation_deg: float
    degeneracy: str
    p_correct: float = -1.0           # calibrated probability that the answer is right (-1: no calibration)
    min_p_correct: float = 0.0        # the gate it was held to (0: none)
    source_heading_deg: float = 0.0   # the heading search's turn of the source (0: the estimate at its own heading)
    input_scale: float = 1.0          # the heading search's scale of both clouds (1: as given)
    answer_from: str = "first"        # the answer kept: first, a network view, a bird's-eye, room-axis or classical one

    def as_dict(self) -> dict[str, object]:
        """Plain values, for diagnostics and JSON."""
        out = asdict(self)
        out["failed_checks"] = list(self.failed_checks)
        return out


def inlier_degeneracy(result: RegistrationResult) -> str:
    """'point' or 'line' when the inlier target points cannot fix a rotation, 'few' below 3 inliers, else ''."""
    targets = result.correspondences.target[np.asarray(result.inlier_mask, dtype=bool)]
    if len(targets) < 3:
        return "few"
    kind = degeneracy(np.asarray(targets, dtype=float))
    return kind if kind in ("point", "line") else ""


def assess(result: RegistrationResult, thresholds: QualityThresholds) -> QualityReport:
    """Check ``result`` against every threshold and say which checks failed (all of them, not just the first)."""
    refinement = result.refinement
    rmse = float(result.inlier_rmse) if np.isfinite(result.inlier_rmse) else -1.0
    fitness = float(refinement.fitness) if refinement is not None else -1.0
    icp_t = float(refinement.translation_change) if refinement is not None else 0.0
    icp_r = float(refinement.rotation_change_deg) if refinement is not None else 0.0
    degenerate = inlier_degeneracy(result) if result.success else ""
    gate = thresholds.min_p_correct if thresholds.min_p_correct is not None else (result.min_p_correct or 0.0)
    failures: list[tuple[str, str]] = []
    if not result.success:
        failures.append(("registration_failed", result.reason or "registration failed"))
    else:
        t = thresholds
        if not result.trained:
            failures.append(("untrained", "the network has no trained weights: its answers are never accepted"))
        if result.p_correct is not None and gate > 0 and result.p_correct < gate:
            failures.append(("min_p_correct", f"p_correct {result.p_correct:.3f} < {gate:.3f}"))
        if result.inliers < t.min_inliers:
            failures.append(("min_inliers", f"{result.inliers} inliers < {t.min_inliers}"))
        if result.inlier_ratio < t.min_inlier_ratio:
            failures.append(("min_inlier_ratio", f"inlier ratio {result.inlier_ratio:.3f} < {t.min_inlier_ratio}"))
        if rmse < 0 or rmse > t.max_rmse:
            failures.append(("max_rmse", f"inlier rmse {rmse:.4f} m > {t.max_rmse}" if rmse >= 0
                             else "no inlier rmse"))
        if result.confidence < t.min_confidence:
            failures.append(("min_confidence", f"confidence {result.confidence:.3f} < {t.min_confidence}"))
        if refinement is not None:
            if fitness < t.min_fitness:
                failures.append(("min_fitness", f"ICP fitness {fitness:.3f} < {t.min_fitness}"))
            if icp_t > t.max_icp_translation:
                failures.append(("max_icp_translation",
                                 f"ICP moved the estimate {icp_t:.3f} m > {t.max_icp_translation}"))
            if icp_r > t.max_icp_rotation_deg:
                failures.append(("max_icp_rotation",
                                 f"ICP turned the estimate {icp_r:.2f} deg > {t.max_icp_rotation_deg}"))
        if t.reject_degenerate and degenerate:
            failures.append(("degenerate", f"inlier correspondences are degenerate ({degenerate})"))
    return QualityReport(accepted=not failures, reason="; ".join(msg for _, msg in failures) or "accepted",
                         failed_checks=tuple(name for name, _ in failures), inliers=result.inliers,
                         inlier_ratio=float(result.inlier_ratio), rmse=rmse, confidence=float(result.confidence),
                         fitness=fitness, icp_translation=icp_t, icp_rotation_deg=icp_r, degeneracy=degenerate,
                         p_correct=-1.0 if result.p_correct is None else float(result.p_correct),
                         min_p_correct=float(gate),
                         source_heading_deg=float(result.source_heading_deg),
                         input_scale=float(result.input_scale),
                         answer_from=str((result.heading_search or {}).get("chosen", "first")))


@dataclass
class VerdictTally:
    """Accepted and rejected counts, the current streaks, and how often each check rejected a result."""

    accepted: int = 0
    rejected: int = 0
    accept_streak: int = 0
    reject_streak: int = 0
    rejected_by: Counter[str] = field(default_factory=Counter)

    def record(self, report: QualityReport) -> None:
        """Count one verdict."""
        if report.accepted:
            self.accepted += 1
            self.accept_streak += 1
            self.reject_streak = 0
        else:
            self.rejected += 1
            self.reject_streak += 1
            self.accept_streak = 0
            self.rejected_by.update(report.failed_checks)

    def as_dict(self) -> dict[str, int]:
        """Flat counters (``rejected_by_<check>`` per check that fired)."""
        return {"accepted_total": self.accepted, "rejected_total": self.rejected,
                "accept_streak": self.accept_streak, "reject_streak": self.reject_streak,
                **{f"rejected_by_{k}": v for k, v in sorted(self.rejected_by.items())}}


def publishable_covariance(covariance: np.ndarray | None, accepted: bool) -> np.ndarray:
    """A 6x6 covariance fit to publish: symmetric, finite, diagonal within [floor, cap]; the cap when rejected.

    Consumers weight poses by this matrix, so a rejected or unusable estimate gets the largest finite value rather
    than 0 or 1e308 (both of which break pose-graph optimisers).
    """
    cap = np.eye(6) * COVARIANCE_CAP
    if covariance is None or not accepted:
        return cap
    cov = np.asarray(covariance, dtype=float)
    if cov.shape != (6, 6) or not np.isfinite(cov).all():
        return cap
    cov = 0.5 * (cov + cov.T)
    diag = np.clip(np.diag(cov), COVARIANCE_FLOOR, COVARIANCE_CAP)
    # Scale the off-diagonal terms with the clipped diagonal so the matrix stays positive semi-definite.
    old = np.sqrt(np.maximum(np.diag(cov), COVARIANCE_FLOOR))
    corr = cov / np.outer(old, old)
    np.fill_diagonal(corr, 1.0)
    corr = np.clip(corr, -1.0, 1.0)
    new = np.sqrt(diag)
    return corr * np.outer(new, new)
