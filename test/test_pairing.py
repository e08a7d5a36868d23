"""The ROS-free pairing engine: approximate-time pairing, bounded queues, modes, and the accounting invariant."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flat_ros import pairing
from flat_ros.geometry.transforms import axis_angle_to_matrix, make_transform
from flat_ros.pairing import KeyframePolicy, PairingEngine, StampedCloud, admit_points

POINTS = np.zeros((1, 3))


def cloud(role: str, seconds: float, frame: str = "f") -> StampedCloud:
    return StampedCloud(int(round(seconds * 1e9)), frame, POINTS, role)


def drain(engine: PairingEngine, accept: bool = True) -> list[pairing.Job]:
    """Process every queued job (identity transform), as the node's worker does."""
    jobs = []
    while (job := engine.next_job()) is not None:
        engine.finish(job, np.eye(4), accept)
        jobs.append(job)
    return jobs


def outcomes(engine: PairingEngine, role: str) -> dict[str, int]:
    return engine.accounting().outcomes[role]


def test_pair_mode_pairs_nearest_within_tolerance() -> None:
    engine = PairingEngine("pair", tolerance_s=0.05, queue_size=10)
    engine.submit(cloud("target", 1.00))
    engine.submit(cloud("target", 1.10))
    engine.submit(cloud("source", 1.09))
    jobs = drain(engine)
    assert [(j.source.stamp_ns, j.target.stamp_ns) for j in jobs] == [(1_090_000_000, 1_100_000_000)]
    assert jobs[0].stamp_gap_s == pytest.approx(-0.01)
    # The older target can never be nearer to a later source than the matched one: dropped, counted.
    assert outcomes(engine, "target") == {"no_partner": 1, "registered": 1}
    assert engine.accounting().balanced


def test_out_of_tolerance_source_waits_then_is_dropped() -> None:
    engine = PairingEngine("pair", tolerance_s=0.05, queue_size=10)
    engine.submit(cloud("target", 10.0))
    engine.submit(cloud("source", 10.5))
    # The target is too old for this and every later source; the source waits: a target near 10.5 may come.
    assert engine.accounting().pending == {"source": 1, "target": 0}
    assert outcomes(engine, "target") == {"no_partner": 1}
    engine.submit(cloud("target", 11.0))  # now no target can be within 0.05 s of 10.5
    assert outcomes(engine, "source") == {"no_partner": 1}
    assert outcomes(engine, "target") == {"no_partner": 1}
    assert drain(engine) == []
    counts = engine.accounting()
    assert counts.pending == {"source": 0, "target": 1} and counts.balanced


def test_source_waits_for_a_late_target() -> None:
    engine = PairingEngine("pair", tolerance_s=0.05, queue_size=10)
    engine.submit(cloud("source", 5.0))
    assert drain(engine) == []
    engine.submit(cloud("target", 5.02))
    assert len(drain(engine)) == 1


def test_full_queue_keeps_the_newest() -> None:
    engine = PairingEngine("latest_target", queue_size=3)
    engine.submit(cloud("target", 1.0))
    for k in range(10):
        engine.submit(cloud("source", 2.0 + k))
    jobs = drain(engine)
    assert [j.source.stamp_ns for j in jobs] == [int((2.0 + k) * 1e9) for k in (7, 8, 9)]
    assert outcomes(engine, "source") == {"queue_full": 7, "registered": 3}
    counts = engine.accounting()
    assert counts.received["source"] == 10 and counts.balanced


def test_pair_queue_overflow_drops_both_halves_of_a_pair() -> None:
    engine = PairingEngine("pair", tolerance_s=0.01, queue_size=2)
    for k in range(5):
        engine.submit(cloud("target", float(k + 1)))
        engine.submit(cloud("source", float(k + 1)))
    assert len(drain(engine)) == 2
    assert outcomes(engine, "source") == {"queue_full": 3, "registered": 2}
    assert outcomes(engine, "target") == {"queue_full": 3, "registered": 2}


def test_stamp_and_frame_anomalies_are_refused_with_reasons() -> None:
    engine = PairingEngine("pair", expected_frames={"source": "lidar"})
    assert engine.submit(cloud("source", 0.0, "lidar")) == pairing.STAMP_ZERO
    assert engine.submit(cloud("source", 2.0, "lidar")) == ""
    assert engine.submit(cloud("source", 2.0, "lidar")) == pairing.STAMP_NOT_INCREASING
    assert engine.submit(cloud("source", 1.0, "lidar")) == pairing.STAMP_NOT_INCREASING
    assert engine.submit(cloud("source", 3.0, "camera")) == pairing.FRAME_MISMATCH
    assert engine.submit(cloud("target", 3.0, "")) == pairing.FRAME_MISMATCH
    engine.drop_input("target", pairing.MALFORMED)
    assert outcomes(engine, "source") == {"stamp_zero": 1, "stamp_not_increasing": 2, "frame_mismatch": 1}
    assert outcomes(engine, "target") == {"frame_mismatch": 1, "malformed": 1}
    assert engine.accounting().balanced


def test_latest_target_accounts_superseded_targets() -> None:
    engine = PairingEngine("latest_target", queue_size=5)
    assert engine.submit(cloud("source", 0.5)) == ""
    assert outcomes(engine, "source") == {"no_target": 1}
    engine.submit(cloud("target", 1.0))
    engine.submit(cloud("target", 2.0))  # the first was never used
    engine.submit(cloud("source", 3.0))
    engine.submit(cloud("target", 4.0))  # the second is still needed by a queued job
    assert outcomes(engine, "target") == {"superseded": 1}
    jobs = drain(engine)
    assert jobs[0].target.stamp_ns == 2_000_000_000
    assert outcomes(engine, "target") == {"superseded": 1, "registered": 1}
    counts = engine.accounting()
    assert counts.pending["target"] == 1 and counts.balanced


