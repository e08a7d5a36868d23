"""The live node under bad inputs, bursts, parameter changes and QoS mismatches: it counts, reports and goes on."""
from __future__ import annotations

import time

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_srvs.srv import SetBool, Trigger

from flat_ros.io.pointcloud2 import create_cloud, create_xyz_cloud
from flat_ros.registration.factory import build_registrar
from flat_ros.ros.messages import matrix_from_pose, to_ns, to_time
from flat_ros.ros.node import EventLog, RegistrationNode
from flat_ros.ros.services import call_until_answered
from node_harness import ROOM_POINTS, ROOM_VOXEL, NodeHarness, Room, assert_close, motion, stamp, wait_for

pytestmark = pytest.mark.ros
SOURCE_TOPIC = f"{NodeHarness.NAMESPACE}/flat_registration_node/source"
RELIABLE_INPUT = {f"qos_overrides.{SOURCE_TOPIC}.subscription.reliability": "reliable",
                  f"qos_overrides.{SOURCE_TOPIC}.subscription.depth": 50}


def send_good_pair(harness: NodeHarness, room: Room, seconds: float, truth: np.ndarray, seed: int = 0) -> None:
    harness.send_points("target", room.sample(ROOM_POINTS, 100 + seed), stamp(seconds), "map")
    harness.send_points("source", room.seen_from(truth, ROOM_POINTS, 200 + seed), stamp(seconds), "lidar")


def pose_at(harness: NodeHarness, seconds: float, timeout: float = 20.0):
    assert wait_for(lambda: any(to_ns(p.header.stamp) == stamp(seconds) for p in harness.messages("pose")), timeout)
    return next(p for p in harness.messages("pose") if to_ns(p.header.stamp) == stamp(seconds))


def pipeline_when(harness: NodeHarness, condition, timeout: float = 10.0) -> dict[str, str]:
    """The newest pipeline diagnostics once ``condition(values)`` holds."""
    assert wait_for(lambda: condition(harness.diagnostics("pipeline")), timeout), harness.diagnostics("pipeline")
    return harness.diagnostics("pipeline")


def accounted(values: dict[str, str], role: str) -> int:
    """Registered + keyframe + every dropped_* count of ``role`` in the pipeline diagnostics."""
    prefix = f"{role}_"
    return sum(int(v) for k, v in values.items() if k.startswith(prefix)
               and k[len(prefix):].split("_")[0] in ("registered", "keyframe", "dropped"))


def test_out_of_tolerance_stamps_are_not_paired_and_are_counted(harness_factory, room: Room) -> None:
    harness = harness_factory(mode="pair", sync_tolerance=0.05)
    points = room.sample(5000, 1)
    harness.send_points("target", points, stamp(10.0), "map")
    harness.send_points("source", points, stamp(10.5), "lidar")
    harness.send_points("target", points, stamp(11.0), "map")
    send_good_pair(harness, room, 20.0, motion(0.2, 0.1, 0.0))
    assert_close(matrix_from_pose(pose_at(harness, 20.0).pose), motion(0.2, 0.1, 0.0))
    values = pipeline_when(harness, lambda v: v.get("source_registered") == "1")
    assert values["source_dropped_no_partner"] == "1" and values["target_dropped_no_partner"] == "2"
    assert len(harness.messages("pose")) == 1
    for role in ("source", "target"):
        assert int(values[f"{role}_received"]) == accounted(values, role) + int(values[f"{role}_pending"])


