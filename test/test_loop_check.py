"""Loop-closure checking: precision / recall / PR curve / 100%-precision threshold on candidates with known truth,
candidate files by index and by stamp, and loop-check end to end on a simulated drive that closes its loop."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from flat_ros.bags.ground_truth import relative_transform
from flat_ros.bags.reader import BagReader
from flat_ros.cli import main
from flat_ros.bags.sequence_bag import BagLayout, write_sequence_bag
from flat_ros.evaluation.bag_eval import PairRecord
from flat_ros.evaluation.loop_closure import AcceptancePolicy, decide, pr_curve, precision_recall, read_candidates

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _record(number: int, confidence: float, overlap: float, correct: bool, status: str = "ok",
            inliers: int = 100) -> PairRecord:
    return PairRecord(pair=number, target_index=number, source_index=number + 10, target_stamp_ns=0,
                      source_stamp_ns=1, time_gap_s=1.0, status=status, reason="" if status == "ok" else "failed",
                      confidence=confidence, inliers=inliers, inlier_ratio=0.5, inlier_rmse=0.1,
                      num_correspondences=200, seconds=0.1, wall_seconds=0.1, timings={}, T_est=np.eye(4).tolist(),
                      T_gt=np.eye(4).tolist(), distance_m=1.0, overlap=overlap, correct=correct)


@pytest.fixture
def known_candidates() -> list[PairRecord]:
    """Five true loops (overlap 0.6) and one false one (overlap 0.05), with known outcomes."""
    return [_record(0, 0.9, 0.6, True),     # true loop, correct: a true positive whenever accepted
            _record(1, 0.7, 0.6, True),
            _record(2, 0.6, 0.05, False),   # not a loop: accepting it is a false positive
            _record(3, 0.5, 0.6, False),    # a true loop with a wrong transform: also a false positive
            _record(4, 0.4, 0.6, True),
            _record(5, 0.0, 0.6, False, status="failed", inliers=0)]   # a missed loop


def test_precision_and_recall_at_chosen_thresholds(known_candidates):
    everything = precision_recall(decide(known_candidates, AcceptancePolicy(0.0, 0)))
    assert (everything["true_loops"], everything["accepted"], everything["true_positives"],
            everything["false_positives"], everything["false_negatives"]) == (5, 5, 3, 2, 2)
    assert everything["precision"] == pytest.approx(3 / 5) and everything["recall"] == pytest.approx(3 / 5)
    strict = precision_recall(decide(known_candidates, AcceptancePolicy(0.65, 0)))
    assert strict["precision"] == 1.0 and strict["recall"] == pytest.approx(2 / 5)
    nothing = precision_recall(decide(known_candidates, AcceptancePolicy(0.95, 0)))
    assert nothing["accepted"] == 0 and nothing["precision"] is None and nothing["recall"] == 0.0
    by_inliers = decide(known_candidates, AcceptancePolicy(0.0, 101))
    assert not any(d.accepted for d in by_inliers) and by_inliers[0].reason == "below the acceptance thresholds"


def test_is_loop_flags_override_the_overlap_rule(known_candidates):
    flags = [None, None, True, None, None, False]
    decisions = decide(known_candidates, AcceptancePolicy(), flags=flags)
    assert [d.true_loop for d in decisions] == [True, True, True, True, True, False]
    with pytest.raises(ValueError, match="2 is_loop flags for 6"):
        decide(known_candidates, AcceptancePolicy(), flags=[True, False])


def test_pr_curve_and_the_threshold_that_keeps_precision_at_100(known_candidates):
    policy = AcceptancePolicy()
    curve = pr_curve(known_candidates, decide(known_candidates, policy), policy)
    np.testing.assert_allclose(curve.thresholds, [0.9, 0.7, 0.6, 0.5, 0.4])
    np.testing.assert_allclose(curve.precision, [1, 1, 2 / 3, 2 / 4, 3 / 5])
    np.testing.assert_allclose(curve.recall, [1 / 5, 2 / 5, 2 / 5, 2 / 5, 3 / 5])
    assert curve.full_precision_threshold == 0.7 and curve.full_precision_recall == pytest.approx(2 / 5)
    # a false positive tied with the best candidate: no threshold separates them
    tied = [_record(0, 0.9, 0.6, True), _record(1, 0.9, 0.01, False), _record(2, 0.3, 0.6, True)]
    curve = pr_curve(tied, decide(tied, policy), policy)
    assert curve.full_precision_threshold is None and curve.full_precision_recall is None


def test_precision_needs_ground_truth():
    record = _record(0, 0.5, 0.6, True)
    record.T_gt, record.overlap = None, None
    with pytest.raises(ValueError, match="need ground truth"):
        precision_recall(decide([record], AcceptancePolicy()))


@pytest.fixture(scope="module")
def loop_drive(tmp_path_factory):
    """A 26-scan drive 4 m a step around a ~91 m street loop, so its last scans revisit its first."""
    from flat_ros.data.sensors import SpinningLidar
    from flat_ros.data.simulator import simulate_drive

    sim = simulate_drive(2, 26, 4.0, lidar=SpinningLidar(beams=16, azimuth_steps=512))
    assert sim.meta["closes_loop"]
    stamps = np.round(np.asarray(sim.stamps) * 1e9).astype(np.int64)
    path = tmp_path_factory.mktemp("loop") / "bag"
    write_sequence_bag(path, sim.scans, stamps, np.stack(sim.poses), BagLayout(), "mcap", "loop drive")
    return path, sim, stamps


def _candidates(sim, count: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """The ``count`` closest revisits (10+ scans apart) and ``count`` pairs on opposite sides of the loop."""
    positions = np.stack(sim.poses)[:, :3, 3]
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    pairs = [(t, s) for s in range(len(positions)) for t in range(s - 10)]
    revisits = sorted(pairs, key=lambda p: distance[p])[:count]
    far = sorted(pairs, key=lambda p: -distance[p])[:count]
    return revisits, far


def test_loop_check_from_a_candidates_file(loop_drive, tmp_path, capsys):
    bag, sim, _ = loop_drive
    revisits, far = _candidates(sim, 3)
    with open(tmp_path / "candidates.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["target", "source"])
        writer.writerows(revisits + far)
    assert main(["loop-check", str(bag), "--candidates", str(tmp_path / "candidates.csv"), "--gt-topic",
                 "/ground_truth", "--method", "fpfh_ransac", "--preset", "outdoor", "--out", str(tmp_path / "out"),
                 "--no-progress"]) == 0
    assert "6 candidates" in capsys.readouterr().out
    decisions = json.loads((tmp_path / "out" / "decisions.json").read_text())
    summary = json.loads((tmp_path / "out" / "loop_summary.json").read_text())
    assert [(d["target_index"], d["source_index"]) for d in decisions] == revisits + far
    assert [d["true_loop"] for d in decisions] == [True] * 3 + [False] * 3
    good = [d["accepted"] and d["true_loop"] and d["correct_transform"] for d in decisions]
    assert [d["true_positive"] for d in decisions] == good
    assert all(d["correct_transform"] == (d["rre_deg"] < 5.0 and d["rte_m"] < 2.0 and d["reason"] == "")
               for d in decisions)
    accepted = sum(d["accepted"] for d in decisions)
    counts = summary["at_thresholds"]
    assert counts["true_positives"] == sum(good) and counts["false_positives"] == accepted - sum(good)
    assert counts["true_loops"] == 3 and counts["recall"] == pytest.approx(sum(good) / 3)
    assert sum(good) >= 2                     # FPFH + RANSAC closes most of the revisits
    threshold = summary["full_precision_confidence"]
    assert threshold is not None
    # with --min-confidence 0 every registered candidate is accepted; above the threshold all of them are good
    assert all(is_good for d, is_good in zip(decisions, good) if d["accepted"] and d["confidence"] >= threshold)
    kept = sum(g and d["confidence"] >= threshold for g, d in zip(good, decisions))
    assert summary["full_precision_recall"] == pytest.approx(kept / 3)
    assert (tmp_path / "out" / "pr_curve.png").read_bytes()[:8] == PNG_MAGIC


def test_candidates_by_stamp_in_json_match_candidates_by_index(loop_drive, tmp_path):
    bag, sim, stamps = loop_drive
    revisits, far = _candidates(sim, 2)
    rows = [{"target_stamp": stamps[t] * 1e-9, "source_stamp": stamps[s] * 1e-9, "is_loop": t in (0, 1)}
            for t, s in revisits + far]
    (tmp_path / "c.json").write_text(json.dumps(rows))
    with BagReader(bag) as reader:
        frames = reader.read_clouds().frames
    pairs, flags = read_candidates(tmp_path / "c.json", frames, frames)
    assert [(p.target, p.source) for p in pairs] == revisits + far
    assert flags == [t in (0, 1) for t, _ in revisits + far]
    (tmp_path / "bad.csv").write_text("target,source\n0,99\n")
    with pytest.raises(ValueError, match="no usable cloud with index 99"):
        read_candidates(tmp_path / "bad.csv", frames, frames)
    (tmp_path / "late.json").write_text(json.dumps([{"target": 0, "source_stamp": 1e6}]))
    with pytest.raises(ValueError, match="no cloud within"):
        read_candidates(tmp_path / "late.json", frames, frames)


def test_loop_check_by_the_radius_policy(loop_drive, tmp_path):
    bag, sim, stamps = loop_drive
    assert main(["loop-check", str(bag), "--gt-topic", "/ground_truth", "--loop-radius", "3", "--loop-min-gap",
                 "5", "--method", "fpfh_ransac", "--preset", "outdoor", "--min-confidence", "0.3",
                 "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    decisions = json.loads((tmp_path / "out" / "decisions.json").read_text())
    assert decisions, "a drive that closes its loop has revisits within 3 m"
    for decision in decisions:
        t, s = decision["target_index"], decision["source_index"]
        assert np.linalg.norm(relative_transform(sim.poses[t], sim.poses[s])[:3, 3]) <= 3.0
        assert (stamps[s] - stamps[t]) * 1e-9 >= 5.0
        assert decision["accepted"] == (decision["confidence"] >= 0.3 and decision["reason"] == "")


def test_loop_check_holds_flat_to_its_default_gate_unless_told_otherwise():
    from flat_ros.commands.loop_check import p_correct_gate
    from flat_ros.registration.factory import build_registrar
    flat = build_registrar("flat", preset="outdoor")
    assert 0.5 < flat.min_p_correct < 1.0
    assert p_correct_gate(-1.0, flat) == flat.min_p_correct
    assert p_correct_gate(0.0, flat) == 0.0 and p_correct_gate(0.3, flat) == 0.3
    assert p_correct_gate(-1.0, build_registrar("fpfh_ransac", preset="outdoor")) == 0.0
