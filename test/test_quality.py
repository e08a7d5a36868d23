"""Acceptance verdicts: each threshold rejects with its reason, on real FPFH+RANSAC results and hand-made cases."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flat_ros.geometry.transforms import apply_transform, axis_angle_to_matrix
from flat_ros.quality import QualityThresholds, assess, inlier_degeneracy, publishable_covariance
from flat_ros.registration.factory import build_registrar
from flat_ros.registration.result import (COVARIANCE_CAP, COVARIANCE_FLOOR, Correspondences, RefinementInfo,
                                          RegistrationResult)
from node_harness import ROOM_POINTS, ROOM_VOXEL, Room, motion


def correspondences_result(source: np.ndarray, T: np.ndarray, inliers: np.ndarray,
                           refinement: RefinementInfo | None = None) -> RegistrationResult:
    """A result whose correspondences are exact under T for the inliers and 1 m off for the others."""
    target = apply_transform(T, source)
    target[~inliers] += 1.0
    residual = np.linalg.norm(apply_transform(T, source) - target, axis=1)
    rmse = float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else float("inf")
    return RegistrationResult(T_target_source=T, correspondences=Correspondences(source, target,
                                                                                 np.ones(len(source))),
                              inlier_mask=inliers, inlier_rmse=rmse, timings={}, device="cpu", method="test",
                              confidence=float(inliers.mean()), refinement=refinement)


@pytest.fixture(scope="module")
def room_result() -> RegistrationResult:
    room = Room()
    registrar = build_registrar("fpfh_ransac", voxel_size=ROOM_VOXEL)
    return registrar.register(room.seen_from(motion(0.4, 0.2, 0.1), ROOM_POINTS, 2), room.sample(ROOM_POINTS, 1))


def test_real_registration_is_accepted_and_thresholds_reject_it(room_result: RegistrationResult) -> None:
    assert room_result.success
    report = assess(room_result, QualityThresholds())
    assert report.accepted and report.reason == "accepted" and report.inliers == room_result.inliers
    strict = assess(room_result, QualityThresholds(min_inliers=room_result.inliers + 1,
                                                   max_rmse=room_result.inlier_rmse / 2))
    assert not strict.accepted
    assert strict.failed_checks == ("min_inliers", "max_rmse")
    assert f"{room_result.inliers} inliers < {room_result.inliers + 1}" in strict.reason


def test_an_untrained_networks_answer_is_rejected_whatever_its_figures(room_result) -> None:
    assert assess(room_result, QualityThresholds()).accepted
    untrained = dataclasses.replace(room_result, trained=False)
    report = assess(untrained, QualityThresholds())
    assert not report.accepted and report.failed_checks == ("untrained",)


def test_failed_registration_is_rejected_with_its_reason() -> None:
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-2, 2, (3000, 2)), np.zeros(3000)]
    result = build_registrar("fpfh_ransac", voxel_size=0.1).register(plane, plane)
    report = assess(result, QualityThresholds(min_inliers=0))
    assert not report.accepted and report.failed_checks == ("registration_failed",)
    assert "degenerate (plane)" in report.reason


def test_inlier_ratio_and_confidence() -> None:
    rng = np.random.default_rng(1)
    source = rng.uniform(-1, 1, (100, 3))
    inliers = np.arange(100) < 30
    result = correspondences_result(source, motion(0.3, 1, 0), inliers)
    assert result.inlier_ratio == pytest.approx(0.3)
    assert assess(result, QualityThresholds(min_inlier_ratio=0.25)).accepted
    report = assess(result, QualityThresholds(min_inlier_ratio=0.5, min_confidence=0.4))
    assert report.failed_checks == ("min_inlier_ratio", "min_confidence")


def test_icp_checks_apply_to_refined_results_only() -> None:
    rng = np.random.default_rng(2)
    source = rng.uniform(-1, 1, (50, 3))
    T = motion(0.1, 0.5, 0)
    refined = RefinementInfo("open3d", T, T, fitness=0.4, rmse=0.01, covariance=np.eye(6) * 1e-4,
                             translation_change=0.8, rotation_change_deg=12.0, close_fit_before=0.3,
                             close_fit_after=0.4)
    limits = QualityThresholds(min_fitness=0.5, max_icp_translation=0.5, max_icp_rotation_deg=5.0)
    report = assess(correspondences_result(source, T, np.ones(50, bool), refined), limits)
    assert report.failed_checks == ("min_fitness", "max_icp_translation", "max_icp_rotation")
    assert report.fitness == 0.4 and report.icp_translation == 0.8
    unrefined = assess(correspondences_result(source, T, np.ones(50, bool)), limits)
    assert unrefined.accepted and unrefined.fitness == -1.0


def test_collinear_inliers_are_degenerate() -> None:
    t = np.linspace(0, 1, 40)
    line = np.c_[t, 2 * t, np.zeros(40)]
    result = correspondences_result(line, motion(0.2, 0, 0), np.ones(40, bool))
    assert inlier_degeneracy(result) == "line"
    report = assess(result, QualityThresholds(min_inliers=3))
    assert report.failed_checks == ("degenerate",)
    assert assess(result, QualityThresholds(min_inliers=3, reject_degenerate=False)).accepted


def test_the_p_correct_gate_is_the_results_own_unless_overridden() -> None:
    """A result carries its registrar's default gate (the preset's min_p_correct); the thresholds may set another
    or switch it off (0); a result without a calibration (p_correct None) is not held by it."""
    rng = np.random.default_rng(4)
    source = rng.uniform(-1, 1, (60, 3))
    result = correspondences_result(source, motion(0.2, 0.1, 0), np.ones(60, bool))
    result.p_correct, result.min_p_correct = 0.42, 0.9
    report = assess(result, QualityThresholds())
    assert report.failed_checks == ("min_p_correct",) and "p_correct 0.420 < 0.900" in report.reason
    assert report.p_correct == 0.42 and report.min_p_correct == 0.9
    assert report.as_dict()["p_correct"] == 0.42
    assert assess(result, QualityThresholds(min_p_correct=0.4)).accepted
    assert assess(result, QualityThresholds(min_p_correct=0.0)).accepted
    assert not assess(result, QualityThresholds(min_p_correct=0.5)).accepted
    result.p_correct = None
    uncalibrated = assess(result, QualityThresholds())
    assert uncalibrated.accepted and uncalibrated.p_correct == -1.0


@pytest.mark.parametrize("kwargs, message", [({"min_p_correct": 1.5}, "min_p_correct"),
                                             ({"min_inliers": -1}, "min_inliers"),
                                             ({"min_inlier_ratio": 1.5}, "min_inlier_ratio"),
                                             ({"max_rmse": 0.0}, "max_rmse"),
                                             ({"max_icp_translation": float("nan")}, "max_icp_translation")])
def test_invalid_thresholds_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        QualityThresholds(**kwargs)


def test_publishable_covariance_is_finite_floored_and_capped() -> None:
    assert np.array_equal(publishable_covariance(None, True), np.eye(6) * COVARIANCE_CAP)
    assert np.array_equal(publishable_covariance(np.eye(6) * 1e-3, False), np.eye(6) * COVARIANCE_CAP)
    bad = np.eye(6)
    bad[0, 0] = np.inf
    assert np.array_equal(publishable_covariance(bad, True), np.eye(6) * COVARIANCE_CAP)
    spread = axis_angle_to_matrix(np.array([0.3, -0.2, 0.5]))
    cov = np.zeros((6, 6))
    cov[:3, :3] = spread @ np.diag([1e-9, 1e-2, 1e5]) @ spread.T
    cov[3:, 3:] = np.eye(3) * 1e-4
    out = publishable_covariance(cov, True)
    assert np.allclose(out, out.T) and np.isfinite(out).all()
    assert np.all(np.diag(out) >= COVARIANCE_FLOOR) and np.all(np.diag(out) <= COVARIANCE_CAP)
    assert np.linalg.eigvalsh(out).min() > -1e-9
    np.testing.assert_allclose(out[3:, 3:], np.eye(3) * 1e-4)
