"""Transform estimation: weighted Procrustes, local-to-global registration, correspondence RANSAC, and ICP
refinement with its Gauss-Newton covariance."""
from __future__ import annotations

import json
import math

import numpy as np
import open3d as o3d
import pytest
import torch

from flat_ros.config import load_config
from flat_ros.geometry.transforms import (apply_transform, axis_angle_to_matrix, make_transform, random_rotation,
                                          rotation_error_deg, translation_error)
from flat_ros.registration.estimation import estimate_transform, sequential_estimates
from flat_ros.registration.lgr import local_to_global
from flat_ros.registration.procrustes import weighted_procrustes
from flat_ros.registration.ransac import (EDGE_LENGTH_RATIO, _distinct_triples, _edges_agree, _residuals,
                                          ransac_correspondences, samples_needed, seeded_ransac_correspondences)
from flat_ros.registration.refine import gauss_newton_covariance, refine
from flat_ros.registration.result import COVARIANCE_CAP, COVARIANCE_FLOOR, Correspondences

torch.set_num_threads(1)


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    return make_transform(random_rotation(rng), rng.normal(scale=2.0, size=3))


# --- weighted Procrustes ----------------------------------------------------------------------------------------

def test_procrustes_is_exact_on_noiseless_data():
    rng = np.random.default_rng(0)
    transforms = np.stack([_random_transform(rng) for _ in range(4)])
    source = rng.normal(size=(4, 30, 3))
    target = np.einsum("bij,bnj->bni", transforms[:, :3, :3], source) + transforms[:, None, :3, 3]
    weights = rng.uniform(0.1, 1.0, size=(4, 30))
    estimate = weighted_procrustes(torch.tensor(source, dtype=torch.float32),
                                   torch.tensor(target, dtype=torch.float32), torch.tensor(weights))
    assert estimate.dtype == torch.float64 and estimate.shape == (4, 4, 4)
    assert np.abs(estimate.numpy() - transforms).max() < 1e-4
    single = weighted_procrustes(torch.tensor(source[0]), torch.tensor(target[0])).numpy()
    assert np.abs(single - transforms[0]).max() < 1e-10


def test_procrustes_zero_weights_ignore_points_and_all_zero_gives_identity():
    rng = np.random.default_rng(1)
    T = _random_transform(rng)
    source = rng.normal(size=(20, 3))
    target = apply_transform(T, source)
    target[10:] = rng.normal(size=(10, 3))            # outliers with weight 0
    weights = np.r_[np.ones(10), np.zeros(10)]
    estimate = weighted_procrustes(torch.tensor(source), torch.tensor(target), torch.tensor(weights)).numpy()
    assert np.abs(estimate - T).max() < 1e-10
    nothing = weighted_procrustes(torch.tensor(source), torch.tensor(target), torch.zeros(20)).numpy()
    assert np.array_equal(nothing, np.eye(4))


def test_procrustes_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(8, 50, 3))
    mirrored = source * np.array([1.0, 1.0, -1.0])    # best orthogonal fit is a reflection
    estimate = weighted_procrustes(torch.tensor(source), torch.tensor(mirrored)).numpy()
    assert np.allclose(np.linalg.det(estimate[:, :3, :3]), 1.0)
    collinear = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    line = weighted_procrustes(torch.tensor(collinear), torch.tensor(collinear + 1.0)).numpy()
    assert np.isfinite(line).all() and np.linalg.det(line[:3, :3]) == pytest.approx(1.0)