def test_sequential_keyframes_by_distance_and_accumulated_pose() -> None:
    engine = PairingEngine("sequential", queue_size=10, keyframe_policy=KeyframePolicy(0.5, 0.0, 0))
    step = make_transform(np.eye(3), np.array([0.3, 0.0, 0.0]))
    for k in range(4):
        engine.submit(cloud("source", 1.0 + k, "lidar"))
    poses, targets = [], []
    while (job := engine.next_job()) is not None:
        targets.append(job.target.stamp_ns)
        # ground truth: scan k sits at 0.3 k m; relative to its keyframe
        relative = np.linalg.inv(job.world_T_keyframe) @ make_transform(np.eye(3), np.array(
            [0.3 * (job.source.stamp_ns / 1e9 - 1.0), 0.0, 0.0]))
        poses.append(engine.finish(job, relative, True))
    # scan 1 moved 0.3 m (< 0.5: no keyframe), scan 2 moved 0.6 m from scan 0: new keyframe, scan 3 uses it.
    assert targets == [1_000_000_000, 1_000_000_000, 3_000_000_000]
    np.testing.assert_allclose([p[0, 3] for p in poses], [0.3, 0.6, 0.9])
    assert np.allclose(step[:3, :3], poses[0][:3, :3])
    assert outcomes(engine, "source") == {"keyframe": 1, "registered": 3}


def test_sequential_rejected_result_keeps_keyframe_and_pose() -> None:
    engine = PairingEngine("sequential", keyframe_policy=KeyframePolicy(0.0, 0.0, 0))
    for k in range(3):
        engine.submit(cloud("source", 1.0 + k))
    first = engine.next_job()
    assert first is not None and engine.finish(first, np.eye(4), accepted=False) is None
    second = engine.next_job()
    assert second is not None and second.target.stamp_ns == 1_000_000_000


def test_sequential_frame_must_not_change() -> None:
    engine = PairingEngine("sequential")
    assert engine.submit(cloud("source", 1.0, "lidar")) == ""
    assert engine.submit(cloud("source", 2.0, "camera")) == pairing.FRAME_MISMATCH
    with pytest.raises(ValueError, match="consumes source"):
        engine.submit(cloud("target", 3.0))


def test_reset_drops_waiting_inputs_and_restarts_streams() -> None:
    engine = PairingEngine("pair", tolerance_s=0.01)
    engine.submit(cloud("source", 5.0))
    engine.submit(cloud("target", 7.0))
    engine.submit(cloud("source", 7.0))
    assert engine.reset() == 2  # the pair in the job queue, and nothing else waits
    assert engine.submit(cloud("source", 1.0)) == ""  # stamps may start over after a reset
    counts = engine.accounting()
    assert counts.outcomes["source"] == {"no_partner": 1, "reset": 1}
    assert counts.outcomes["target"] == {"reset": 1}
    assert counts.balanced


def test_keyframe_policy() -> None:
    policy = KeyframePolicy(distance=1.0, angle_deg=10.0, count=3)
    turn = make_transform(axis_angle_to_matrix(np.array([0, 0, np.radians(12)])), np.zeros(3))
    assert policy.is_new_keyframe(turn, 1)
    assert policy.is_new_keyframe(make_transform(np.eye(3), np.array([1.0, 0, 0])), 1)
    assert not policy.is_new_keyframe(np.eye(4), 2)
    assert policy.is_new_keyframe(np.eye(4), 3)
    assert KeyframePolicy(0.0, 0.0, 0).is_new_keyframe(np.eye(4), 0)
    with pytest.raises(ValueError, match="keyframe thresholds"):
        KeyframePolicy(distance=-1.0)


def test_admit_points() -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(100, 3))
    points[::10] = np.nan
    kept, reason, capped = admit_points(points, 10, 0, rng)
    assert reason == "" and not capped and kept.shape == (90, 3) and np.isfinite(kept).all()
    kept, _, capped = admit_points(points, 10, 20, rng)
    assert capped and kept.shape == (20, 3)
    assert admit_points(np.full((5, 3), np.nan), 1, 0, rng)[1] == pairing.EMPTY_CLOUD
    assert admit_points(points[:5], 10, 0, rng)[1] == pairing.TOO_FEW_POINTS
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        admit_points(np.zeros((4, 2)), 1, 0, rng)


def test_unknown_mode_is_an_error() -> None:
    with pytest.raises(ValueError, match="unknown pairing mode 'odometry'"):
        PairingEngine("odometry")


events = st.lists(st.tuples(st.sampled_from(["source", "target", "work", "reset"]),
                            st.floats(min_value=-0.5, max_value=20.0)), max_size=60)


@settings(max_examples=150, deadline=None)
@given(mode=st.sampled_from(pairing.MODES), queue_size=st.integers(1, 4),
       tolerance=st.floats(0.0, 1.0), script=events)
def test_every_input_is_accounted_for(mode: str, queue_size: int, tolerance: float,
                                      script: list[tuple[str, float]]) -> None:
    engine = PairingEngine(mode, tolerance_s=tolerance, queue_size=queue_size)
    for action, seconds in script:
        if action == "work":
            drain(engine, accept=seconds > 5)
        elif action == "reset":
            engine.reset()
        elif action in engine.roles():
            engine.submit(cloud(action, round(seconds, 2)))
        assert engine.accounting().balanced
    drain(engine)
    counts = engine.accounting()
    assert counts.balanced
    assert counts.pending["source"] <= queue_size
