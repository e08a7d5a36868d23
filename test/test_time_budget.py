"""The latency budget: a budget of 0 returns the first estimate, a small one stops the heading search and says so,
none lets it weigh every view; bad budgets are clear errors; the refinement works on capped clouds."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flat_ros.data.simulator import simulate_pair
from flat_ros.registration import refine as refine_module
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.registration.heading_search import checked_time_budget, time_budget_from_config

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def doubtful_pair():
    """Scans 10-15 m apart across a 63-degree turn: the first estimate is doubtful, so the search runs."""
    return simulate_pair("outdoor", 600002, (0.1, 0.95), separation_range_m=(10, 15))


@pytest.fixture(scope="module")
def first_only(doubtful_pair):
    """The pair registered with a budget of 0."""
    return FlatRegistrar("outdoor", time_budget_s=0.0).register(doubtful_pair.source, doubtful_pair.target)


def test_a_budget_of_zero_returns_the_first_estimate(doubtful_pair, first_only):
    search_off = FlatRegistrar("outdoor", overrides={"heading_search": {"below_confidence": 0.0}}).register(
        doubtful_pair.source, doubtful_pair.target)
    assert first_only.success and search_off.success
    np.testing.assert_allclose(first_only.T_target_source, search_off.T_target_source, atol=1e-9)
    assert first_only.source_heading_deg == 0.0 and first_only.input_scale == 1.0
    progress = first_only.heading_search
    assert progress is not None and progress["stopped_by_budget"] and progress["views_run"] == 1
    assert progress["candidates_scored"] == 0
    assert any(w.startswith("time budget of 0 s spent") for w in first_only.warnings), first_only.warnings
    assert first_only.to_dict()["time_budget_s"] == 0.0 and search_off.heading_search is None


def test_a_small_budget_stops_the_search_and_says_so(doubtful_pair, first_only):
    """A budget a little above the first estimate's time lets the search start but not finish (no calibration: its
    gate could end the search at a trusted candidate before the budget does)."""
    budget = first_only.seconds + 0.05
    registrar = FlatRegistrar("outdoor", time_budget_s=budget, use_calibration=False)
    result = registrar.register(doubtful_pair.source, doubtful_pair.target)
    progress = result.heading_search
    assert progress["stopped_by_budget"] and progress["views_run"] < progress["views_total"], progress
    assert any(w.startswith(f"time budget of {budget:g} s spent") and "best answer found so far" in w
               for w in result.warnings), result.warnings
    assert result.to_dict()["heading_search"] == progress


def test_without_a_budget_the_search_weighs_every_view(doubtful_pair):
    """No budget and no calibration (whose gate would end the search at a trusted winner): every view runs."""
    result = FlatRegistrar("outdoor", time_budget_s=None, use_calibration=False).register(doubtful_pair.source,
                                                                                          doubtful_pair.target)
    progress = result.heading_search
    assert not progress["stopped_by_budget"] and progress["views_run"] == progress["views_total"] == 8
    assert progress["candidates_scored"] + progress["candidates_pruned"] + progress["candidates_repeated"] >= 8
    assert not any(w.startswith("time budget") for w in result.warnings)


def test_the_preset_budget_is_read_and_checked():
    assert FlatRegistrar("outdoor").time_budget_s == time_budget_from_config({"time_budget_s": 2.0}) == 2.0
    assert time_budget_from_config({}) is None and checked_time_budget(None) is None
    for bad in (-1.0, float("nan"), float("inf"), "soon", True):
        with pytest.raises(ValueError, match="time_budget_s"):
            checked_time_budget(bad)
    with pytest.raises(ValueError, match="time_budget_s"):
        FlatRegistrar("outdoor", overrides={"time_budget_s": -2})


def test_the_refinement_caps_a_huge_cloud():
    """A cloud of 600 000 points spread over a 100 m cube keeps 600 000 of them after 0.5 m voxels; capped, ICP
    sees max_points of them, a seeded subset (the same on every call)."""
    rng = np.random.default_rng(3)
    huge = rng.uniform(0.0, 100.0, (600_000, 3))
    capped = refine_module._downsample(huge, 0.5, False, 5000)
    again = refine_module._downsample(huge, 0.5, False, 5000)
    assert len(capped.points) == 5000
    np.testing.assert_array_equal(np.asarray(capped.points), np.asarray(again.points))
    assert len(refine_module._downsample(huge, 0.5, False, None).points) > 500_000
    with pytest.raises(ValueError, match="refinement.max_points"):
        refine_module.refine(huge[:2000], huge[:2000], np.eye(4), "open3d",
                             {"voxel_size": 0.5, "max_correspondence_distance": 1.0, "max_points": 3})


def test_register_json_reports_the_budget_p_correct_and_the_verdict(doubtful_pair, tmp_path):
    np.save(tmp_path / "source.npy", doubtful_pair.source.astype(np.float32))
    np.save(tmp_path / "target.npy", doubtful_pair.target.astype(np.float32))
    out = subprocess.run([sys.executable, "-m", "flat_ros.cli", "register", str(tmp_path / "source.npy"),
                          str(tmp_path / "target.npy"), "--preset", "outdoor", "--time-budget", "0", "--json"],
                         capture_output=True, text=True, timeout=300, check=False)
    document = json.loads(out.stdout.strip().splitlines()[-1])
    assert document["time_budget_s"] == 0.0 and document["heading_search"]["stopped_by_budget"]
    assert {"p_correct", "accepted", "min_p_correct", "evidence"} <= set(document)
    assert isinstance(document["accepted"], bool)
    bad = subprocess.run([sys.executable, "-m", "flat_ros.cli", "register", "a.npy", "b.npy", "--time-budget", "-1"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 2 and "--time-budget" in bad.stderr


def test_register_json_counts_non_finite_points_and_fails_a_cloud_without_finite_ones(doubtful_pair, tmp_path):
    source = doubtful_pair.source.astype(np.float32)
    np.save(tmp_path / "target.npy", doubtful_pair.target.astype(np.float32))
    np.save(tmp_path / "holes.npy", np.r_[source, np.full((40, 3), np.nan, dtype=np.float32)])
    np.save(tmp_path / "nan.npy", np.full((500, 3), np.nan, dtype=np.float32))
    runs = {}
    for name in ("holes", "nan"):
        runs[name] = subprocess.run([sys.executable, "-m", "flat_ros.cli", "register", str(tmp_path / f"{name}.npy"),
                                     str(tmp_path / "target.npy"), "--preset", "outdoor", "--time-budget", "0",
                                     "--json"], capture_output=True, text=True, timeout=300, check=False)
    holes = json.loads(runs["holes"].stdout.strip().splitlines()[-1])
    assert any(f"40 of its {len(source) + 40} points are not finite" in warning for warning in holes["warnings"])
    failed = json.loads(runs["nan"].stdout.strip().splitlines()[-1])
    assert runs["nan"].returncode == 1 and failed["status"] == "failed" and failed["success"] is False
    assert not failed["accepted"]
    assert "no finite points" in failed["reason"]


def test_the_classical_candidate_sees_capped_clouds():
    """KISS-Matcher gets at most refinement.max_points of a huge cloud (the same seeded subset every call)."""
    registrar = FlatRegistrar("outdoor", use_calibration=False,
                              overrides={"heading_search": {"steep_surfaces": False}})
    huge = np.random.default_rng(4).uniform(0.0, 100.0, (120_000, 3))
    capped = registrar._classical_view(huge)
    assert len(capped) == registrar.cfg["refinement"]["max_points"] == 50_000
    np.testing.assert_array_equal(capped, registrar._classical_view(huge))
    assert len(registrar._classical_view(huge[:1000])) == 1000
