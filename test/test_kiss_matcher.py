"""KISS-Matcher as a registrar: it registers simulated and real LiDAR pairs, and bad input is a clear failure."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flat_ros.cli import main
from flat_ros.data.simulator import simulate_pair
from flat_ros.evaluation.metrics import PROTOCOLS, rre_deg, rte
from flat_ros.registration.factory import baseline_voxel_size, build_registrar
from flat_ros.registration.kiss_matcher import KissMatcherRegistrar
from flat_ros.ros.parameters import SPECS, registrar_kwargs

VAL_PAIRS = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_lidar" / "val_pairs"
KITTI = PROTOCOLS["kitti"]


@pytest.fixture(scope="module")
def street_pair():
    """A simulated 64-beam LiDAR pair a few metres apart along a street."""
    return simulate_pair("outdoor", 2, (0.5, 0.9), separation_range_m=(2.0, 8.0))


def test_registers_a_simulated_lidar_pair(street_pair) -> None:
    registrar = build_registrar("kiss_matcher", preset="outdoor")
    assert isinstance(registrar, KissMatcherRegistrar) and registrar.voxel_size == 0.3
    result = registrar.register(street_pair.source, street_pair.target)
    assert result.success and result.method == "kiss_matcher" and result.reason == ""
    error_deg = rre_deg(result.T_target_source, street_pair.T_target_source)
    error_m = rte(result.T_target_source, street_pair.T_target_source)
    assert KITTI.success(error_deg, error_m, 0.0), (error_deg, error_m)
    # the inliers are the initial matches the estimate maps within 1.5 voxels, and the confidence is their share
    residuals = result.correspondences.residuals(result.T_target_source)
    assert np.array_equal(result.inlier_mask, residuals < 0.45) and result.inliers >= 3
    assert result.confidence == pytest.approx(result.inlier_ratio)
    assert result.timings["kiss_matcher"] > 0
    assert result.num_source_points == len(street_pair.source)
    assert result.to_dict()["status"] == "ok"


@pytest.mark.parametrize("source, reason", [
    (np.zeros((0, 3)), "source cloud has no finite points"),
    (np.full((500, 3), np.nan), "source cloud has no finite points"),
    (np.ones((500, 2)), "must be an (N, 3) array"),
    (np.c_[np.random.default_rng(1).normal(size=(800, 2)), np.zeros(800)], "source cloud is degenerate (plane)"),
])
def test_bad_input_is_a_failed_result_with_the_reason(street_pair, source, reason) -> None:
    result = KissMatcherRegistrar().register(source, street_pair.target)
    assert not result.success and reason in result.reason
    assert np.array_equal(result.T_target_source, np.eye(4)) and len(result.correspondences) == 0


def test_unrelated_noise_gives_no_solution_rather_than_a_pose() -> None:
    rng = np.random.default_rng(0)
    result = KissMatcherRegistrar().register(rng.uniform(-10, 10, (3000, 3)), rng.uniform(-10, 10, (3000, 3)))
    assert not result.success and "KISS-Matcher found no valid solution" in result.reason
    assert result.timings["kiss_matcher"] > 0 and np.isfinite(result.T_target_source).all()


def test_voxel_size_comes_from_the_preset_or_the_caller() -> None:
    assert baseline_voxel_size("kiss_matcher", "indoor") == 0.05
    assert baseline_voxel_size("fpfh_ransac", "outdoor") == 0.5
    assert build_registrar("kiss_matcher", preset="indoor", voxel_size=0.1).voxel_size == 0.1
    with pytest.raises(ValueError, match="voxel_size must be positive"):
        build_registrar("kiss_matcher", preset="outdoor", voxel_size=0.0)
    with pytest.raises(ValueError, match="only available with method 'flat'"):
        build_registrar("kiss_matcher", preset="outdoor", refine="open3d")


def test_node_parameters_select_it_with_its_voxel() -> None:
    values = {spec.name: spec.default for spec in SPECS}
    values.update(method="kiss_matcher", preset="outdoor", voxel_size=0.4)
    assert "kiss_matcher" in next(spec for spec in SPECS if spec.name == "method").choices
    registrar = build_registrar(**registrar_kwargs(values))
    assert isinstance(registrar, KissMatcherRegistrar) and registrar.voxel_size == 0.4


def test_register_command_runs_it_on_files(street_pair, tmp_path, capsys) -> None:
    np.save(tmp_path / "source.npy", street_pair.source.astype(np.float32))
    np.save(tmp_path / "target.npy", street_pair.target.astype(np.float32))
    assert main(["register", str(tmp_path / "source.npy"), str(tmp_path / "target.npy"), "--preset", "outdoor",
                 "--method", "kiss_matcher", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["method"] == "kiss_matcher" and printed["status"] == "ok"
    assert rte(np.asarray(printed["T_target_source"]), street_pair.T_target_source) < 2.0


def test_registers_the_real_kitti_pair_of_the_validation_set() -> None:
    if not (VAL_PAIRS / "pairs.json").is_file():
        pytest.skip("../shared/data/real_lidar/val_pairs is not present")
    entry = next(e for e in json.loads((VAL_PAIRS / "pairs.json").read_text()) if e["id"].startswith("kitti"))
    source, target = np.load(VAL_PAIRS / entry["source"]), np.load(VAL_PAIRS / entry["target"])
    result = build_registrar("kiss_matcher", preset="outdoor").register(source, target)
    T_gt = np.asarray(entry["T_target_source"])
    assert result.success and KITTI.success(rre_deg(result.T_target_source, T_gt),
                                            rte(result.T_target_source, T_gt), 0.0)
