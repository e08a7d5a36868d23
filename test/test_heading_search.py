"""Heading search: its settings, the turned and scaled pyramids, the fit score, and the outdoor registrar with a
network trained without turns (``NO_TURNS``) on simulator pairs it registers only with the search (a turn, a loop
closed the other way, a slide along a street, a corner seen at a finer scale), none of them trained on."""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree
from synthetic_clouds import turned_about_z

from flat_ros.data.simulator import simulate_pair
from flat_ros.evaluation.metrics import protocol_for_category, registration_rmse, rre_deg, rte
from flat_ros.geometry.preprocess import preprocess_cloud
from flat_ros.geometry.pyramid import build_pyramid
from flat_ros.quality import QualityThresholds, assess
from flat_ros.registration import flat_registrar
from flat_ros.registration.factory import build_registrar
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.registration.heading_search import FitScorer, HeadingSearch, rotated_pyramid, yaw_rotation

pytestmark = pytest.mark.usefixtures("single_torch_thread")

#: The outdoor network trained without turns about z (the shipped file's predecessor, with its calibration): the
#: search's job is to register, by its candidates and turned views, pairs turned beyond what a network has learned.
#: The shipped file was trained with turns and registers these simulated pairs by itself.
NO_TURNS = str(Path(__file__).resolve().parent / "assets" / "outdoor_no_turns.safetensors")
SEARCH_OFF = {"heading_search": {"below_confidence": 0.0}}
# The network's own views: no classical or bird's-eye candidate.
NETWORK_VIEWS = {"heading_search": {"classical": None, "bev_correlation": None}}
# The search's outcomes below are those of the whole search: no time budget (whose reach depends on the CPU's load)
# and no calibration (which ends the search at the first trusted winner), unless a test says otherwise.
EXHAUSTIVE = {"time_budget_s": None, "use_calibration": False}


def no_turns_registrar(**kwargs: Any) -> FlatRegistrar:
    """The outdoor registrar with the ``NO_TURNS`` network (``kwargs``: FlatRegistrar's)."""
    return FlatRegistrar("outdoor", weights=NO_TURNS, **kwargs)


def network_search(overrides: dict | None = None) -> FlatRegistrar:
    """The ``NO_TURNS`` outdoor registrar searching every view of the network's, without the classical candidate."""
    section = {**NETWORK_VIEWS["heading_search"], **((overrides or {}).get("heading_search", {}))}
    return no_turns_registrar(overrides={"heading_search": section}, **EXHAUSTIVE)


def registered(pair, result) -> bool:
    """Whether the result meets the pair's benchmark criteria (KITTI's outdoors)."""
    T, truth = result.T_target_source, pair.T_target_source
    return result.success and protocol_for_category(pair.category).success(
        rre_deg(T, truth), rte(T, truth), registration_rmse(T, truth, pair.source))


def test_settings_from_a_preset_and_off_without_a_section():
    search = HeadingSearch.from_config({"heading_search": {"below_confidence": 0.02, "angles_deg": [90, -90],
                                                           "min_fit_gain": 0.02, "fit_radius": 1.0,
                                                           "hypotheses": 3.0}})
    assert search.enabled and search.angles_deg == (90.0, -90.0) and search.hypotheses == 3
    assert search.wanted(None) and search.wanted(0.01) and not search.wanted(0.02)
    assert not HeadingSearch.from_config({}).enabled
    assert not HeadingSearch.from_config({"heading_search": {"below_confidence": 0.0}}).wanted(None)


@pytest.mark.parametrize("section, message", [
    ({"below_confidence": 1.5}, "below_confidence"),
    ({"angles_deg": [90, 360]}, "multiples of 360"),
    ({"angles_deg": [float("nan")]}, "finite"),
    ({"angles_deg": 90}, "angles_deg must be a list"),
    ({"min_fit_gain": -0.1}, "min_fit_gain"),
    ({"fit_radius": 0}, "fit_radius"),
    ({"fit_radius": "far"}, "must be numbers"),
    ({"below_confidnce": 0.1}, "unknown keys"),
    ({"below_confidence": 0.1}, "empty and classical, bev_correlation and room_axes are null"),
    ({"scales": [1.0]}, "other than 1"),
    ({"scales": [0.1]}, "scales must be input scales in"),
    ({"scales": [float("inf")]}, "scales must be input scales in"),
    ({"scales": 1.15}, "scales must be a list"),
    ({"hypotheses": 0}, "hypotheses must be an integer in"),
    ({"hypotheses": 2.5}, "hypotheses must be an integer"),
    ({"classical": "ndt"}, "classical must be one of"),
    ({"classical_voxel_size": 0}, "classical_voxel_size must be > 0"),
    ({"classical_voxel_size": "fine"}, "must be numbers"),
])
def test_bad_settings_are_clear_errors(section, message):
    with pytest.raises(ValueError, match=message):
        HeadingSearch.from_config({"heading_search": section})


