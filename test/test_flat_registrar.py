"""FlatRegistrar end to end: inference without ground truth, determinism, bad input (a failed result with a reason,
never a NaN transform), the point cap, devices, ICP refinement with its covariance, and real pairs from
``../shared/data/real`` (skipped when absent) within the memory target.

The network is untrained here unless trained weights ship with the package (the real-pair tests then use them):
these tests check behaviour and validity, not accuracy. Clouds are capped at a few hundred points and torch runs
on one thread, so the whole file stays within seconds of CPU.
"""
from __future__ import annotations

import inspect
import json
import logging
import re
import resource
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from flat_ros.data.simulator import simulate_pair
from flat_ros.geometry.transforms import is_rigid
from flat_ros.model.flat import FLAT
from flat_ros.registration.flat_registrar import MAX_SUPERPOINTS, UNTRAINED_WARNING, FlatRegistrar
from flat_ros.registration.result import COVARIANCE_CAP, COVARIANCE_FLOOR, RegistrationResult
from synthetic_clouds import room

#: Small clouds keep every registration in this file below a few seconds of one CPU thread.
#: Small clouds and an untrained network; the search off, so that every result is the network's own.
SMALL = {"preprocessing": {"max_points": 800}, "weights": None, "heading_search": {"below_confidence": 0.0}}
#: The stages FlatRegistrar times on a successful run without refinement.
STAGES = ("preprocessing", "encoder", "transformer", "decoder", "matching", "estimation")
#: Peak resident memory a real indoor registration may add (the issue's target is 3 GB; measured ~0.3 GB).
MEMORY_LIMIT_BYTES = 1.5 * 2 ** 30


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def small_registrar(refine: str = "none", overrides: dict[str, Any] | None = None,
                    parallel_clouds: bool | None = None) -> FlatRegistrar:
    """An untrained CPU registrar on capped clouds, its random weights seeded so that runs can be compared."""
    torch.manual_seed(0)
    return FlatRegistrar("indoor", device="cpu", refine=refine, overrides={**SMALL, **(overrides or {})},
                         parallel_clouds=parallel_clouds)


@pytest.fixture(scope="module")
def registrar() -> FlatRegistrar:
    return small_registrar()


@pytest.fixture(scope="module")
def sim_pair():
    """A simulated indoor pair (fused RGB-D fragments, 50-90 % overlap) with its ground truth."""
    return simulate_pair("indoor", 5, (0.5, 0.9))


def assert_valid(result: RegistrationResult) -> None:
    """What every result must satisfy, failed or not: a rigid, finite transform and consistent fields."""
    assert is_rigid(result.T_target_source), result.T_target_source
    covariance = np.asarray(result.covariance)
    assert covariance.shape == (6, 6) and np.isfinite(covariance).all()
    n = len(result.correspondences)
    assert result.correspondences.source.shape == (n, 3) and result.correspondences.target.shape == (n, 3)
    assert np.isfinite(result.correspondences.source).all() and np.isfinite(result.correspondences.target).all()
    assert result.inlier_mask.shape == (n,)
    json.dumps(result.to_dict())                         # serialisable for the CLI's --json and the node
    if result.success:
        assert result.reason == ""
    else:
        assert result.reason and np.array_equal(result.T_target_source, np.eye(4)) and n == 0


def test_inference_sees_no_ground_truth(registrar, sim_pair):
    # Neither the registrar nor the network accepts ground truth at inference ...
    assert list(inspect.signature(FlatRegistrar.register).parameters) == ["self", "source", "target",
                                                                          "initial_guess"]
    assert list(inspect.signature(FLAT.forward).parameters) == ["self", "source", "target", "coarse_pairs", "timer",
                                                                "runner", "target_encoding"]
    # ... the model is in eval mode, and a registration leaves it untouched (no gradient, no parameter change).
    assert not any(module.training for module in registrar.model.modules())
    before = {name: p.detach().clone() for name, p in registrar.model.named_parameters()}
    registrar.register(sim_pair.source, sim_pair.target)
    assert not any(module.training for module in registrar.model.modules())
    for name, p in registrar.model.named_parameters():
        assert p.grad is None and torch.equal(p.detach(), before[name]), name


