"""p_correct: the logistic model (monotone in its main evidence), the gate chosen on the fitting answers, ECE and
the reliability diagram, the model file next to the weights, the shipped calibrations on real registrations, the
committed command reproducing itself, and the node rejecting a clearly wrong answer over DDS."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flat_ros.config import WEIGHTS_DIR
from flat_ros.registration.calibration import (FEATURES, MONOTONE, CalibrationError, CalibrationModel,
                                               calibration_path, choose_min_p_correct, expected_calibration_error,
                                               file_sha256, fit_logistic, load_for_weights, reliability_bins,
                                               save_reliability_diagram)
from flat_ros.registration.calibration_fit import collect, simulator_pairs
from flat_ros.registration.flat_registrar import FlatRegistrar

pytestmark = pytest.mark.usefixtures("single_torch_thread")
SHIPPED = [calibration_path(WEIGHTS_DIR / f"{preset}.safetensors") for preset in ("indoor", "outdoor")]


def synthetic_answers(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Evidence rows whose right/wrong label follows fit and margin through a logistic law, the other features
    noise, one of them (icp_rotation) anti-correlated with fit so that an unconstrained fit could trade them."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, len(FEATURES)))
    fit, margin = FEATURES.index("fit"), FEATURES.index("margin")
    X[:, FEATURES.index("icp_rotation")] = -X[:, fit] + 0.1 * rng.normal(size=n)
    p = 1.0 / (1.0 + np.exp(-(2.0 * X[:, fit] + 1.5 * X[:, margin] - 0.5)))
    return X, rng.uniform(size=n) < p


def model_from(X: np.ndarray, y: np.ndarray) -> CalibrationModel:
    mean, scale, coef, intercept = fit_logistic(X, y)
    return CalibrationModel("indoor", "3dmatch", 0.025, 0.05, mean.tolist(), scale.tolist(), coef.tolist(),
                            intercept, 0.5, "0" * 64)


def rises_with(model: CalibrationModel, feature: str, base: np.ndarray) -> bool:
    """Whether p_correct never falls as ``feature`` grows, the other features held at ``base``."""
    rows = np.repeat(base[None, :], 50, axis=0)
    rows[:, FEATURES.index(feature)] = np.linspace(base[FEATURES.index(feature)] - 3, base[FEATURES.index(feature)]
                                                   + 3, 50)
    return bool(np.all(np.diff(model.probabilities(rows)) >= 0.0))


def test_the_fit_recovers_the_evidence_and_is_monotone_in_it():
    X, y = synthetic_answers(2000, 0)
    model = model_from(X, y)
    coef = dict(zip(FEATURES, model.coef))
    assert all(coef[name] >= 0.0 for name in MONOTONE)
    assert coef["fit"] > 0.5 and coef["margin"] > 0.5
    for name in MONOTONE:
        assert rises_with(model, name, X.mean(axis=0))
    held_out_X, held_out_y = synthetic_answers(2000, 1)
    assert expected_calibration_error(model.probabilities(held_out_X), held_out_y) < 0.05
    with pytest.raises(ValueError, match="needs right and wrong"):
        fit_logistic(X, np.ones(len(X), dtype=bool))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda path: path.name)
def test_the_shipped_calibrations_rise_with_their_main_evidence(path: Path):
    model = CalibrationModel.load(path)
    assert model.weights_sha256 == file_sha256(path.with_name(path.name.replace(".calibration.json",
                                                                                ".safetensors")))
    assert 0.0 < model.min_p_correct < 1.0 and model.data["accepted_wrong"] * 200 <= model.data["pairs"]
    for name in MONOTONE:
        assert rises_with(model, name, np.asarray(model.mean))


def test_the_gate_keeps_wrong_answers_below_one_in_two_hundred():
    p = np.concatenate([np.linspace(0.5, 1.0, 297), [0.1, 0.3, 0.99]])
    right = np.concatenate([np.ones(297, bool), [False, False, False]])
    gate = choose_min_p_correct(p, right)
    assert 0.3 < gate <= 0.5 + 1e-9          # one wrong answer among >= 200 accepted is allowed
    assert np.sum((p >= gate) & ~right) == 1
    few = choose_min_p_correct(p[-100:], right[-100:])   # 97 right, 3 wrong: none wrong may pass
    assert few > 0.99 and np.sum((p[-100:] >= few) & ~right[-100:]) == 0
    assert choose_min_p_correct([0.2, 0.9], [True, True]) == 0.0


def test_ece_and_the_reliability_diagram(tmp_path):
    rng = np.random.default_rng(5)
    p = rng.uniform(size=4000)
    calibrated = rng.uniform(size=4000) < p
    assert expected_calibration_error(p, calibrated) < 0.03
    assert expected_calibration_error(np.full(4000, 0.95), calibrated) > 0.4
    bins = reliability_bins(p, calibrated, 10)
    assert len(bins) == 10 and sum(row["count"] for row in bins) == 4000
    png = save_reliability_diagram(p, calibrated, tmp_path / "reliability.png", "test")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_model_files_round_trip_and_bad_ones_are_clear_errors(tmp_path):
    model = model_from(*synthetic_answers(500, 2))
    loaded = CalibrationModel.load(model.save(tmp_path / "m.calibration.json"))
    X, _ = synthetic_answers(20, 3)
    np.testing.assert_array_equal(loaded.probabilities(X), model.probabilities(X))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="bad.json cannot be read"):
        CalibrationModel.load(tmp_path / "bad.json")
    document = model.to_dict()
    document["features"] = ["fit"]
    (tmp_path / "features.json").write_text(json.dumps(document))
    with pytest.raises(CalibrationError, match="features"):
        CalibrationModel.load(tmp_path / "features.json")
    document = model.to_dict()
    document["min_p_correct"] = 2.0
    (tmp_path / "gate.json").write_text(json.dumps(document))
    with pytest.raises(CalibrationError, match="min_p_correct"):
        CalibrationModel.load(tmp_path / "gate.json")


def test_a_calibration_for_other_weights_is_used_with_a_warning(tmp_path):
    weights = tmp_path / "mine.safetensors"
    shutil.copy(WEIGHTS_DIR / "indoor.safetensors", weights)
    model, warning = load_for_weights(weights)
    assert model is None and "no calibration mine.calibration.json" in warning
    other = model_from(*synthetic_answers(500, 2))
    other.save(calibration_path(weights))
    model, warning = load_for_weights(weights)
    assert model is not None and "fitted for other weights" in warning
    registrar = FlatRegistrar("indoor", weights=weights)
    assert registrar.calibration_warning == warning and registrar.min_p_correct == other.min_p_correct


def test_a_refinement_other_than_the_presets_is_flagged_as_uncalibrated():
    assert FlatRegistrar("indoor").calibration_warning == ""
    warning = FlatRegistrar("indoor", refine="none").calibration_warning
    assert "refined by the preset's 'open3d'" in warning and "not calibrated" in warning


def test_a_right_answer_scores_above_an_unrelated_pair():
    """Shipped indoor weights and calibration: a simulator pair it registers gets a higher p_correct than a pair
    whose clouds come from two different rooms, which the default gate rejects."""
    pairs = list(simulator_pairs("indoor", 6))
    registrar = FlatRegistrar("indoor")
    right = registrar.register(pairs[0].source, pairs[0].target)
    unrelated = registrar.register(pairs[5].source, pairs[5].target)
    assert pairs[5].T_target_source is None and pairs[0].T_target_source is not None
    assert right.p_correct is not None and unrelated.p_correct is not None
    assert right.p_correct > unrelated.p_correct
    assert not unrelated.accepted and unrelated.to_dict()["accepted"] is False
    assert set(right.evidence) == set(FEATURES) and "calibration" in right.timings


def test_a_searched_answer_that_repeats_the_first_is_counted_once():
    """With the search forced on but no time for it, the searched pass keeps the first estimate: one row, so that
    its error is not counted twice in the gate's rule."""
    registrar = FlatRegistrar("indoor", time_budget_s=0.0, overrides={"heading_search": {"below_confidence": 1.0}},
                              use_calibration=False)
    pair = list(simulator_pairs("indoor", 1))[0]
    assert registrar.register(pair.source, pair.target).heading_search["chosen"] == "first"
    rows = collect(registrar, [pair], "3dmatch", progress=lambda _: None)
    assert [row["answer"] for row in rows] == ["first"] and rows[0]["right"]