def test_procrustes_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        weighted_procrustes(torch.zeros(5, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="non-negative"):
        weighted_procrustes(torch.zeros(5, 3), torch.zeros(5, 3), -torch.ones(5))
    with pytest.raises(ValueError, match="NaN"):
        weighted_procrustes(torch.full((5, 3), float("nan")), torch.zeros(5, 3))


# --- local-to-global registration and RANSAC -------------------------------------------------------------------

def _patch_correspondences(rng: np.random.Generator, T: np.ndarray, pairs: int = 40, per_pair: int = 12
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Half the patch pairs are right (small noise); the other half are wrong matches, each consistent with its
    own random rigid motion (the adversarial case for per-patch hypotheses): 50% outliers overall."""
    source, target, pair_index, inlier = [], [], [], []
    for pair in range(pairs):
        centre = rng.uniform(-3, 3, size=3)
        src = centre + rng.normal(scale=0.15, size=(per_pair, 3))
        good = pair % 2 == 0
        motion = T if good else _random_transform(rng)
        tgt = apply_transform(motion, src) + rng.normal(scale=0.005, size=(per_pair, 3))
        source.append(src)
        target.append(tgt)
        pair_index.append(np.full(per_pair, pair))
        inlier.append(np.full(per_pair, good))
    scores = rng.uniform(0.2, 1.0, size=pairs * per_pair)
    return (np.concatenate(source), np.concatenate(target), scores, np.concatenate(pair_index),
            np.concatenate(inlier))


def test_lgr_recovers_the_transform_with_half_outliers():
    rng = np.random.default_rng(3)
    T = _random_transform(rng)
    source, target, scores, pair_index, truth = _patch_correspondences(rng, T)
    assert truth.mean() == pytest.approx(0.5)
    estimate, inliers = local_to_global(torch.tensor(source), torch.tensor(target), torch.tensor(scores),
                                        torch.tensor(pair_index), acceptance_radius=0.05, rounds=5,
                                        min_correspondences=3)
    assert rotation_error_deg(estimate[:3, :3], T[:3, :3]) < 0.5
    assert translation_error(estimate[:3, 3], T[:3, 3]) < 0.02
    assert inliers.dtype == bool and inliers.shape == truth.shape
    assert (inliers == truth).mean() > 0.97


def test_lgr_far_from_the_origin():
    """UTM-like coordinates (5e6 m) must not drown 5 cm residuals in rounding."""
    rng = np.random.default_rng(8)
    T = _random_transform(rng)
    source, target, scores, pair_index, truth = _patch_correspondences(rng, T)
    offset = np.full(3, 5e6)
    T_far = make_transform(T[:3, :3], T[:3, 3] + offset - T[:3, :3] @ offset)
    estimate, inliers = local_to_global(source + offset, target + offset, scores, pair_index, 0.05, 5, 3)
    assert rotation_error_deg(estimate[:3, :3], T_far[:3, :3]) < 0.5
    # Far from the origin a tiny rotation error moves t a lot; what matters is where the points land.
    residual = np.linalg.norm(apply_transform(estimate, source[truth] + offset) - (target[truth] + offset), axis=1)
    assert np.median(residual) < 0.02
    assert (inliers == truth).mean() > 0.97


def test_lgr_without_patch_pairs_uses_all_correspondences_and_rejects_too_few():
    rng = np.random.default_rng(4)
    T = _random_transform(rng)
    source = rng.normal(size=(10, 3))
    estimate, inliers = local_to_global(source, apply_transform(T, source), np.ones(10), np.arange(10),
                                        acceptance_radius=0.05, rounds=2, min_correspondences=3)
    assert np.abs(estimate - T).max() < 1e-9 and inliers.all()
    with pytest.raises(ValueError, match="at least 3"):
        local_to_global(source[:2], source[:2], np.ones(2), np.zeros(2), 0.05, 2, 3)
    with pytest.raises(ValueError, match="pair_index"):
        local_to_global(source, source, np.ones(10), np.zeros(9), 0.05, 2, 3)


@pytest.mark.parametrize("ransac", [ransac_correspondences, seeded_ransac_correspondences])
def test_ransac_recovers_the_transform_with_half_outliers(ransac):
    rng = np.random.default_rng(5)
    T = _random_transform(rng)
    source = rng.uniform(-2, 2, size=(400, 3))
    target = apply_transform(T, source) + rng.normal(scale=0.005, size=(400, 3))
    outlier = rng.permutation(400) < 200
    target[outlier] = rng.uniform(-4, 4, size=(200, 3)) + T[:3, 3]
    estimate, inliers = ransac(source, target, distance=0.05, max_iterations=50000, confidence=0.999, seed=0)
    assert rotation_error_deg(estimate[:3, :3], T[:3, :3]) < 0.5
    assert translation_error(estimate[:3, 3], T[:3, 3]) < 0.02
    assert (inliers == ~outlier).mean() > 0.97
    with pytest.raises(ValueError, match="at least 3"):
        ransac(source[:2], target[:2], 0.05, 100, 0.99)
    with pytest.raises(ValueError, match="confidence"):
        ransac(source, target, 0.05, 100, 1.5)


def test_seeded_ransac_is_a_function_of_its_input_and_seed():
    # 10 % noisy inliers among 3 000 matches, 1 000 samples: too few to be sure of an all-inlier sample, so the
    # result depends on which samples are drawn. The same seed gives the same samples, whatever the global RNG state.
    rng = np.random.default_rng(8)
    T = _random_transform(rng)
    source = rng.uniform(-2, 2, size=(3000, 3))
    target = rng.uniform(-4, 4, size=(3000, 3))
    target[:300] = apply_transform(T, source[:300]) + rng.normal(scale=0.02, size=(300, 3))
    runs = {}
    for seed in (0, 0, 1, 2, 3):
        np.random.seed(seed + 100)
        runs.setdefault(seed, []).append(seeded_ransac_correspondences(source, target, 0.05, 1000, 0.999, seed))
    (T_a, inl_a), (T_b, inl_b) = runs[0]
    np.testing.assert_array_equal(T_a, T_b)
    np.testing.assert_array_equal(inl_a, inl_b)
    distinct = {np.round(estimate, 9).tobytes() for seed in (1, 2, 3) for estimate, _ in runs[seed]}
    assert len(distinct | {np.round(T_a, 9).tobytes()}) > 1           # other seeds, other samples


def test_seeded_ransac_edge_check_prunes_only_samples_the_distance_check_rejects():
    # 20 000 samples of matches with a quarter inliers (noise near the threshold) and near-miss outliers: every sample
    # whose Procrustes fit puts its 3 points within the distance, and that passes open3d's edge ratio, passes the edge
    # check; and the check does prune samples (those whose edges differ by 2 x distance or more)
    rng = np.random.default_rng(12)
    T = _random_transform(rng)
    source = rng.uniform(-1.5, 1.5, size=(800, 3))
    target = apply_transform(T, source) + rng.normal(scale=0.03, size=(800, 3))
    target[200:] += rng.normal(scale=0.08, size=(600, 3))
    samples = _distinct_triples(np.random.default_rng(0), 800, 20000)
    sample_source, sample_target = source[samples], target[samples]
    distance = 0.05
    fits = weighted_procrustes(torch.from_numpy(sample_source), torch.from_numpy(sample_target)).numpy()
    within = _residuals(fits, sample_source, sample_target).max(axis=1) < distance
    lengths = [np.linalg.norm(points - points[:, [1, 2, 0]], axis=2) for points in (sample_source, sample_target)]
    ratio_ok = ((lengths[0] >= EDGE_LENGTH_RATIO * lengths[1]) & (lengths[1] >= EDGE_LENGTH_RATIO * lengths[0])).all(1)
    agree = _edges_agree(sample_source, sample_target, distance)
    assert (within & ratio_ok).sum() > 100
    assert agree[within & ratio_ok].all()
    assert (~agree[ratio_ok & ~within]).mean() > 0.5
    assert not agree[~ratio_ok].any()
    # at the boundary: corners 0 and 1 pushed apart by delta each fit with residuals (delta, delta, 0), so the edge
    # between them is 2 x delta longer; kept just inside the distance, pruned just beyond it
    triangle = np.array([[[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.8, 0.0]]])
    for delta, kept in ((distance - 1e-12, True), (distance + 1e-6, False)):
        pushed = triangle + np.array([[[-delta, 0.0, 0.0], [delta, 0.0, 0.0], [0.0, 0.0, 0.0]]])
        fit = weighted_procrustes(torch.from_numpy(triangle), torch.from_numpy(pushed)).numpy()
        assert bool((_residuals(fit, triangle, pushed).max(axis=1) < distance)[0]) == kept
        assert bool(_edges_agree(triangle, pushed, distance)[0]) == kept


def test_seeded_ransac_refits_its_winner_on_the_inliers():
    # noise-free inliers (30 %) among outliers far beyond the threshold: the refit on the winner's inliers is
    # the exact transform, whichever 3-sample won
    rng = np.random.default_rng(10)
    T = _random_transform(rng)
    source = rng.uniform(-2, 2, size=(600, 3))
    target = apply_transform(T, source)
    target[180:] += rng.choice([-1.0, 1.0], size=(420, 3)) * rng.uniform(0.5, 2.0, size=(420, 3))
    estimate, inliers = seeded_ransac_correspondences(source, target, 0.1, 50000, 0.999, seed=4)
    assert np.abs(estimate - T).max() < 1e-9
    np.testing.assert_array_equal(inliers, np.arange(600) < 180)


def test_seeded_ransac_stopping_rule_is_open3ds():
    # samples needed for an all-inlier 3-sample with the given confidence: log(1 - c) / log(1 - w^3)
    assert samples_needed(1.0, 0.999) == 1.0
    assert samples_needed(0.0, 0.999) == math.inf
    assert samples_needed(0.5, 0.999) == pytest.approx(math.log(0.001) / math.log(1 - 0.125))
    assert samples_needed(0.1, 0.999) == pytest.approx(6904.3, abs=0.1)


@pytest.mark.parametrize("method", ["ransac", "seeded_ransac"])
def test_ransac_on_the_best_scored_correspondences(method):
    # 100 well-scored true matches and 300 poorly scored ones that agree on ANOTHER transform: RANSAC on all of
    # them finds the larger, wrong consensus; on the top 100 by score it finds the truth. Inliers cover all 400.
    rng = np.random.default_rng(6)
    T_true, T_decoy = _random_transform(rng), _random_transform(rng)
    source = rng.uniform(-2, 2, size=(400, 3))
    target = np.concatenate([apply_transform(T_true, source[:100]), apply_transform(T_decoy, source[100:])])
    scores = np.concatenate([rng.uniform(0.6, 1.0, 100), rng.uniform(0.0, 0.5, 300)])
    order = rng.permutation(400)
    corr = Correspondences(source[order], target[order], scores[order])
    cfg = {**load_config("indoor")["estimation"], "method": method}
    results = {}
    for top_k in (0, 100):
        T, inliers, rmse = estimate_transform(corr, np.zeros(400, dtype=np.int64), {**cfg, "ransac_top_k": top_k})
        results[top_k] = T
        assert inliers.shape == (400,) and rmse < 0.05
    assert rotation_error_deg(results[0][:3, :3], T_decoy[:3, :3]) < 0.5
    assert rotation_error_deg(results[100][:3, :3], T_true[:3, :3]) < 0.5
    assert translation_error(results[100][:3, 3], T_true[:3, 3]) < 0.02
    with pytest.raises(ValueError, match="ransac_top_k"):
        estimate_transform(corr, np.zeros(400, dtype=np.int64), {**cfg, "ransac_top_k": -1})


# --- ICP refinement and covariance ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def refinement_cfg() -> dict:
    return load_config("indoor")["refinement"]


@pytest.fixture(scope="module")
def room_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two independent samplings of a furnished box room; the source is expressed in a moved sensor frame."""
    o3d.utility.random.seed(0)
    room = o3d.geometry.TriangleMesh.create_box(4.0, 3.0, 2.5)
    table = o3d.geometry.TriangleMesh.create_box(0.8, 0.5, 1.0).translate((0.5, 0.4, 0.0))
    shelf = o3d.geometry.TriangleMesh.create_box(0.4, 1.2, 0.6).translate((2.8, 1.5, 0.0))
    mesh = room + table + shelf
    target = np.asarray(mesh.sample_points_uniformly(6000).points)
    scan = np.asarray(mesh.sample_points_uniformly(6000).points)
    T = make_transform(axis_angle_to_matrix(np.array([0.3, -0.2, 0.5])), np.array([0.5, -0.3, 0.2]))
    return apply_transform(np.linalg.inv(T), scan), target, T


def _assert_valid_covariance(covariance: np.ndarray) -> None:
    assert covariance.shape == (6, 6) and np.isfinite(covariance).all()
    assert np.allclose(covariance, covariance.T)
    assert np.linalg.eigvalsh(covariance).min() > 0
    assert (np.diag(covariance) >= COVARIANCE_FLOOR * (1 - 1e-9)).all()
    assert (np.diag(covariance) <= COVARIANCE_CAP * (1 + 1e-9)).all()


@pytest.mark.parametrize("method, variant", [("kiss_icp", "point_to_plane"), ("open3d", "point_to_plane"),
                                             ("open3d", "gicp")])
def test_refine_converges_from_a_perturbed_start(room_pair, refinement_cfg, method, variant):
    source, target, T = room_pair
    perturbation = make_transform(axis_angle_to_matrix(np.radians(3.0) * np.array([0.6, 0.0, 0.8])),
                                  np.array([0.04, -0.03, 0.02]))
    start = perturbation @ T
    info = refine(source, target, start, method, dict(refinement_cfg, open3d_variant=variant))
    assert info.method == method and np.array_equal(info.T_before, start)
    assert rotation_error_deg(info.T_after[:3, :3], T[:3, :3]) < 0.3
    assert translation_error(info.T_after[:3, 3], T[:3, 3]) < 0.01
    assert info.rotation_change_deg == pytest.approx(3.0, abs=0.3)
    assert info.translation_change > 0.03
    assert info.fitness > 0.9 and 0 < info.rmse < refinement_cfg["max_correspondence_distance"]
    _assert_valid_covariance(info.covariance)


@pytest.mark.parametrize("verify", [False, True])
def test_refine_reports_open3ds_fitness_and_rmse(room_pair, refinement_cfg, verify):
    """The fitness and inlier RMSE come from the refinement's own KD-tree query, not open3d's evaluation: they
    must still be what open3d reports for the same downsampled clouds and transform."""
    source, target, T = room_pair
    start = make_transform(axis_angle_to_matrix(np.radians(2.0) * np.array([0.0, 0.6, 0.8])),
                           np.array([0.03, 0.02, -0.02])) @ T
    cfg = dict(refinement_cfg, verify=verify)
    info = refine(source, target, start, "open3d", cfg)
    voxel, reach = cfg["voxel_size"], cfg["max_correspondence_distance"]
    down = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c)).voxel_down_sample(voxel) for c in (source, target)]
    expected = o3d.pipelines.registration.evaluate_registration(*down, reach, info.T_after)
    assert info.fitness == pytest.approx(expected.fitness, abs=1e-9) and 0.5 < info.fitness < 1.0
    assert info.rmse == pytest.approx(expected.inlier_rmse, rel=1e-9)