def test_same_input_and_seed_give_identical_results(registrar, sim_pair):
    first = registrar.register(sim_pair.source, sim_pair.target)
    torch.manual_seed(1234)                              # the global RNG state must not matter
    np.random.seed(1234)
    again = registrar.register(sim_pair.source, sim_pair.target)
    twin = small_registrar().register(sim_pair.source, sim_pair.target)
    # The two clouds processed side by side on two threads, or one after the other: the same numbers.
    parallel, sequential = (small_registrar(parallel_clouds=flag) for flag in (True, False))
    assert parallel.runner.parallel and not sequential.runner.parallel
    side_by_side = parallel.register(sim_pair.source, sim_pair.target)
    one_by_one = sequential.register(sim_pair.source, sim_pair.target)
    assert_valid(first)
    assert len(first.correspondences) > 0
    for other in (again, twin, side_by_side, one_by_one):
        assert other.status == first.status
        np.testing.assert_array_equal(other.T_target_source, first.T_target_source)
        np.testing.assert_array_equal(other.correspondences.source, first.correspondences.source)
        np.testing.assert_array_equal(other.correspondences.target, first.correspondences.target)
        np.testing.assert_array_equal(other.correspondences.scores, first.correspondences.scores)
        np.testing.assert_array_equal(other.inlier_mask, first.inlier_mask)


def test_untrained_model_says_so_and_is_never_accepted(registrar, sim_pair, caplog):
    assert not registrar.trained
    result = registrar.register(sim_pair.source, sim_pair.target)
    assert UNTRAINED_WARNING in result.warnings
    assert result.success and result.p_correct is None and not result.accepted   # no calibration, still rejected
    assert UNTRAINED_WARNING in registrar.register(np.zeros((0, 3)), sim_pair.target).warnings
    with caplog.at_level(logging.WARNING, logger="flat_ros.registration.flat_registrar"):
        small_registrar()
    assert any("UNTRAINED" in record.getMessage() for record in caplog.records)


_RNG = np.random.default_rng(7)
_PLANE = np.c_[_RNG.uniform(0.0, 4.0, (3000, 2)), np.zeros(3000)]
BAD_CLOUDS = {
    "empty": (np.zeros((0, 3)), "no finite points"),
    "tiny": (room(_RNG, 5), "5 finite points, at least 100"),
    "all_nan": (np.full((500, 3), np.nan), "no finite points"),
    "inf_and_nan": (np.r_[np.full((300, 3), np.inf), np.full((300, 3), np.nan)], "no finite points"),
    "two_columns": (room(_RNG, 500)[:, :2], "(N, 3) array, got shape (500, 2)"),
    "four_columns": (np.c_[room(_RNG, 500), np.ones(500)], "(N, 3) array, got shape (500, 4)"),
    "flat_vector": (np.arange(9.0), "(N, 3) array, got shape (9,)"),
    "scalar": (np.float64(3.0), "(N, 3) array, got shape ()"),
    "strings": (np.full((500, 3), "x"), "must be numeric"),
    "one_spot": (np.ones((500, 3)), "degenerate (point)"),
    "plane": (_PLANE, "degenerate (plane)"),
    "tilted_plane_1mm_noise": ((_PLANE + _RNG.normal(0.0, 0.001, _PLANE.shape)) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, 0.8, -0.6], [0.0, 0.6, 0.8]]).T + 5.0, "degenerate (plane)"),
    "line": (np.c_[np.linspace(0.0, 5.0, 2000), np.zeros(2000), np.zeros(2000)], "degenerate (line)"),
    "small_extent": (_RNG.uniform(0.0, 0.1, (500, 3)), "after voxelisation"),
}


@pytest.mark.parametrize("side", ["source", "target"])
@pytest.mark.parametrize("case", list(BAD_CLOUDS))
def test_bad_input_gives_a_failed_result_with_a_reason(registrar, case, side):
    bad, reason = BAD_CLOUDS[case]
    good = room(np.random.default_rng(1), 4000)
    result = registrar.register(bad, good) if side == "source" else registrar.register(good, bad)
    assert_valid(result)
    assert not result.success and result.status == "failed"
    assert side in result.reason and reason in result.reason, result.reason
    assert UNTRAINED_WARNING in result.warnings