def test_burst_larger_than_queue_keeps_the_newest(harness_factory, room: Room) -> None:
    harness = harness_factory(mode="latest_target", queue_size=2, **RELIABLE_INPUT)
    harness.send_points("target", room.sample(ROOM_POINTS, 1), stamp(1.0), "map")
    truth = motion(0.3, 0.2, 0.1)
    burst = [create_xyz_cloud(room.seen_from(truth, ROOM_POINTS, 50 + k), "lidar", stamp(2.0 + k)) for k in range(8)]
    for msg in burst:
        harness.publishers["source"].publish(msg)
    values = pipeline_when(harness, lambda v: v.get("source_received") == "8" and v.get("source_pending") == "0",
                           timeout=40.0)
    registered = int(values["source_registered"])
    dropped = int(values.get("source_dropped_queue_full", 0))
    assert dropped >= 1 and registered + dropped == 8
    assert values["balanced"] == "True"
    # Diagnostics and poses travel on different topics, so the last pose may arrive after the counts that report it.
    assert wait_for(lambda: len(harness.messages("pose")) >= registered, 20.0), harness.messages("pose")
    stamps = sorted(to_ns(p.header.stamp) for p in harness.messages("pose"))
    assert len(stamps) == registered
    # The queue kept the newest: the last two of the burst were processed, and everything dropped was older.
    assert stamps[-2:] == [stamp(8.0), stamp(9.0)]
    for pose in harness.messages("pose"):
        assert_close(matrix_from_pose(pose.pose), truth)


def test_bad_inputs_are_answered_with_diagnostics_and_the_next_pair_is_processed(harness_factory,
                                                                                 room: Room) -> None:
    harness = harness_factory(mode="pair", source_frame="lidar", max_input_points=15000, **RELIABLE_INPUT)
    good = room.sample(3000, 3)
    truncated = create_xyz_cloud(good, "lidar", stamp(4.0))
    truncated.data = truncated.data[:-12]
    bad = [create_xyz_cloud(np.zeros((0, 3)), "lidar", stamp(1.0)),                     # empty
           create_xyz_cloud(np.full((500, 3), np.nan), "lidar", stamp(2.0)),            # all NaN
           create_cloud({"a": good[:, 0], "b": good[:, 1]}, frame_id="lidar", stamp=stamp(3.0)),  # no x/y/z
           truncated,                                                                     # data length wrong
           create_xyz_cloud(good[:10], "lidar", stamp(5.0)),                              # too few points
           create_xyz_cloud(good, "lidar", 0)]                                            # zero stamp
    for msg in bad:
        harness.send("source", msg)
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-2, 2, (3000, 2)), np.zeros(3000)]
    harness.send_points("target", plane, stamp(9.0), "map")                              # degenerate pair:
    harness.send_points("source", plane, stamp(9.0), "lidar")                            # registration fails
    harness.send_points("source", good, stamp(8.0), "lidar")                             # stamp went back
    harness.send_points("source", good, stamp(10.0), "camera")                           # wrong frame
    truth = motion(-0.4, 0.25, -0.1)
    source = room.seen_from(truth, ROOM_POINTS, 7)
    source[::10] = np.nan                                                                # NaNs are filtered
    harness.send_points("target", room.sample(ROOM_POINTS, 8), stamp(20.0), "map")
    harness.send_points("source", source, stamp(20.0), "lidar")                          # both capped to 15000
    assert_close(matrix_from_pose(pose_at(harness, 20.0).pose), truth)
    verdict = harness.quality(stamp(9.0))
    assert verdict["accepted"] == "False" and verdict["failed_checks"] == "registration_failed"
    values = pipeline_when(harness, lambda v: v.get("source_registered") == "2")
    expected = {"empty_cloud": 2, "no_xyz": 1, "malformed": 1, "too_few_points": 1, "stamp_zero": 1,
                "stamp_not_increasing": 1, "frame_mismatch": 1}
    assert {k: int(values.get(f"source_dropped_{k}", 0)) for k in expected} == expected
    assert values["capped_inputs"] == "2" and values["balanced"] == "True"  # both clouds of the last pair
    assert int(values["source_received"]) == accounted(values, "source") == 10
    events = harness.diagnostics("events")
    assert events["registration_failed"] == "1" and events["no_xyz"] == "1"
    assert harness.diagnostics("last result")["rejected_by_registration_failed"] == "1"