def test_refine_accepts_a_nearly_rigid_start(room_pair, refinement_cfg):
    """Ground-truth files hold rotations orthonormal to ~5e-4 only; KISS-ICP aborts the process on those unless
    the rotation is re-orthonormalised first."""
    source, target, T = room_pair
    start = T.copy()
    start[:3, :3] *= 1.0 + 3e-4
    info = refine(source, target, start, "kiss_icp", refinement_cfg)
    assert np.array_equal(info.T_before, start)
    assert rotation_error_deg(info.T_after[:3, :3], T[:3, :3]) < 0.3
    with pytest.raises(ValueError, match="rigid"):
        refine(source, target, np.diag([1.0, 1.0, 1.01, 1.0]), "kiss_icp", refinement_cfg)


def test_icp_that_leaves_the_target_is_an_error_not_a_transform(room_pair, refinement_cfg):
    # Halves of the room that do not overlap at all: open3d's ICP finds no correspondences and wanders off (by about
    # 1e9 m here); with or without verification that is reported, never handed on as an estimate.
    source, target, T = room_pair
    source = source[apply_transform(T, source)[:, 0] < 2.0]
    target = target[target[:, 0] > 2.0]
    for verify in (False, True):
        with pytest.raises(ValueError, match="refinement diverged"):
            refine(source, target, T, "open3d", dict(refinement_cfg, verify=verify))