def test_cloud_spanning_too_many_superpoints_fails_instead_of_exhausting_memory(sim_pair):
    # 3000 points spread through a 60 m cube: each is its own 0.2 m superpoint, beyond the registrar's limit.
    wide = np.random.default_rng(2).uniform(0.0, 60.0, (3000, 3))
    result = small_registrar(overrides={"preprocessing": {"max_points": 3000}}).register(wide, sim_pair.target)
    assert_valid(result)
    assert not result.success
    count = re.search(r"source cloud spans (\d+) superpoints", result.reason)
    assert count and int(count.group(1)) > MAX_SUPERPOINTS and str(MAX_SUPERPOINTS) in result.reason, result.reason
    assert "encoder" not in result.timings                # refused before any network work


def test_partly_invalid_cloud_keeps_its_finite_points_and_counts_the_rest(registrar, sim_pair):
    source = np.r_[sim_pair.source, np.full((50, 3), np.nan), np.full((5, 3), -np.inf)]
    result = registrar.register(source, sim_pair.target)
    assert_valid(result)
    assert result.num_source_points == len(sim_pair.source)
    assert f"source cloud: 55 of its {len(source)} points are not finite" in " ".join(result.warnings)
    assert not any("target cloud:" in warning for warning in result.warnings)


def test_huge_cloud_is_capped_and_says_so(registrar, sim_pair):
    dense = np.r_[sim_pair.target, sim_pair.target + np.random.default_rng(3).normal(0.0, 0.02,
                                                                                     sim_pair.target.shape)]
    result = registrar.register(sim_pair.source, dense)
    assert_valid(result)
    cap = SMALL["preprocessing"]["max_points"]
    assert any(w.startswith("target cloud has") and w.endswith(f"capped at {cap}") for w in result.warnings), \
        result.warnings
    assert result.num_target_points == len(dense)
    if result.success:
        assert set(STAGES) <= set(result.timings)
        assert len(result.correspondences) >= 3


def test_unknown_and_unavailable_devices_are_clear_errors():
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        FlatRegistrar("indoor", device="tpu", overrides=SMALL)
    with pytest.raises(ValueError, match="unknown refinement 'icp'"):
        FlatRegistrar("indoor", refine="icp", overrides=SMALL)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_without_a_gpu_is_a_clear_error():
    with pytest.raises(ValueError, match="device 'cuda' requested but no CUDA device is available"):
        FlatRegistrar("indoor", device="cuda", overrides=SMALL)


@pytest.mark.parametrize("method", ["kiss_icp", "open3d"])
def test_refinement_records_learned_and_refined_transform_and_covariance(sim_pair, method):
    # The ground truth is only the fallback start of ICP (used if the untrained estimate fails); the network never
    # sees it.
    registrar = small_registrar(refine=method)
    result = registrar.register(sim_pair.source, sim_pair.target, initial_guess=sim_pair.T_target_source)
    assert_valid(result)
    assert result.success, result.reason
    refinement = result.refinement
    assert refinement is not None and refinement.method == method
    # verification counts the learned matches that support the start (none are handed on after a failed estimate)
    if "learned estimate failed; refined from the initial guess" in result.warnings:
        assert refinement.support_before is None and refinement.support_after is None
    else:
        corr, radius = result.correspondences, registrar.cfg["refinement"]["verify_support_radius"]
        moved = corr.source @ result.T_learned[:3, :3].T + result.T_learned[:3, 3]
        assert refinement.support_before == int((np.linalg.norm(moved - corr.target, axis=1) < radius).sum())
    assert is_rigid(result.T_learned)
    np.testing.assert_array_equal(refinement.T_before, result.T_learned)
    np.testing.assert_array_equal(refinement.T_after, result.T_target_source)
    assert 0.0 <= refinement.fitness <= 1.0 and np.isfinite(refinement.rmse)
    assert np.isclose(refinement.translation_change,
                      np.linalg.norm(refinement.T_after[:3, 3] - refinement.T_before[:3, 3]))
    covariance = result.covariance
    np.testing.assert_array_equal(covariance, refinement.covariance)
    assert covariance.shape == (6, 6) and np.isfinite(covariance).all()
    np.testing.assert_allclose(covariance, covariance.T, atol=1e-12)
    eigenvalues = np.linalg.eigvalsh(covariance)
    assert eigenvalues.min() > 0, eigenvalues             # symmetric positive definite
    assert np.all(np.diag(covariance) >= COVARIANCE_FLOOR * (1 - 1e-9))
    assert np.all(np.diag(covariance) <= COVARIANCE_CAP * (1 + 1e-9))
    assert "refinement" in result.timings


