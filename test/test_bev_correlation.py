"""Bird's-eye correlation: its candidates on a synthetic plan of walls and poles turned and shifted by known poses,
its settings, and the search's use of it on a simulator pair turned by a large yaw."""
from __future__ import annotations

import math
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from synthetic_clouds import turned_about_z

from flat_ros.data.simulator import simulate_pair
from flat_ros.evaluation.metrics import rre_deg, rte
from flat_ros.registration import bev_correlation
from flat_ros.registration.bev_correlation import BevCorrelation, bev_candidates, occupancy, support
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.registration.heading_search import HeadingSearch, yaw_rotation

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def plan_of_walls(rng: np.random.Generator) -> np.ndarray:
    """Points on 12 walls of random length and direction and 30 poles, 0-3 m high, within 40 m of the origin."""
    parts = []
    for _ in range(12):
        start = rng.uniform(-35, 35, 2)
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        along = rng.uniform(0, rng.uniform(5, 25), 300)
        xy = start + along[:, None] * direction
        parts.append(np.c_[xy, rng.uniform(0, 3, 300)])
    for centre in rng.uniform(-35, 35, (30, 2)):
        parts.append(np.c_[centre + rng.normal(0, 0.1, (20, 2)), rng.uniform(0, 3, 20)])
    return np.concatenate(parts)


def pose(yaw_deg: float, shift: tuple[float, float]) -> np.ndarray:
    """T_target_source: a yaw about z and a shift in x, y."""
    T = np.eye(4)
    T[:3, :3] = yaw_rotation(yaw_deg)
    T[:2, 3] = shift
    return T


@pytest.mark.parametrize("yaw_deg, shift", [(0.0, (12.0, -7.0)), (137.0, (-4.0, 9.5)), (182.5, (20.0, 3.0))])
def test_the_best_candidate_is_the_pose_within_a_cell_and_half_a_step(yaw_deg, shift):
    rng = np.random.default_rng(3)
    target = plan_of_walls(rng)
    truth = pose(yaw_deg, shift)
    seen = target[np.linalg.norm(target[:, :2] - truth[:2, 3], axis=1) < 30.0]   # what the source's sensor sees
    source = (seen - truth[:3, 3]) @ truth[:3, :3] + rng.normal(0, 0.05, seen.shape)
    candidates = bev_candidates(source, target, cell=0.5, yaw_step_deg=5.0, count=4)
    best = candidates[0].T_target_source
    assert rre_deg(best, truth) <= 2.5 + 1e-6 and rte(best, truth) <= 1.5, (rre_deg(best, truth), rte(best, truth))
    assert len(candidates) == 4 and all(a.score >= b.score for a, b in zip(candidates, candidates[1:]))
    assert 0.0 < candidates[-1].score < candidates[0].score <= 1.0


def test_candidates_are_distinct_poses():
    rng = np.random.default_rng(5)
    target = plan_of_walls(rng)
    candidates = bev_candidates(target, target, cell=0.5, yaw_step_deg=10.0, count=6)
    for i, a in enumerate(candidates):
        for b in candidates[i + 1:]:
            apart = (rre_deg(a.T_target_source, b.T_target_source) > 10.0
                     or rte(a.T_target_source, b.T_target_source) > 2.0)
            assert apart


def test_empty_clouds_give_no_candidate_and_bad_settings_are_refused():
    cloud = plan_of_walls(np.random.default_rng(1))
    assert bev_candidates(np.zeros((0, 3)), cloud, 0.5, 5.0, 3) == []
    for cell, step, count in ((0.0, 5.0, 3), (0.5, 0.0, 3), (0.5, 200.0, 3), (0.5, 5.0, 0)):
        with pytest.raises(ValueError, match="bev_candidates needs"):
            bev_candidates(cloud, cloud, cell, step, count)


def test_the_grid_is_bounded_whatever_the_extent(monkeypatch):
    """A point 10 km away does not grow the FFT past MAX_GRID_CELLS: it falls outside the grid and is left out."""
    sides = []
    real_occupancy = bev_correlation.occupancy

    def recording(xy, cell, side):
        sides.append(side)
        return real_occupancy(xy, cell, side)

    monkeypatch.setattr(bev_correlation, "occupancy", recording)
    cloud = np.r_[plan_of_walls(np.random.default_rng(2)), [[10_000.0, 0.0, 1.0]]]
    assert bev_candidates(cloud, cloud, 0.5, 30.0, 1)
    assert set(sides) == {bev_correlation.MAX_GRID_CELLS}
    grid = occupancy(np.array([[0.1, 0.1], [0.2, 0.2], [-0.6, 0.0], [1e4, 0.0]]), 0.5, 8)
    assert grid.sum() == 2.0 and grid[4, 4] == 1.0 and grid[2, 4] == 1.0


