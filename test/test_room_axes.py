"""Room axes: the dominant surface directions of synthetic rooms turned by known rotations, the candidate poses
they give, their settings, and the search's network view of a simulated fragment turned by 120 degrees."""
from __future__ import annotations

import numpy as np
import pytest

from flat_ros.data.simulator import simulate_pair
from flat_ros.evaluation.metrics import registration_rmse, rre_deg, rte
from flat_ros.geometry.transforms import apply_transform, axis_angle_to_matrix, make_transform, rotation_error_deg
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.registration.heading_search import HeadingSearch
from flat_ros.registration.room_axes import (AXIS_SYMMETRIES, RoomAxes, axis_candidates, axis_rotations,
                                             room_axes)

pytestmark = pytest.mark.usefixtures("single_torch_thread")

#: The indoor preset's normal radius (2.5 voxels of 5 cm).
NORMAL_RADIUS = 0.125
#: The opt-in settings the preset's comment gives.
ROOM_AXES = {"cell": 0.1, "views": 1}


def plane(rng: np.random.Generator, origin, u, v, count: int) -> np.ndarray:
    """``count`` points uniform on the parallelogram origin + a u + b v, a, b in [0, 1], with 5 mm noise."""
    a, b = rng.uniform(0, 1, (2, count, 1))
    return np.asarray(origin) + a * np.asarray(u) + b * np.asarray(v) + rng.normal(0, 0.005, (count, 3))


def room(rng: np.random.Generator) -> np.ndarray:
    """A 6 x 4 x 2.5 m room (floor, four walls) with a cabinet against one wall 2-3.2 m along it: no turn of the
    room fits it as the truth does."""
    walls = [((0, 0, 0), (6, 0, 0), (0, 4, 0), 9000), ((0, 0, 0), (6, 0, 0), (0, 0, 2.5), 4000),
             ((0, 4, 0), (6, 0, 0), (0, 0, 2.5), 4000), ((0, 0, 0), (0, 4, 0), (0, 0, 2.5), 3000),
             ((6, 0, 0), (0, 4, 0), (0, 0, 2.5), 3000)]
    cabinet = [((2.0, 0, 0), (1.2, 0, 0), (0, 0, 1.8), 800), ((2.0, 0.6, 0), (1.2, 0, 0), (0, 0, 1.8), 800),
               ((2.0, 0, 0), (0, 0.6, 0), (0, 0, 1.8), 400), ((2.0, 0, 1.8), (1.2, 0, 0), (0, 0.6, 0), 600)]
    parts = [plane(rng, *face) for face in walls + cabinet]
    return np.concatenate(parts)


TURN = make_transform(axis_angle_to_matrix(np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52])
                                           * np.radians(131.0)), np.array([1.5, -0.7, 2.0]))


def test_the_24_symmetries_are_distinct_proper_rotations():
    assert AXIS_SYMMETRIES.shape == (24, 3, 3)
    assert np.allclose(np.linalg.det(AXIS_SYMMETRIES), 1.0)
    assert np.allclose(AXIS_SYMMETRIES @ AXIS_SYMMETRIES.transpose(0, 2, 1), np.eye(3))
    assert len({tuple(G.round().astype(int).ravel()) for G in AXIS_SYMMETRIES}) == 24


def test_one_of_the_axis_rotations_is_the_turn_between_two_views_of_a_room():
    cloud = room(np.random.default_rng(0))
    axes = room_axes(cloud, NORMAL_RADIUS)
    assert axes is not None and np.allclose(axes.T @ axes, np.eye(3), atol=1e-9)
    turned_axes = room_axes(apply_transform(TURN, cloud), NORMAL_RADIUS)
    errors = [rotation_error_deg(R, TURN[:3, :3]) for R in axis_rotations(axes, turned_axes)]
    assert min(errors) < 1.0, min(errors)


def test_the_best_candidate_is_the_pose_between_two_scans_of_a_room():
    """Two scans of the room (points drawn anew), the source turned by 131 degrees about a slanted axis and
    shifted: the best candidate is the truth within a few degrees and two grid cells."""
    source = apply_transform(np.linalg.inv(TURN), room(np.random.default_rng(1)))
    target = room(np.random.default_rng(2))
    candidates = axis_candidates(source, target, 0.1, NORMAL_RADIUS)
    assert len(candidates) == 24 and all(a.score >= b.score for a, b in zip(candidates, candidates[1:]))
    best = candidates[0].T_target_source
    assert rre_deg(best, TURN) < 3.0 and rte(best, TURN) < 0.2, (rre_deg(best, TURN), rte(best, TURN))
    assert 0.0 < candidates[-1].score < candidates[0].score <= 1.0