def test_a_failed_refinement_keeps_the_learned_estimate(sim_pair):
    # 5 m refinement voxels leave ICP too few points: the refinement fails, the learned estimate is published
    # and the failure is a warning. From an initial guess, with the learned estimate failing too (one coarse pair
    # leaves the untrained network 2 correspondences, fewer than a transform needs), nothing is left: a failure.
    coarse = {"refinement": {"voxel_size": 5.0}}
    result = small_registrar(refine="open3d", overrides=coarse).register(sim_pair.source, sim_pair.target)
    assert_valid(result)
    assert result.success and result.refinement is None
    np.testing.assert_array_equal(result.T_target_source, result.T_learned)
    assert any(w.startswith("refinement failed, the learned estimate is kept") for w in result.warnings)
    assert "refinement" in result.timings
    one_pair = {"max_correspondences": 1, "min_correspondences": 1}
    hopeless = small_registrar(refine="open3d", overrides={**coarse, "coarse_matching": one_pair})
    guessed = hopeless.register(sim_pair.source, sim_pair.target, initial_guess=sim_pair.T_target_source)
    assert_valid(guessed)
    assert not guessed.success and "and so did the refinement from the initial guess" in guessed.reason


def _rss_bytes() -> int:
    """Current resident set size (Linux /proc), 0 elsewhere."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def peak_growth_bytes(run) -> tuple[Any, int]:
    """``run()``'s result and the peak resident memory it added.

    On Linux the peak (VmHWM) is reset through /proc/self/clear_refs first. Elsewhere the process's lifetime peak
    (ru_maxrss) is used, which can only over-estimate the growth, so a limit checked against it still holds.
    """
    before = _rss_bytes()
    try:
        Path("/proc/self/clear_refs").write_text("5")
        reset = True
    except OSError:
        reset = False
    result = run()
    peak = None
    if reset:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                peak = int(line.split()[1]) * 1024
    if peak is None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return result, peak - before


def real_pair(real_pairs_dir: Path, category: str) -> tuple[np.ndarray, np.ndarray]:
    """The source and target clouds of the first pair of ``category`` (prefix) in pairs.json."""
    pairs = json.loads((real_pairs_dir / "pairs.json").read_text())
    pair = next(p for p in pairs if p["category"].startswith(category))
    return np.load(real_pairs_dir / pair["source"]), np.load(real_pairs_dir / pair["target"])


def test_end_to_end_on_a_real_indoor_pair(real_pairs_dir):
    source, target = real_pair(real_pairs_dir, "indoor")
    torch.manual_seed(0)                                  # untrained weights (until trained ones ship) are seeded
    registrar = FlatRegistrar("indoor", device="cpu")
    result, growth = peak_growth_bytes(lambda: registrar.register(source, target))
    assert_valid(result)
    assert result.success, result.reason
    assert len(result.correspondences) >= 3 and result.inliers >= 3
    assert np.all(result.correspondences.scores >= 0)
    assert set(STAGES) <= set(result.timings) and result.device == "cpu"
    assert growth < MEMORY_LIMIT_BYTES, f"peak RSS grew by {growth / 2 ** 20:.0f} MB"


def test_real_lidar_pair_outdoor_preset_runs_and_indoor_preset_refuses(real_pairs_dir):
    source, target = real_pair(real_pairs_dir, "outdoor")
    torch.manual_seed(0)
    result, growth = peak_growth_bytes(lambda: FlatRegistrar("outdoor", device="cpu").register(source, target))
    assert_valid(result)
    assert growth < MEMORY_LIMIT_BYTES, f"peak RSS grew by {growth / 2 ** 20:.0f} MB"
    # At the indoor preset's 0.2 m superpoints a 100 m scan has thousands of them: a reasoned failure, not OOM.
    refused = FlatRegistrar("indoor", device="cpu").register(source, target)
    assert_valid(refused)
    assert not refused.success and "superpoints" in refused.reason, refused.reason