def test_views_are_the_turns_then_every_heading_at_each_other_scale():
    search = HeadingSearch(below_confidence=0.03, angles_deg=(90.0, 180.0), scales=(0.85, 1.15))
    assert search.views() == [(1.0, 90.0), (1.0, 180.0), (0.85, 0.0), (0.85, 90.0), (0.85, 180.0),
                              (1.15, 0.0), (1.15, 90.0), (1.15, 180.0)]
    scales_only = HeadingSearch(below_confidence=0.03, scales=(0.9,))
    assert scales_only.enabled and scales_only.views() == [(0.9, 0.0)]


def test_a_scaled_pyramid_is_the_cloud_voxelised_finer_and_scaled_up():
    """The network sees a scaled view at its own voxel: a cloud at scale 2 is voxelised at half the voxel and its
    points then lie a preset voxel apart, as at scale 1, with more of them."""
    registrar = no_turns_registrar()
    voxel = float(registrar.cfg["preprocessing"]["voxel_size"])
    x, y = np.meshgrid(np.arange(2.0, 14.0, 0.06), np.arange(2.0, 14.0, 0.06))
    cloud = np.stack([x.ravel(), y.ravel(), 0.1 * np.sin(x.ravel())], axis=1).astype(np.float32)   # a dense ground
    plain = registrar.scaled_pyramid(cloud, "source", [])
    scaled = registrar.scaled_pyramid(cloud, "source", [], 2.0)
    finer = preprocess_cloud(cloud, voxel / 2.0, None, registrar.cfg["preprocessing"]["range_crop"])
    np.testing.assert_allclose(scaled.points[0].numpy(), finer * 2.0, atol=1e-4)
    assert scaled.points[0].shape[0] > 3 * plain.points[0].shape[0]
    spacing = cKDTree(scaled.points[0].numpy()).query(scaled.points[0].numpy(), k=2)[0][:, 1]
    assert voxel * 0.5 < np.median(spacing) < voxel * 1.5


def test_registrar_refuses_bad_settings_when_built():
    with pytest.raises(ValueError, match="heading_search.fit_radius"):
        no_turns_registrar(overrides={"heading_search": {"fit_radius": -1.0}})