def test_the_committed_command_reproduces_its_model(tmp_path):
    """Two runs of ``flat-ros calibrate`` give the same model and gate (to float rounding: the threaded network and
    ICP may round differently from run to run). A budget of 0 keeps the search's multi-threaded KISS-Matcher
    candidate, which is not repeatable, out of it."""
    models = []
    for run in ("a", "b"):
        out = tmp_path / f"{run}.calibration.json"
        done = subprocess.run([sys.executable, "-m", "flat_ros.cli", "calibrate", "--preset", "indoor",
                               "--sim-pairs", "6", "--time-budget", "0", "--out", str(out)],
                              capture_output=True, text=True, timeout=900, check=False)
        assert done.returncode == 0, done.stderr[-2000:]
        assert f"calibration written to {out}" in done.stdout
        models.append(CalibrationModel.load(out))
    a, b = models
    np.testing.assert_allclose(a.coef, b.coef, rtol=1e-6, atol=1e-9)
    assert a.intercept == pytest.approx(b.intercept, rel=1e-6) and a.min_p_correct == pytest.approx(b.min_p_correct)
    assert a.data["pairs"] == 6 and a.data["right"] == b.data["right"] and a.data["per_origin"] == b.data["per_origin"]
    assert a.weights_sha256 == file_sha256(WEIGHTS_DIR / "indoor.safetensors")


