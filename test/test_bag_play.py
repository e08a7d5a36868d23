"""bag-play against the live node in-process over Fast DDS: the same pairs give the same transforms and the same
summary as bag-eval (sequential mode), loop candidates checked through a pair-mode node (a candidates file that
revisits a source included), the node's outputs recorded into a bag, and clear errors for nodes and bags that a
replay cannot drive."""
from __future__ import annotations

import csv
import json
import threading

import numpy as np
import pytest

from flat_ros.bags.reader import BagReader
from flat_ros.cli import main
from flat_ros.bags.sequence_bag import BagLayout, write_sequence_bag

pytestmark = pytest.mark.ros

NAMESPACE = "/play"
NODE_BASE = f"{NAMESPACE}/flat_registration_node"
#: Bag stamps start here (seconds since the epoch), as recorded bags do; the simulator's start at 0.
EPOCH_S = 1_700_000_000
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: How far two runs of FPFH + RANSAC on the same pair may land apart: open3d's parallel RANSAC draws its hypotheses
#: in an order that depends on thread scheduling, so estimates agree to about its accuracy, not to the last bit
#: (a clean-clone CI run saw 2.6 degrees between two estimates of one pair). The bound is the KITTI criterion the
#: verdicts use; which pairs were registered is checked exactly, by their indices and verdicts.
SAME_ROTATION_DEG = 5.0
SAME_TRANSLATION_M = 2.0


def assert_same_estimate(T_a, T_b) -> None:
    """Two estimates of one pair agree within the registrar's run-to-run spread."""
    from flat_ros.geometry.transforms import rotation_error_deg, translation_error

    T_a, T_b = np.asarray(T_a), np.asarray(T_b)
    assert rotation_error_deg(T_a[:3, :3], T_b[:3, :3]) < SAME_ROTATION_DEG
    assert translation_error(T_a[:3, 3], T_b[:3, 3]) < SAME_TRANSLATION_M


def _drive_bag(path, seed: int, scans: int, spacing: float):
    from flat_ros.data.sensors import SpinningLidar
    from flat_ros.data.simulator import simulate_drive

    sim = simulate_drive(seed, scans, spacing, lidar=SpinningLidar(beams=16, azimuth_steps=512))
    stamps = np.round((np.asarray(sim.stamps) + EPOCH_S) * 1e9).astype(np.int64)
    write_sequence_bag(path, sim.scans, stamps, np.stack(sim.poses), BagLayout(), "sqlite3", "bag-play test")
    return sim, stamps


@pytest.fixture(scope="module")
def short_drive(tmp_path_factory):
    """Six scans 2 m apart (16 beams, ~5.8k points a scan)."""
    path = tmp_path_factory.mktemp("short") / "bag"
    sim, stamps = _drive_bag(path, 5, 6, 2.0)
    return path, sim, stamps


@pytest.fixture(scope="module")
def loop_drive(tmp_path_factory):
    """26 scans 4 m apart around a ~91 m loop: the last scans revisit the first."""
    path = tmp_path_factory.mktemp("loop") / "bag"
    sim, stamps = _drive_bag(path, 2, 26, 4.0)
    assert sim.meta["closes_loop"]
    return path, sim, stamps