def test_verification_keeps_the_start_when_icp_drifts_to_a_looser_fit(room_pair, refinement_cfg):
    # Two halves of the room that overlap by a metre, started at the truth: with a 1 m correspondence distance the
    # points without a counterpart pull ICP away (the drift GeoTransformer-style pipelines see on low overlap).
    source, target, T = room_pair
    source = source[apply_transform(T, source)[:, 0] < 2.5]
    target = target[target[:, 0] > 1.5]
    wide = dict(refinement_cfg, max_correspondence_distance=1.0)
    drifted = refine(source, target, T, "open3d", dict(wide, verify=False))
    assert not drifted.kept_initial and drifted.translation_change > 0.2
    assert drifted.close_fit_after < drifted.close_fit_before - 0.05
    kept = refine(source, target, T, "open3d", dict(wide, verify=True))
    assert kept.kept_initial
    np.testing.assert_allclose(kept.T_after, T, atol=1e-9)
    assert kept.translation_change < 1e-9 and kept.rotation_change_deg < 1e-6
    assert (kept.close_fit_before, kept.close_fit_after) == (drifted.close_fit_before, drifted.close_fit_after)
    _assert_valid_covariance(kept.covariance)
    # from a small perturbation the same check lets ICP's closer fit through
    start = make_transform(axis_angle_to_matrix(np.radians(2.0) * np.array([0.0, 0.6, 0.8])),
                           np.array([0.03, -0.02, 0.0])) @ T
    converged = refine(source, target, start, "open3d", dict(refinement_cfg, max_correspondence_distance=0.1,
                                                             verify=True))
    assert not converged.kept_initial and converged.close_fit_after > converged.close_fit_before
    assert translation_error(converged.T_after[:3, 3], T[:3, 3]) < 0.02