class MemoryLimitedRegistrar:
    """FPFH+RANSAC that runs out of memory above a point budget, as a registrar on a small GPU does."""

    name = "fpfh_ransac"
    device = "cpu"

    def __init__(self, budget: int) -> None:
        self.budget = budget
        self.inner = build_registrar("fpfh_ransac", voxel_size=ROOM_VOXEL)

    def register(self, source, target, initial_guess=None):
        if len(source) + len(target) > self.budget:
            raise MemoryError(f"cannot allocate buffers for {len(source) + len(target)} points")
        return self.inner.register(source, target, initial_guess)


def test_out_of_memory_falls_back_to_fewer_points(harness_factory, room: Room) -> None:
    harness = harness_factory(registrar=MemoryLimitedRegistrar(budget=int(1.5 * ROOM_POINTS)), mode="pair")
    truth = motion(0.6, -0.2, 0.1)
    send_good_pair(harness, room, 5.0, truth)
    assert_close(matrix_from_pose(pose_at(harness, 5.0).pose), truth)
    assert wait_for(lambda: harness.diagnostics("events").get("out_of_memory") == "1", 5.0)
    harness.node._registrar = MemoryLimitedRegistrar(budget=100)  # now even half the points do not fit
    send_good_pair(harness, room, 6.0, truth, seed=1)
    assert wait_for(lambda: any(to_ns(a.header.stamp) == stamp(6.0) for a in harness.messages("quality")), 20.0)
    verdict = harness.quality(stamp(6.0))
    assert verdict["accepted"] == "False" and "out of memory" in verdict["reason"]
    send_good_pair(harness, room, 7.0, truth, seed=2)  # still alive, still answering
    assert wait_for(lambda: any(to_ns(a.header.stamp) == stamp(7.0) for a in harness.messages("quality")), 20.0)


def test_out_of_range_parameters_are_refused(ros_context, harness_factory) -> None:
    # the last: the indoor_paper preset has no turns, scales or classical candidate to search
    for bad, message in [({"queue_size": 0}, "queue_size"), ({"mode": "odometry"}, "mode is 'odometry'"),
                         ({"min_inlier_ratio": 1.5}, "min_inlier_ratio"), ({"device": "tpu"}, "device"),
                         ({"range_crop_min": 5.0, "range_crop_max": 2.0}, "range_crop_min"),
                         ({"heading_search_below_confidence": 2.0}, "heading_search_below_confidence"),
                         ({"preset": "indoor_paper", "heading_search_below_confidence": 0.05},
                          "angles_deg and scales are empty")]:
        with pytest.raises(ValueError, match=message):
            RegistrationNode(context=ros_context, namespace="/bad",
                             parameter_overrides=[Parameter(k, value=v) for k, v in bad.items()])
    harness = harness_factory(mode="pair")
    client = AsyncParameterClient(harness.probe, f"{harness.base}")
    assert client.wait_for_services(timeout_sec=10.0)

    def set_one(name: str, value) -> bool:
        future = client.set_parameters([Parameter(name, value=value)])
        assert wait_for(future.done, 10.0)
        return future.result().results[0].successful

    assert not set_one("min_inlier_ratio", 1.5)
    assert not set_one("sync_tolerance", -1.0)
    assert not set_one("mode", "sequential")  # structural: read-only at run time
    assert not set_one("min_inliers", "many")  # wrong type
    assert set_one("sync_tolerance", 0.2)
    assert harness.node.engine.tolerance_s == pytest.approx(0.2)


def test_live_threshold_change_takes_effect(harness_factory, room: Room) -> None:
    harness = harness_factory(mode="pair")
    truth = motion(0.2, 0.3, 0.0)
    send_good_pair(harness, room, 1.0, truth)
    pose_at(harness, 1.0)
    result = harness.node.set_parameters([Parameter("min_inliers", value=1_000_000)])
    assert result[0].successful
    send_good_pair(harness, room, 2.0, truth, seed=1)
    assert wait_for(lambda: any(to_ns(a.header.stamp) == stamp(2.0) for a in harness.messages("quality")), 20.0)
    verdict = harness.quality(stamp(2.0))
    assert verdict["accepted"] == "False" and verdict["failed_checks"] == "min_inliers"
    assert "inliers < 1000000" in verdict["reason"]
    assert len(harness.messages("pose")) == 1  # rejected poses are not published by default
    harness.node.set_parameters([Parameter("publish_rejected", value=True)])
    send_good_pair(harness, room, 3.0, truth, seed=2)
    pose_at(harness, 3.0)