def test_clouds_without_dominant_directions_give_no_candidate():
    rng = np.random.default_rng(2)
    ball = rng.normal(size=(5000, 3))
    ball /= np.linalg.norm(ball, axis=1, keepdims=True)
    cloud = room(rng)
    assert room_axes(ball, 0.3) is None
    assert axis_candidates(ball, cloud, 0.1, 0.3) == []
    assert axis_candidates(np.zeros((0, 3)), cloud, 0.1, NORMAL_RADIUS) == []
    with pytest.raises(ValueError, match="axis_candidates needs cell > 0"):
        axis_candidates(cloud, cloud, 0.0, NORMAL_RADIUS)


@pytest.mark.parametrize("section, message", [
    ({"cell": 0.1}, "mapping of cell and views"),
    ({"cell": 0.1, "views": 1, "candidates": 3}, "mapping of cell and views"),
    ({"cell": 0.0, "views": 1}, "cell must be > 0"),
    ({"cell": 0.1, "views": 0}, r"views must be an integer in \[1, 24\]"),
    ({"cell": 0.1, "views": 1.5}, "views must be an integer"),
    ({"cell": 0.1, "views": True}, "views must be a number"),
    ({"cell": "fine", "views": 1}, "cell must be a number"),
])
def test_bad_settings_name_the_key(section, message):
    with pytest.raises(ValueError, match=message) as error:
        HeadingSearch.from_config({"heading_search": {"below_confidence": 0.03, "room_axes": section}})
    assert str(error.value).startswith("heading_search.room_axes")


def test_the_indoor_presets_leave_room_axes_off_and_a_section_turns_them_on():
    assert FlatRegistrar("indoor").heading_search.room_axes is None
    assert FlatRegistrar("indoor").heading_search.room_axis_views == 0
    on = FlatRegistrar("indoor", overrides={"heading_search": {"room_axes": ROOM_AXES}})
    assert on.heading_search.room_axes == RoomAxes(cell=0.1, views=1) and on.heading_search.room_axis_views == 1
    assert FlatRegistrar("outdoor").heading_search.room_axes is None


@pytest.fixture(scope="module")
def fragment_pair():
    """A simulated indoor pair (seed 900 100, overlap 50-90 %): the network registers it as given."""
    return simulate_pair("indoor", 900100, (0.5, 0.9))


def test_the_search_registers_a_fragment_turned_by_120_degrees_by_a_room_axis_view(fragment_pair):
    """No classical candidate, no budget: the network misses the pair with its source turned by 120 degrees about a
    tilted axis, and its view of the source turned back by the room axes registers it."""
    R = axis_angle_to_matrix(np.array([1.0, 1.0, 0.0]) / np.sqrt(2) * np.radians(120.0))
    source = fragment_pair.source @ R.T
    truth = fragment_pair.T_target_source @ np.linalg.inv(make_transform(R, np.zeros(3)))
    alone = FlatRegistrar("indoor", overrides={"heading_search": {"below_confidence": 0.0}})
    views_only = FlatRegistrar("indoor", overrides={"heading_search": {"classical": None, "room_axes": ROOM_AXES}},
                               time_budget_s=None, use_calibration=False)
    first = alone.register(source, fragment_pair.target)
    result = views_only.register(source, fragment_pair.target)
    assert registration_rmse(first.T_target_source, truth, source) > 0.2
    assert registration_rmse(result.T_target_source, truth, source) < 0.2, result.warnings
    assert result.heading_search["chosen"] == "room_axes" and result.heading_search["views_run"] == 2
    assert result.timings["room_axes"] > 0.0
    assert any(w.startswith("heading search: RANSAC hypothesis 1 with the source turned to lay its room axes")
               for w in result.warnings)


def test_no_view_is_run_when_the_best_rotation_is_the_network_s_own(fragment_pair):
    """The gate rejects every answer (min_p_correct 1): the search runs on the pair as given, which the network
    registers, and shows the network no turned view, since the room axes agree with its rotation."""
    registrar = FlatRegistrar("indoor", overrides={"heading_search": {"classical": None, "room_axes": ROOM_AXES},
                                                   "min_p_correct": 1.0}, time_budget_s=None)
    result = registrar.register(fragment_pair.source, fragment_pair.target)
    assert registration_rmse(result.T_target_source, fragment_pair.T_target_source, fragment_pair.source) < 0.2
    assert not result.accepted and result.timings["room_axes"] > 0.0
    assert result.heading_search["views_run"] == 1 and result.heading_search["chosen"] == "first"