def _matches_supporting(source: np.ndarray, T: np.ndarray, count: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences that agree exactly with T: every 30th source point and its image under T."""
    points = source[::30][:count]
    return points, apply_transform(T, points)


def test_verification_keeps_the_start_when_icp_leaves_the_learned_matches(room_pair, refinement_cfg):
    # Started 0.3 m off along x with a 0.5 m correspondence distance, ICP finds the truth, which fits the room
    # better; but the matches given all support the start, and ICP's transform maps none of them within the
    # support radius, so verification with a support share hands the start on, and without one lets ICP through.
    source, target, T = room_pair
    start = make_transform(np.eye(3), np.array([0.3, 0.0, 0.0])) @ T
    matches = _matches_supporting(source, start)
    cfg = dict(refinement_cfg, max_correspondence_distance=0.5, verify=True, verify_support_radius=0.15)
    moved = refine(source, target, start, "open3d", dict(cfg, verify_min_support=0.0), matches)
    assert not moved.kept_initial and moved.rejection == ""
    assert translation_error(moved.T_after[:3, 3], T[:3, 3]) < 0.02
    assert moved.close_fit_after > moved.close_fit_before
    assert (moved.support_before, moved.support_after) == (len(matches[0]), 0)
    kept = refine(source, target, start, "open3d", dict(cfg, verify_min_support=0.25), matches)
    assert kept.kept_initial and "learned matches" in kept.rejection
    np.testing.assert_allclose(kept.T_after, start, atol=1e-9)
    # matches that agree with the truth keep their support as ICP converges from a small perturbation
    near = make_transform(axis_angle_to_matrix(np.radians(2.0) * np.array([0.0, 0.6, 0.8])),
                          np.array([0.03, -0.02, 0.0])) @ T
    converged = refine(source, target, near, "open3d", dict(cfg, max_correspondence_distance=0.1,
                                                            verify_min_support=0.25), _matches_supporting(source, T))
    assert not converged.kept_initial and converged.support_after >= converged.support_before > 0
    with pytest.raises(ValueError, match="verify_min_support"):
        refine(source, target, near, "open3d", dict(cfg, verify_min_support=1.5))


@pytest.mark.parametrize("method", ["kiss_icp", "open3d"])
def test_plane_covariance_is_large_along_unobservable_directions(refinement_cfg, method):
    rng = np.random.default_rng(6)
    source = np.c_[rng.uniform(-2, 2, size=(3000, 2)), np.zeros(3000)]
    target = np.c_[rng.uniform(-2, 2, size=(3000, 2)), np.zeros(3000)]
    info = refine(source, target, np.eye(4), method, refinement_cfg)
    _assert_valid_covariance(info.covariance)
    variances = np.diag(info.covariance)
    unobservable, observable = variances[[0, 1, 5]], variances[[2, 3, 4]]   # x, y, yaw vs z, roll, pitch
    assert (unobservable > 0.5 * COVARIANCE_CAP).all()
    assert (observable < 1e-3).all()


def test_covariance_matches_the_point_to_plane_variance():
    """On a plane z = 0 with residual noise sigma, the z variance of N pairs is sigma^2 / N."""
    rng = np.random.default_rng(7)
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-1, 1, 41)), axis=-1).reshape(-1, 2)
    target = np.c_[grid, np.zeros(len(grid))]
    normals = np.tile([0.0, 0.0, 1.0], (len(grid), 1))
    source = np.c_[rng.uniform(-0.9, 0.9, size=(400, 2)), rng.normal(scale=0.03, size=400)]
    covariance = gauss_newton_covariance(source, target, normals, np.eye(4), max_distance=0.2)
    expected = np.mean(source[:, 2] ** 2) / 400
    assert covariance[2, 2] == pytest.approx(expected, rel=0.1)
    assert covariance[0, 0] == pytest.approx(COVARIANCE_CAP)
    nothing = gauss_newton_covariance(source + 10.0, target, normals, np.eye(4), max_distance=0.2)
    assert np.allclose(nothing, COVARIANCE_CAP * np.eye(6))


def test_refine_rejects_bad_input(room_pair, refinement_cfg):
    source, target, _ = room_pair
    with pytest.raises(ValueError, match="unknown refinement method"):
        refine(source, target, np.eye(4), "icp", refinement_cfg)
    with pytest.raises(ValueError, match="rigid"):
        refine(source, target, np.full((4, 4), np.nan), "open3d", refinement_cfg)
    with pytest.raises(ValueError, match="finite points"):
        refine(np.full((100, 3), np.nan), target, np.eye(4), "open3d", refinement_cfg)
    with pytest.raises(ValueError, match="open3d_variant"):
        refine(source, target, np.eye(4), "open3d", dict(refinement_cfg, open3d_variant="p2p"))
    with pytest.raises(ValueError, match="max_iterations"):
        refine(source, target, np.eye(4), "kiss_icp", {k: v for k, v in refinement_cfg.items()
                                                       if k != "max_iterations"})


@pytest.mark.parametrize("pair_id, preset, rotvec_deg, shift", [
    ("3dm_rk_vox_6_5", "indoor", [1.8, 0.0, 2.4], [0.04, -0.03, 0.02]),         # RGB-D fragments, 65% overlap
    ("koide_hdl32_small_gicp", "outdoor", [0.0, 0.0, 2.0], [0.1, -0.1, 0.0]),  # Velodyne HDL-32 scans
])
@pytest.mark.parametrize("method", ["kiss_icp", "open3d"])
def test_refine_on_real_pairs_returns_to_the_same_alignment(real_pairs_dir, pair_id, preset, rotvec_deg, shift,
                                                            method):
    """From a perturbed ground truth, ICP must land where it lands from the ground truth itself (the shared ground
    truth is good to a few centimetres only, so ICP from it is the reference). ICP itself is under test: without
    verification, which would keep the ground truth where it fits a little more closely than ICP's minimum."""
    pair = next(p for p in json.loads((real_pairs_dir / "pairs.json").read_text()) if p["id"] == pair_id)
    source = np.load(real_pairs_dir / pair["source"])
    target = np.load(real_pairs_dir / pair["target"])
    T = np.asarray(pair["T_target_source"])
    cfg = dict(load_config(preset)["refinement"], verify=False)
    perturbation = make_transform(axis_angle_to_matrix(np.radians(rotvec_deg)), np.asarray(shift))
    reference = refine(source, target, T, method, cfg)
    info = refine(source, target, perturbation @ T, method, cfg)
    displacement = np.linalg.norm(apply_transform(info.T_after, source) - apply_transform(reference.T_after, source),
                                  axis=1)
    assert displacement.max() < 0.01
    assert info.fitness > 0.8
    _assert_valid_covariance(info.covariance)
    assert np.diag(info.covariance).max() < 1e-3      # well-constrained scenes: nothing near the cap


def _two_poses(rng: np.random.Generator) -> tuple[Correspondences, np.ndarray, np.ndarray]:
    """Matches of which 120 agree with one pose, 60 with another 4 m away, and 60 agree with nothing."""
    first = make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, 0.3])), np.array([1.0, -2.0, 0.5]))
    second = make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, 0.3])), np.array([5.0, -2.0, 0.5]))
    sources = [rng.uniform(-20, 20, (n, 3)) for n in (120, 60, 60)]
    targets = [apply_transform(first, sources[0]), apply_transform(second, sources[1]),
               rng.uniform(-20, 20, (60, 3))]
    source, target = np.concatenate(sources), np.concatenate(targets)
    return Correspondences(source, target, np.ones(len(source))), first, second


def test_sequential_estimates_find_the_second_pose_after_the_first():
    corr, first, second = _two_poses(np.random.default_rng(5))
    cfg = dict(load_config("outdoor")["estimation"])
    patch = np.arange(len(corr))
    estimates = sequential_estimates(corr, patch, cfg, 3)
    assert np.allclose(estimates[0][0], estimate_transform(corr, patch, cfg)[0])   # the first is the usual one
    assert np.allclose(estimates[0][0], first, atol=1e-6) and estimates[0][1][:120].all()
    T, inliers, rmse = estimates[1]
    assert np.allclose(T, second, atol=1e-6)
    assert inliers.shape == (len(corr),) and inliers[120:180].all() and not inliers[:120].any()
    assert rmse < 1e-6
    after_first = sequential_estimates(corr, patch, cfg, 1, exclude=[first])
    assert np.allclose(after_first[0][0], second, atol=1e-6)
    assert sequential_estimates(corr, patch, cfg, 0) == []