class LiveNode:
    """A RegistrationNode (fpfh_ransac at the outdoor voxel, reliable inputs) spinning in the test's context."""

    def __init__(self, context, **overrides):
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.parameter import Parameter

        from flat_ros.ros.node import RegistrationNode

        params = {"method": "fpfh_ransac", "preset": "outdoor", "voxel_size": 0.5, "diagnostics_period": 0.2,
                  **{f"qos_overrides.{NODE_BASE}/{role}.subscription.reliability": "reliable"
                     for role in ("source", "target")}, **overrides}
        self.node = RegistrationNode(context=context, namespace=NAMESPACE,
                                     parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        self.executor = MultiThreadedExecutor(num_threads=4, context=context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def close(self):
        self.executor.shutdown(timeout_sec=5.0)
        self.thread.join(timeout=5.0)
        self.node.destroy_node()


@pytest.fixture
def live_node(ros_context):
    """``start(**parameters)`` starts a node in the test's domain; all are stopped afterwards."""
    started = []

    def start(**overrides):
        started.append(LiveNode(ros_context, **overrides))
        return started[-1].node

    yield start
    for node in started:
        node.close()


def _play(bag, out, context, *extra: str) -> int:
    return main(["bag-play", str(bag), "--gt-topic", "/ground_truth", "--node-namespace", NAMESPACE,
                 "--domain-id", str(context.get_domain_id()), "--out", str(out), "--no-progress", "--timeout", "30",
                 *extra])


SEQUENTIAL = {"mode": "sequential", "keyframe_distance": 0.0, "keyframe_angle_deg": 0.0, "keyframe_count": 0}


def test_bag_play_through_a_sequential_node_matches_bag_eval(short_drive, live_node, ros_context, tmp_path, capsys):
    bag, sim, stamps = short_drive
    node = live_node(**SEQUENTIAL)
    assert main(["bag-eval", str(bag), "--gt-topic", "/ground_truth", "--method", "fpfh_ransac", "--preset",
                 "outdoor", "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    assert _play(bag, tmp_path / "play", ros_context) == 0
    printed = capsys.readouterr().out
    assert "registration recall" in printed and "5 requests, 0 without a result" in printed

    eval_summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    play_summary = json.loads((tmp_path / "play" / "summary.json").read_text())
    assert play_summary.keys() == eval_summary.keys()
    assert play_summary["pairs"] == eval_summary["pairs"] == 5
    assert play_summary["registration_recall"] == eval_summary["registration_recall"] >= 0.8
    assert "node /play/flat_registration_node" in play_summary["method"]
    eval_pairs = json.loads((tmp_path / "eval" / "pairs.json").read_text())
    play_pairs = json.loads((tmp_path / "play" / "pairs.json").read_text())
    for direct, through_node in zip(eval_pairs, play_pairs):
        assert (direct["target_index"], direct["source_index"]) == (through_node["target_index"],
                                                                    through_node["source_index"])
        assert_same_estimate(through_node["T_est"], direct["T_est"])
        assert through_node["correct"] == direct["correct"]
    for name in ("trajectory.png", "error_histograms.png", "error_vs_distance.png"):
        assert (tmp_path / "play" / name).read_bytes()[:8] == PNG_MAGIC

    # The node's own outputs, as published: stamped with each source's bag stamp, in the target's frame.
    with BagReader(tmp_path / "play" / "node_bag") as recording:
        skipped: list = []
        poses = [m.message for m in recording.messages([f"{NODE_BASE}/pose"], skipped)]
        clouds = [m.message for m in recording.messages([f"{NODE_BASE}/correspondences"], skipped)]
        verdicts = [m.message for m in recording.messages([f"{NODE_BASE}/quality"], skipped)]
        topics = recording.topics
    assert not skipped and "/diagnostics" in topics
    assert len(poses) == len(clouds) == len(verdicts) == 5
    assert [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in poses] == list(stamps[1:])
    assert all(p.header.frame_id == "lidar" for p in poses)
    assert [c.width for c in clouds] == [r["num_correspondences"] for r in play_pairs]

    report = json.loads((tmp_path / "play" / "node.json").read_text())
    assert report["settings"]["mode"] == "sequential" and report["without_result"] == 0
    counts = node.engine.accounting()
    assert counts.outcomes["source"] == {"registered": 5, "keyframe": 1} and counts.balanced


def test_loop_check_through_a_pair_mode_node(loop_drive, live_node, ros_context, tmp_path, capsys):
    bag, sim, _ = loop_drive
    live_node(mode="pair", min_inliers=10)
    positions = np.stack(sim.poses)[:, :3, 3]
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    revisits = sorted(((t, s) for s in range(26) for t in range(s - 10)), key=lambda p: distance[p])[:3]
    far = [(0, 13), (5, 20)]
    # scan 24 twice (two targets for one source), and sources out of order: requests are re-stamped to increase
    candidates = revisits + far + [(revisits[0][0] + 1, revisits[0][1])]
    with open(tmp_path / "candidates.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["target", "source"])
        writer.writerows(candidates)
    assert _play(bag, tmp_path / "play", ros_context, "--loop-check", "--candidates",
                 str(tmp_path / "candidates.csv")) == 0
    printed = capsys.readouterr().out
    assert f"{len(candidates)} loop candidates" in printed and "precision" in printed
    assert main(["loop-check", str(bag), "--gt-topic", "/ground_truth", "--candidates",
                 str(tmp_path / "candidates.csv"), "--method", "fpfh_ransac", "--preset", "outdoor",
                 "--min-inliers", "10", "--out", str(tmp_path / "direct"), "--no-progress"]) == 0

    through_node = json.loads((tmp_path / "play" / "decisions.json").read_text())
    direct = json.loads((tmp_path / "direct" / "decisions.json").read_text())
    assert [(d["target_index"], d["source_index"]) for d in through_node] == candidates
    assert [d["true_loop"] for d in through_node] == [d["true_loop"] for d in direct]
    assert sum(d["true_positive"] for d in through_node) >= 2      # the node closes most revisits
    for node_decision, direct_decision in zip(through_node, direct):
        if node_decision["accepted"] and direct_decision["accepted"]:
            assert_same_estimate(node_decision["T_target_source"], direct_decision["T_target_source"])
        if not node_decision["accepted"]:
            assert node_decision["reason"].startswith("rejected by the node")
    summary = json.loads((tmp_path / "play" / "loop_summary.json").read_text())
    assert summary["at_thresholds"]["true_loops"] == sum(d["true_loop"] for d in direct)
    assert (tmp_path / "play" / "pr_curve.png").read_bytes()[:8] == PNG_MAGIC


def test_two_topic_bag_through_a_pair_mode_node(short_drive, live_node, ros_context, tmp_path):
    """Each source scan with the previous scan on a second topic 10 ms earlier: paired by nearest stamp."""
    from flat_ros.bags.writer import BagWriter

    _, sim, stamps = short_drive
    bag = tmp_path / "two_topics"
    with BagWriter(bag) as writer:
        for k in range(1, 4):
            target_stamp = int(stamps[k]) - 10_000_000
            writer.write_cloud("/target", target_stamp, "lidar", sim.scans[k - 1])
            writer.write_pose("/ground_truth", target_stamp, "world", sim.poses[k - 1])
            writer.write_cloud("/points", int(stamps[k]), "lidar", sim.scans[k])
            writer.write_pose("/ground_truth", int(stamps[k]), "world", sim.poses[k])
    live_node(mode="pair")
    topics = ["--topic", "/points", "--target-topic", "/target"]
    assert _play(bag, tmp_path / "play", ros_context, *topics) == 0
    assert main(["bag-eval", str(bag), *topics, "--gt-topic", "/ground_truth", "--method", "fpfh_ransac",
                 "--preset", "outdoor", "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    play_pairs = json.loads((tmp_path / "play" / "pairs.json").read_text())
    eval_pairs = json.loads((tmp_path / "eval" / "pairs.json").read_text())
    assert len(play_pairs) == len(eval_pairs) == 3
    for through_node, direct in zip(play_pairs, eval_pairs):
        assert through_node["time_gap_s"] == pytest.approx(0.01)
        assert_same_estimate(through_node["T_est"], direct["T_est"])
    assert all(record["correct"] for record in play_pairs)


def test_refusals_say_what_to_change(short_drive, live_node, ros_context, tmp_path, capsys):
    bag, _, _ = short_drive
    assert _play(bag, tmp_path / "nobody", ros_context, "--node-namespace", "/nobody",
                 "--discovery-timeout", "1") == 2
    assert "is /nobody/flat_registration_node running" in capsys.readouterr().err

    live_node(mode="sequential")                       # default keyframe policy: scans register onto keyframes
    assert _play(bag, tmp_path / "keyframes", ros_context) == 2
    assert "every scan must be a keyframe" in capsys.readouterr().err


def test_sequential_node_needs_chained_pairs_and_nonzero_stamps(short_drive, live_node, ros_context, tmp_path,
                                                                capsys):
    bag, sim, _ = short_drive
    live_node(**SEQUENTIAL)
    assert _play(bag, tmp_path / "loops", ros_context, "--policy", "loops", "--loop-radius", "50",
                 "--loop-min-gap", "0.3") == 2
    assert "use --policy consecutive" in capsys.readouterr().err
    zero = tmp_path / "zero_bag"           # stamped from 0, as the simulator stamps
    write_sequence_bag(zero, sim.scans[:3], np.round(np.asarray(sim.stamps[:3]) * 1e9).astype(np.int64),
                       np.stack(sim.poses[:3]), BagLayout(), "sqlite3", "stamped from zero")
    assert _play(zero, tmp_path / "zero", ros_context) == 2
    assert "--stamp-offset" in capsys.readouterr().err
    assert _play(zero, tmp_path / "offset", ros_context, "--stamp-offset", "100") == 0
    assert json.loads((tmp_path / "offset" / "summary.json").read_text())["pairs"] == 2


def test_a_best_effort_input_is_reported(live_node, ros_context):
    from flat_ros.evaluation.bag_play import NodeAddress, NodeLink

    live_node(mode="pair", **{f"qos_overrides.{NODE_BASE}/source.subscription.reliability": "best_effort"})
    with NodeLink(NodeAddress(NAMESPACE), domain_id=ros_context.get_domain_id()) as link:
        settings = link.connect(10.0)
        assert settings.mode == "pair" and settings.method == "fpfh_ransac" and settings.preset == "outdoor"
        assert link.best_effort_inputs(settings.roles) == [f"{NODE_BASE}/source"]