def test_qos_override_takes_effect(harness_factory) -> None:
    harness = harness_factory(mode="pair", **RELIABLE_INPUT)
    infos = {topic: harness.probe.get_subscriptions_info_by_topic(f"{harness.base}/{topic}")
             for topic in ("source", "target")}
    assert [i.qos_profile.reliability for i in infos["source"]] == [ReliabilityPolicy.RELIABLE]
    assert harness.node.subscriptions_by_role["source"].qos_profile.depth == 50  # the graph does not carry depth
    assert [i.qos_profile.reliability for i in infos["target"]] == [ReliabilityPolicy.BEST_EFFORT]


def test_reliability_mismatched_publisher_is_reported(harness_factory) -> None:
    best_effort = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    harness = harness_factory(mode="pair", input_qos=best_effort, connect=False, **RELIABLE_INPUT)
    assert wait_for(lambda: harness.diagnostics("events").get("incompatible_qos_source", "0") != "0", 15.0)
    assert harness.publishers["source"].get_subscription_count() == 0  # they really exchange nothing


def test_enable_and_reset_services(harness_factory, room: Room) -> None:
    harness = harness_factory(mode="sequential")
    enable = harness.probe.create_client(SetBool, f"{harness.base}/enable")
    reset = harness.probe.create_client(Trigger, f"{harness.base}/reset")
    assert enable.wait_for_service(timeout_sec=10.0) and reset.wait_for_service(timeout_sec=10.0)

    def call(client, request):
        future = call_until_answered(client, request, time.monotonic() + 10.0)
        assert future is not None
        return future.result()

    assert call(enable, SetBool.Request(data=False)).success
    harness.send_points("source", room.sample(3000, 1), stamp(1.0), "lidar")
    assert call(enable, SetBool.Request(data=True)).success
    harness.send_points("source", room.sample(3000, 2), stamp(2.0), "lidar")
    assert wait_for(harness.node.engine.has_keyframe, 10.0)
    assert "reset" in call(reset, Trigger.Request()).message
    assert not harness.node.engine.has_keyframe()
    harness.send_points("source", room.sample(3000, 3), stamp(1.5), "lidar")  # stamps may restart after a reset
    values = pipeline_when(harness, lambda v: v.get("source_keyframe") == "2")
    assert values["source_dropped_disabled"] == "1"


def test_use_sim_time_drives_timers_and_stamps(harness_factory) -> None:
    harness = harness_factory(mode="pair", use_sim_time=True)
    clock = harness.probe.create_publisher(Clock, "/clock", 10)
    assert wait_for(lambda: clock.get_subscription_count() > 0, 10.0)
    seen_before = len(harness.messages("diagnostics"))
    for k in range(20):
        clock.publish(Clock(clock=to_time(stamp(5000.0 + 0.1 * k))))
        if wait_for(lambda: len(harness.messages("diagnostics")) > seen_before, 0.1):
            break
    stamps = [to_ns(array.header.stamp) for array in harness.messages("diagnostics")[seen_before:]]
    assert stamps and all(stamp(5000.0) <= s <= stamp(5002.0) for s in stamps)  # simulated, not wall-clock time


def test_event_log_logs_each_kind_once_then_throttles() -> None:
    logged: list[str] = []
    events = EventLog(logged.append, throttle_s=3600.0)
    for _ in range(3):
        events.report("empty_cloud", "source cloud is empty")
    events.report("malformed", "bad data length", count=2)
    assert logged == ["[empty_cloud] source cloud is empty; total 1", "[malformed] bad data length; total 2"]
    assert events.counts() == {"empty_cloud": 3, "malformed": 2}
    events._throttle_s = 0.0
    events.report("empty_cloud", "source cloud is empty")
    assert logged[-1] == "[empty_cloud] source cloud is empty (2 more since the last report); total 4"