def test_support_pairs_the_source_points_near_the_target():
    target = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    source = np.array([[0.1, 0.0, 0.0], [3.0, 0.0, 0.0], [4.8, 0.0, 0.0]])
    corr = support(source, cKDTree(target), np.eye(4), radius=0.5)
    assert len(corr) == 2
    np.testing.assert_allclose(corr.target, target)
    np.testing.assert_allclose(corr.scores, [0.8, 0.6])


@pytest.mark.parametrize("section, message", [
    ({"cell": 0.5, "yaw_step_deg": 5}, "mapping of cell, yaw_step_deg and candidates"),
    ({"cell": 0.5, "yaw_step_deg": 5, "candidates": 6, "extra": 1}, "mapping of cell"),
    ({"cell": -1, "yaw_step_deg": 5, "candidates": 6}, "cell must be > 0"),
    ({"cell": 0.5, "yaw_step_deg": 270, "candidates": 6}, r"yaw_step_deg must be in \(0, 180\]"),
    ({"cell": 0.5, "yaw_step_deg": 5, "candidates": True}, "candidates must be a number"),
    ({"cell": 0.5, "yaw_step_deg": 5, "candidates": 2.5}, "candidates must be an integer"),
    ({"cell": 0.5, "yaw_step_deg": 5, "candidates": 99}, r"candidates must be an integer in \[1, 20\]"),
    ({"cell": "big", "yaw_step_deg": 5, "candidates": 6}, "cell must be a number"),
])
def test_bad_settings_name_the_key(section, message):
    with pytest.raises(ValueError, match=message) as error:
        HeadingSearch.from_config({"heading_search": {"below_confidence": 0.03, "bev_correlation": section}})
    assert str(error.value).startswith("heading_search.bev_correlation")


def test_the_outdoor_preset_weighs_bev_candidates_and_null_turns_them_off():
    shipped = FlatRegistrar("outdoor").heading_search.bev
    assert shipped == BevCorrelation(cell=0.5, yaw_step_deg=5.0, candidates=6)
    off = FlatRegistrar("outdoor", overrides={"heading_search": {"bev_correlation": None}})
    assert off.heading_search.bev is None
    assert FlatRegistrar("indoor").heading_search.bev is None


@pytest.fixture(scope="module")
def turned_pair():
    """A KITTI-protocol test pair (seed 1 300 008), its source turned by 150 degrees: the network alone misses it."""
    return turned_about_z(simulate_pair("outdoor", 1300008, (0.1, 0.95), separation_range_m=(10, 15)), 150.0)


def test_the_search_registers_a_turned_pair_by_a_bev_candidate_alone(turned_pair):
    """An untrained network (the shipped one registers this pair itself), no classical candidate, no turned or
    scaled network view, one hypothesis, no budget: the bird's-eye candidates alone register the pair, and the
    result says which answer was kept and what it cost."""
    untrained = {"weights": None}
    only_bev = {**untrained, "heading_search": {"classical": None, "angles_deg": [], "scales": [], "hypotheses": 1,
                                                "below_confidence": 1.0}}
    torch.manual_seed(0)
    first = FlatRegistrar("outdoor", overrides=untrained, time_budget_s=0.0, use_calibration=False).register(
        turned_pair.source, turned_pair.target)
    torch.manual_seed(0)
    result = FlatRegistrar("outdoor", overrides=only_bev, time_budget_s=None, use_calibration=False).register(
        turned_pair.source, turned_pair.target)
    truth = turned_pair.T_target_source
    assert not (rre_deg(first.T_target_source, truth) < 5 and rte(first.T_target_source, truth) < 2)
    assert rre_deg(result.T_target_source, truth) < 5 and rte(result.T_target_source, truth) < 2, result.warnings
    assert result.heading_search["chosen"] == "bev_correlation" and result.timings["bev_correlation"] > 0.0
    assert any(w.startswith("heading search: the bev_correlation estimate, refined,") for w in result.warnings)
    assert result.evidence["log_inliers"] > math.log1p(50)   # its support: source points laid onto the target