def test_turned_pyramid_is_the_rotated_cloud_with_the_same_neighbours():
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-10, 10, (3000, 3)).astype(np.float32)
    pyramid = build_pyramid(cloud, 0.6, 3, 2.5, [20, 20, 20])
    R = yaw_rotation(90.0)
    turned = rotated_pyramid(pyramid, R)
    for stage in range(pyramid.num_stages):
        np.testing.assert_allclose(turned.points[stage].numpy(), pyramid.points[stage].numpy() @ R.T, atol=1e-5)
        assert turned.neighbors[stage] is pyramid.neighbors[stage]
    np.testing.assert_allclose(yaw_rotation(90.0) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert math.isclose(np.linalg.det(yaw_rotation(33.0)), 1.0)


def test_fit_counts_the_source_laid_onto_the_target():
    rng = np.random.default_rng(4)
    target = rng.uniform(-5, 5, (2000, 3))
    source = target[:1000] - [0.0, 0.0, 3.0]      # the source is half the target, 3 m below it
    scorer = FitScorer(source, target, radius=0.3)
    up = np.eye(4)
    up[2, 3] = 3.0
    assert scorer.fit(up) == 1.0
    assert scorer.fit(np.eye(4)) < 0.2
    assert FitScorer(np.zeros((0, 3)), target, 0.3).fit(up) == 0.0


@pytest.fixture(scope="module")
def turn_pair():
    """Scans 10-15 m apart (the outdoor selection set's pair 600 001), the source turned by 90 degrees about z: a
    loop closed the other way round."""
    return turned_about_z(simulate_pair("outdoor", 600001, (0.1, 0.95), separation_range_m=(10, 15)), 90.0)


def test_a_pair_across_a_turn_is_registered_by_the_search(turn_pair):
    straight = no_turns_registrar(overrides=SEARCH_OFF).register(turn_pair.source, turn_pair.target)
    searched = network_search().register(turn_pair.source, turn_pair.target)
    assert not registered(turn_pair, straight)
    assert straight.source_heading_deg == 0.0 and "heading_search" not in straight.timings
    assert registered(turn_pair, searched), searched.warnings
    assert searched.source_heading_deg in (90.0, 270.0)
    assert searched.to_dict()["source_heading_deg"] == searched.source_heading_deg
    assert any(w.startswith("heading search: RANSAC hypothesis") and "source turned" in w for w in searched.warnings)
    assert searched.timings["heading_search"] > 0.0
    assert assess(searched, QualityThresholds()).as_dict()["source_heading_deg"] == searched.source_heading_deg


@pytest.fixture(scope="module")
def turned_street():
    """A KITTI-protocol test pair (seed 1 300 008), its source turned by 120 degrees: the network alone misses it."""
    return turned_about_z(simulate_pair("outdoor", 1300008, (0.1, 0.95), separation_range_m=(10, 15)), 120.0)


def test_the_classical_candidate_registers_a_turn_without_the_network_views(turned_street):
    """KISS-Matcher is rotation invariant: with no turned or scaled view and one hypothesis, the search registers
    the turned pair, and the result says the classical answer was kept."""
    only_classical = {"heading_search": {"angles_deg": [], "scales": [], "hypotheses": 1,
                                         "classical": "kiss_matcher", "bev_correlation": None}}
    alone = no_turns_registrar(overrides=SEARCH_OFF).register(turned_street.source, turned_street.target)
    registrar = no_turns_registrar(overrides=only_classical, **EXHAUSTIVE)
    result = registrar.register(turned_street.source, turned_street.target)
    assert not registered(turned_street, alone)
    assert registered(turned_street, result), result.warnings
    assert result.heading_search["chosen"] == "kiss_matcher" and result.timings["classical"] > 0.0
    assert any(w.startswith("heading search: the kiss_matcher estimate, refined,") for w in result.warnings)


def test_the_classical_candidate_runs_at_its_own_voxel_and_the_baseline_at_its_own():
    """``classical_voxel_size`` sets the search's KISS-Matcher voxel only: at 0.1 m the indoor candidate runs
    coarser while the KISS-Matcher baseline of the same preset keeps its 5 cm; null (the shipped preset) falls
    back to the baseline's voxel."""
    coarse = FlatRegistrar(preset="indoor", overrides={"heading_search": {"classical_voxel_size": 0.1}})
    assert coarse.classical.voxel_size == pytest.approx(0.1)
    assert build_registrar("kiss_matcher", "indoor").voxel_size == pytest.approx(0.05)
    assert FlatRegistrar(preset="indoor").classical.voxel_size == pytest.approx(0.05)


def test_the_cheap_candidates_are_weighed_before_the_network_s_own(turned_street, monkeypatch):
    """The search's candidates come bird's-eye candidates first (cheapest, and the strongest on real scans), then
    the classical answer (a first estimate that spends most of the budget must not leave them out), then further
    hypotheses of the first matches and the turned views."""
    registrar = no_turns_registrar(**EXHAUSTIVE)
    weighed: list[tuple[str, float, int]] = []
    hypotheses = registrar._hypotheses

    def recording(*args, **kwargs):
        for hypothesis in hypotheses(*args, **kwargs):
            weighed.append((hypothesis.proposer, hypothesis.heading_deg, hypothesis.index))
            yield hypothesis

    monkeypatch.setattr(registrar, "_hypotheses", recording)
    registrar.register(turned_street.source, turned_street.target)
    bev = registrar.heading_search.bev.candidates
    assert weighed[:bev] == [("bev_correlation", 0.0, 0)] * bev, weighed
    assert weighed[bev] == ("kiss_matcher", 0.0, 0), weighed
    assert weighed[bev + 1:bev + 3] == [("flat", 0.0, 1), ("flat", 0.0, 2)], weighed
    assert any(heading != 0.0 for _, heading, _ in weighed[bev + 3:]), weighed


def test_with_a_calibration_the_search_ends_at_the_first_trusted_winner(turned_street):
    """Calibrated, no budget, a gate of 0.3: the first estimate is rejected, a candidate of the first view (a further
    hypothesis or the classical answer) wins and the gate accepts it, so the search stops there, before any turned
    view of the network."""
    registrar = no_turns_registrar(overrides={"min_p_correct": 0.3}, time_budget_s=None)
    result = registrar.register(turned_street.source, turned_street.target)
    progress = result.heading_search
    assert registered(turned_street, result), result.warnings
    assert result.accepted and progress["stopped_when_trusted"] and progress["chosen"] != "first", progress
    assert progress["views_run"] == 1 < progress["views_total"] and not progress["stopped_by_budget"]


def test_a_scale_whose_clouds_are_too_large_is_skipped_and_said(turn_pair, monkeypatch):
    """With the superpoint limit at the pair's count at scale 1, the finer view cannot be prepared: the search
    goes on without it, registers the pair by a turn, and the result says the scale was skipped."""
    registrar = network_search()
    coarsest = max(registrar.cloud_pyramid(cloud, name, [])[1].points[-1].shape[0]
                   for cloud, name in ((turn_pair.source, "source"), (turn_pair.target, "target")))
    monkeypatch.setattr(flat_registrar, "MAX_SUPERPOINTS", coarsest)
    result = registrar.register(turn_pair.source, turn_pair.target)
    assert registered(turn_pair, result), result.warnings
    assert result.input_scale == 1.0 and result.source_heading_deg in (90.0, 270.0)
    assert any(w.startswith("heading search: scale 1.15 skipped") and "superpoints" in w for w in result.warnings)


def test_a_trusted_pair_is_not_searched():
    """The first estimate of a plain pair is accepted by the calibrated gate: the search does not run (and, without
    the calibration, the confidence alone keeps it off too)."""
    pair = simulate_pair("outdoor", 600001, (0.1, 0.95), separation_range_m=(10, 15))
    result = no_turns_registrar(time_budget_s=None).register(pair.source, pair.target)
    assert registered(pair, result) and result.accepted
    assert result.heading_search is None and "heading_search" not in result.timings
    uncalibrated = no_turns_registrar(**EXHAUSTIVE).register(pair.source, pair.target)
    assert uncalibrated.confidence >= 0.03 and uncalibrated.heading_search is None


def test_a_loop_closed_driving_the_other_way_is_registered_at_180_degrees():
    """The first KITTI-protocol test pair (seed 1 300 000) with its source turned by 180 degrees, as when a street is
    revisited the other way: at that heading the network finds almost no right match."""
    pair = simulate_pair("outdoor", 1300000, (0.1, 0.95), separation_range_m=(10, 15))
    turn = np.eye(4)
    turn[:3, :3] = yaw_rotation(180.0)
    source = pair.source @ turn[:3, :3].T
    reversed_pair = replace(pair, source=source, T_target_source=pair.T_target_source @ np.linalg.inv(turn))
    straight = no_turns_registrar(overrides=SEARCH_OFF).register(source, pair.target)
    searched = network_search().register(source, pair.target)
    assert not registered(reversed_pair, straight)
    assert registered(reversed_pair, searched), searched.warnings
    assert searched.source_heading_deg == 180.0


@pytest.mark.ros
def test_the_node_publishes_a_reversed_loop_closure_with_its_turn(harness_factory):
    """Through the live node over Fast DDS (pair mode, outdoor preset, ``NO_TURNS`` weights): the reversed pair above is
    registered, and ``~/quality`` says which candidate the search kept (the network at 180 degrees, or a
    bird's-eye or the rotation-invariant classical answer at the source's own heading)."""
    from flat_ros.ros.messages import matrix_from_pose
    from node_harness import stamp, wait_for

    pair = simulate_pair("outdoor", 1300000, (0.1, 0.95), separation_range_m=(10, 15))
    turn = yaw_rotation(180.0)
    truth = pair.T_target_source.copy()
    truth[:3, :3] = truth[:3, :3] @ turn.T
    harness = harness_factory(mode="pair", method="flat", preset="outdoor", weights=NO_TURNS, voxel_size=0.0,
                              time_budget_s=3600.0)
    harness.send_points("target", pair.target, stamp(10.0), "map")
    harness.send_points("source", pair.source @ turn.T, stamp(10.0), "velodyne")
    assert wait_for(lambda: harness.messages("quality"), 120.0)
    verdict = harness.quality(stamp(10.0))
    kept = (verdict["answer_from"], float(verdict["source_heading_deg"]))
    assert kept in (("network", 180.0), ("bev_correlation", 0.0), ("kiss_matcher", 0.0)), verdict
    assert wait_for(lambda: harness.messages("pose"), 10.0), verdict
    T = matrix_from_pose(harness.messages("pose")[0].pose)
    assert rre_deg(T, truth) < 5.0 and rte(T, truth) < 2.0


def test_a_slide_along_a_street_is_corrected_by_a_further_hypothesis():
    """Test pair 1 300 056: the best RANSAC consensus slides the scan 6.7 m along the street; a further hypothesis
    (of the finer view's matches) is the truth, and it lays more of the source onto the target."""
    pair = simulate_pair("outdoor", 1300056, (0.1, 0.95), separation_range_m=(10, 15))
    one = network_search({"heading_search": {"hypotheses": 1, "scales": []}}).register(pair.source, pair.target)
    three = network_search().register(pair.source, pair.target)
    assert not registered(pair, one)
    assert registered(pair, three), three.warnings
    assert three.source_heading_deg == 0.0
    assert any(w.startswith("heading search: RANSAC hypothesis") and "hypothesis 1 " not in w
               and "source at its own heading" in w for w in three.warnings)


def test_a_corner_is_registered_by_the_finer_view():
    """Test pair 1 300 084, across a 90-degree corner: at scale 1 every heading's best estimate is 90 degrees off and
    fits nearly as well as the truth; both clouds voxelised 1.15 times finer, with the source turned by 270
    degrees, give the truth, which fits best."""
    pair = simulate_pair("outdoor", 1300084, (0.1, 0.95), separation_range_m=(10, 15))
    unscaled = network_search({"heading_search": {"scales": []}}).register(pair.source, pair.target)
    scaled = network_search().register(pair.source, pair.target)
    assert not registered(pair, unscaled) and unscaled.input_scale == 1.0
    assert registered(pair, scaled), scaled.warnings
    assert scaled.input_scale == 1.15 and scaled.source_heading_deg == 270.0
    assert any("both clouds scaled by 1.15" in w for w in scaled.warnings)
    assert scaled.to_dict()["input_scale"] == 1.15
    assert assess(scaled, QualityThresholds()).as_dict()["input_scale"] == 1.15


@pytest.fixture(scope="module")
def upside_down_fragment():
    """The fourth "match" test pair (seed 1 000 003, where KISS-Matcher's multi-threaded answer is the same run to
    run) with its source turned by 150 degrees about a tilted axis (a camera held upside down)."""
    from flat_ros.geometry.transforms import axis_angle_to_matrix

    pair = simulate_pair("indoor", 1000003, (0.3, 0.9))
    turn = np.eye(4)
    turn[:3, :3] = axis_angle_to_matrix(np.radians(150.0) * np.array([1.0, 1.0, 0.5]) / 1.5)
    return replace(pair, source=pair.source @ turn[:3, :3].T,
                   T_target_source=pair.T_target_source @ np.linalg.inv(turn))


@pytest.mark.parametrize("budget", [None, 1e-3], ids=["no budget", "budget spent by the first estimate"])
def test_an_indoor_fragment_turned_the_other_way_is_registered_by_the_classical_candidate(upside_down_fragment,
                                                                                          budget):
    """Indoor preset: the network alone misses the upside-down fragment, the gate rejects that answer and the
    rotation-invariant classical candidate registers it (the gate, fitted on simulated rooms, stays cautious).
    A budget the first estimate alone spends still leaves that candidate (a slow machine must not lose it); a
    budget of 0 returns the first estimate."""
    turned = upside_down_fragment
    alone = FlatRegistrar("indoor", overrides=SEARCH_OFF).register(turned.source, turned.target)
    result = FlatRegistrar("indoor", time_budget_s=budget).register(turned.source, turned.target)
    assert not registered(turned, alone) and not alone.accepted
    assert registered(turned, result), result.warnings
    assert result.heading_search["chosen"] == "kiss_matcher"
    first_only = FlatRegistrar("indoor", time_budget_s=0.0).register(turned.source, turned.target)
    assert "classical" not in first_only.timings and first_only.heading_search["candidates_scored"] == 0
    np.testing.assert_allclose(first_only.T_target_source, alone.T_target_source, atol=1e-9)


def test_a_candidate_that_repeats_the_first_answer_is_not_refined_again(monkeypatch):
    """Indoor, the same "match" test pair as given, the gate set to 1 so that the search runs: KISS-Matcher's answer
    lies within the calibration's ``distinct`` tolerance of the network's refined one, so it is counted as a
    repeat and not refined (one refinement, the first estimate's), and the answer is the first estimate."""
    pair = simulate_pair("indoor", 1000003, (0.3, 0.9))
    search_off = FlatRegistrar("indoor", overrides=SEARCH_OFF).register(pair.source, pair.target)
    registrar = FlatRegistrar("indoor", overrides={"min_p_correct": 1.0}, time_budget_s=None)
    finished = []
    finish = registrar._finish
    monkeypatch.setattr(registrar, "_finish", lambda *args, **kwargs: finished.append(1) or finish(*args, **kwargs))
    result = registrar.register(pair.source, pair.target)
    progress = result.heading_search
    assert progress["candidates_repeated"] == 1 and progress["candidates_scored"] == 0, progress
    assert progress["chosen"] == "first" and len(finished) == 1
    np.testing.assert_allclose(result.T_target_source, search_off.T_target_source, atol=1e-9)
