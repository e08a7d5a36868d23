"""Metrics on cases with known values, gt.log / gt.info parsing, and the official 3DMatch recall."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flat_ros.geometry.transforms import axis_angle_to_matrix, make_transform
from flat_ros.evaluation.metrics import (PROTOCOLS, feature_matching_recall, inlier_ratio,
                                         official_registration_recall, official_scene_recall,
                                         official_transformation_error, protocol_for_category, read_info, read_log,
                                         registration_rmse, rre_deg, rte, top_k_correspondences)


def _rot_z(degrees: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([0.0, 0.0, math.radians(degrees)]))


def test_rre_rte_rmse_known_values():
    T_gt = make_transform(_rot_z(10.0), np.array([1.0, 2.0, 3.0]))
    T_est = make_transform(_rot_z(40.0), np.array([1.0, 2.0, 3.5]))
    assert rre_deg(T_est, T_gt) == pytest.approx(30.0)
    assert rte(T_est, T_gt) == pytest.approx(0.5)
    points = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 5.0], [-1.0, 0.0, -2.0]])
    shifted = make_transform(np.eye(3), np.array([0.1, 0.0, 0.0]))
    assert registration_rmse(shifted, np.eye(4), points) == pytest.approx(0.1)
    quarter = make_transform(_rot_z(90.0), np.zeros(3))
    # every point lies 1 m from the z axis: a quarter turn moves each by sqrt(2); the mean is sqrt(2) too
    assert registration_rmse(quarter, np.eye(4), points) == pytest.approx(math.sqrt(2.0))


def test_inlier_ratio_fmr_and_top_k():
    rng = np.random.default_rng(0)
    T_gt = make_transform(_rot_z(25.0), np.array([0.3, -0.2, 0.1]))
    source = rng.uniform(-1, 1, size=(10, 3))
    target = source @ T_gt[:3, :3].T + T_gt[:3, 3]
    target[:3] += np.array([0.0, 0.0, 0.5])       # three outliers, 50 cm off
    target[3] += np.array([0.0, 0.09, 0.0])       # an inlier 9 cm off
    assert inlier_ratio(source, target, T_gt, 0.1) == pytest.approx(0.7)
    assert inlier_ratio(source, target, T_gt, 0.05) == pytest.approx(0.6)
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T_gt, 0.1) == 0.0
    assert feature_matching_recall([0.7, 0.04, 0.05, 0.06]) == pytest.approx(0.5)
    scores = np.arange(10, dtype=float) / 10              # correspondence 9 scores best
    s, t, sc = top_k_correspondences(source, target, scores, 4)
    assert np.array_equal(s, source[[9, 8, 7, 6]]) and np.array_equal(sc, [0.9, 0.8, 0.7, 0.6])
    assert len(top_k_correspondences(source, target, scores, 5000)[0]) == 10
    with pytest.raises(ValueError, match="same shape"):
        inlier_ratio(source, target[:5], T_gt, 0.1)


def test_protocols_by_category():
    assert protocol_for_category("indoor-3DMatch(2.5cm voxel)").name == "3dmatch"
    assert protocol_for_category("outdoor-LiDAR").name == "kitti"
    assert protocol_for_category("static-LiDAR(sensor on bench)").name == "kitti"
    assert protocol_for_category("indoor-3DCSR kinect-lidar").name == "3dcsr"
    kitti, match, csr = PROTOCOLS["kitti"], PROTOCOLS["3dmatch"], PROTOCOLS["3dcsr"]
    assert kitti.success(4.9, 1.9, 100.0) and not kitti.success(5.1, 0.1, 0.0) and not kitti.success(1, 2.1, 0)
    assert match.success(90.0, 9.0, 0.19) and not match.success(0.0, 0.0, 0.21)
    assert csr.success(14.0, 5.0, 9.0) and not csr.success(16.0, 0.0, 0.0)
    assert not match.success(0.0, 0.0, float("nan"))


def _write_blocks(path, blocks):
    lines = []
    for (i, j, n), matrix in blocks:
        lines.append(f"{i}\t{j}\t{n}")
        lines.extend("\t".join(f"{value:.10f}" for value in row) for row in matrix)
    path.write_text("\n".join(lines) + "\n")


def test_log_and_info_parsing(tmp_path):
    T = make_transform(_rot_z(12.0), np.array([0.5, -1.0, 2.0]))
    info = np.diag([400.0, 410.0, 420.0, 30.0, 31.0, 32.0])
    _write_blocks(tmp_path / "gt.log", [((0, 2, 5), T), ((1, 4, 5), np.eye(4))])
    _write_blocks(tmp_path / "gt.info", [((0, 2, 5), info), ((1, 4, 5), np.eye(6))])
    log, infos = read_log(tmp_path / "gt.log"), read_info(tmp_path / "gt.info")
    assert [(e.i, e.j, e.n) for e in log] == [(0, 2, 5), (1, 4, 5)]
    np.testing.assert_allclose(log[0].matrix, T, atol=1e-9)
    np.testing.assert_allclose(infos[0].matrix, info)
    (tmp_path / "bad.log").write_text("0 1 3\n1 0 0 0\n0 1 0 0\n")
    with pytest.raises(ValueError, match="whole number of blocks"):
        read_log(tmp_path / "bad.log")
    (tmp_path / "bad2.log").write_text("0 1 x\n" + "1 0 0 0\n" * 4)
    with pytest.raises(ValueError, match="'i j n'"):
        read_log(tmp_path / "bad2.log")


def test_official_error_is_translation_plus_half_angle_term():
    info = 500.0 * np.eye(6)                       # normalised by I[0, 0]: same as the identity
    T_gt = make_transform(_rot_z(30.0), np.array([1.0, 0.0, 0.0]))
    T_est = T_gt @ make_transform(_rot_z(8.0), np.array([0.0, 0.1, 0.0]))
    expected = 0.1 ** 2 + math.sin(math.radians(8.0) / 2) ** 2
    assert official_transformation_error(T_est, T_gt, info) == pytest.approx(expected)
    T_big = T_gt @ make_transform(_rot_z(-350.0), np.zeros(3))    # +10 degrees written the long way round
    assert official_transformation_error(T_big, T_gt, np.eye(6)) == pytest.approx(math.sin(math.radians(5)) ** 2)


def test_official_recall_on_a_constructed_case(tmp_path):
    T = {(0, 1): make_transform(_rot_z(5.0), np.array([0.2, 0.0, 0.0])),
         (0, 2): make_transform(_rot_z(20.0), np.array([0.5, 0.1, 0.0])),
         (0, 5): make_transform(_rot_z(-40.0), np.array([1.0, 0.0, 0.2])),
         (1, 3): make_transform(_rot_z(70.0), np.array([0.0, 0.7, 0.0]))}
    _write_blocks(tmp_path / "gt.log", [((i, j, 6), m) for (i, j), m in T.items()])
    _write_blocks(tmp_path / "gt.info", [((i, j, 6), np.eye(6) * 100.0) for (i, j) in T])
    gt_log, gt_info = read_log(tmp_path / "gt.log"), read_info(tmp_path / "gt.info")
    estimates = {(0, 1): np.eye(4),                                     # wrong, but consecutive: not counted
                 (0, 2): T[(0, 2)],                                     # exact: success
                 (0, 5): T[(0, 5)] @ make_transform(np.eye(3), np.array([0.3, 0.0, 0.0]))}   # 0.09 > 0.04
    scene = official_scene_recall("kitchen", gt_log, gt_info, estimates)   # (1, 3) missing: a failure
    assert (scene.evaluated, scene.successful) == (3, 1)
    perfect = official_scene_recall("office", gt_log, gt_info, {k: v for k, v in T.items()})
    assert perfect.recall == 1.0
    assert official_registration_recall([scene, perfect]) == pytest.approx((1 / 3 + 1) / 2)
    with pytest.raises(ValueError, match="no information matrix"):
        official_scene_recall("kitchen", gt_log, gt_info[:1], estimates)