@pytest.mark.ros
def test_the_node_rejects_an_unrelated_pair_on_quality_and_publishes_no_pose(harness_factory):
    """Through the live node over Fast DDS (pair mode, indoor FLAT, default gate): two fragments of different
    rooms give a ~/quality rejection by p_correct and no ~/pose."""
    from node_harness import stamp, wait_for

    pair = list(simulator_pairs("indoor", 6))[5]
    harness = harness_factory(mode="pair", method="flat", preset="indoor", voxel_size=0.0)
    harness.send_points("target", pair.target, stamp(20.0), "map")
    harness.send_points("source", pair.source, stamp(20.0), "camera")
    assert wait_for(lambda: harness.messages("quality"), 120.0)
    verdict = harness.quality(stamp(20.0))
    assert verdict["accepted"] == "False", verdict
    assert float(verdict["p_correct"]) < float(verdict["min_p_correct"]), verdict
    assert "min_p_correct" in verdict["failed_checks"] or "registration_failed" in verdict["failed_checks"]
    assert not wait_for(lambda: harness.messages("pose"), 2.0)


def test_loop_check_gates_and_sweeps_p_correct():
    """Loop closures: min_p_correct rejects the doubtful candidates, and the precision-recall sweep over p_correct
    finds the lowest threshold with no false positive."""
    from flat_ros.evaluation.bag_eval import PairRecord
    from flat_ros.evaluation.loop_closure import AcceptancePolicy, decide, pr_curve, precision_recall

    def record(number: int, p_correct: float | None, correct: bool) -> PairRecord:
        return PairRecord(pair=number, target_index=number, source_index=number + 10, target_stamp_ns=0,
                          source_stamp_ns=1, time_gap_s=1.0, status="ok", reason="", confidence=0.5, inliers=100,
                          inlier_ratio=0.5, inlier_rmse=0.1, num_correspondences=200, seconds=0.1, wall_seconds=0.1,
                          timings={}, T_est=np.eye(4).tolist(), T_gt=np.eye(4).tolist(), distance_m=1.0, overlap=0.6,
                          correct=correct, p_correct=p_correct)

    records = [record(0, 0.95, True), record(1, 0.8, True), record(2, 0.6, False), record(3, 0.3, True)]
    everything = precision_recall(decide(records, AcceptancePolicy()))
    gated = precision_recall(decide(records, AcceptancePolicy(min_p_correct=0.7)))
    assert everything["false_positives"] == 1 and gated["false_positives"] == 0 and gated["true_positives"] == 2
    curve = pr_curve(records, decide(records, AcceptancePolicy()), AcceptancePolicy(), "p_correct")
    assert curve.full_precision_threshold == 0.8 and curve.full_precision_recall == 0.5   # 2 of 4 true loops
    assert decide([record(4, None, True)], AcceptancePolicy(min_p_correct=0.9))[0].accepted


def test_tolerance_moves_sit_on_the_success_boundary():
    """LiDAR: 2 m along x and y and 5 deg about z, each just at the KITTI criterion; indoors 0.2 m along each
    axis (the 3DMatch RMSE bound)."""
    from flat_ros.evaluation.metrics import PROTOCOLS, rre_deg, rte
    from flat_ros.registration.calibration import tolerance_moves

    lidar = tolerance_moves("kitti")
    assert len(lidar) == 6
    errors = sorted((round(rre_deg(move, np.eye(4)), 6), round(rte(move, np.eye(4)), 6)) for move in lidar)
    assert errors == [(0.0, 2.0)] * 4 + [(5.0, 0.0)] * 2
    indoor = tolerance_moves("3dmatch")
    assert len(indoor) == 6 and all(np.isclose(np.linalg.norm(m[:3, 3]), PROTOCOLS["3dmatch"].max_rmse)
                                    for m in indoor)


def test_slide_margin_is_small_on_a_featureless_street_and_large_at_a_crossing():
    """Two parallel walls along x (a straight street): the answer slid 2 m along the street fits as well as the
    truth, so its slide margin is near 0; add a cross wall and the slide costs most of the fit."""
    from flat_ros.registration.calibration import tolerance_moves
    from flat_ros.registration.heading_search import FitScorer

    rng = np.random.default_rng(0)
    along = rng.uniform(-40, 40, 6000)
    height = rng.uniform(0, 5, 6000)
    side = np.where(rng.uniform(size=6000) < 0.5, -6.0, 6.0)
    street = np.column_stack([along, side, height])
    cross = np.column_stack([np.full(3000, 8.0), rng.uniform(-6, 6, 3000), rng.uniform(0, 5, 3000)])

    def slide_margin(cloud: np.ndarray) -> float:
        scorer = FitScorer(cloud[::2], cloud[1::2], 0.3)
        return scorer.fit(np.eye(4)) - max(scorer.fit(move) for move in tolerance_moves("kitti"))

    assert slide_margin(street) < 0.05
    assert slide_margin(np.vstack([street, cross])) > slide_margin(street) + 0.1
