"""Silence on an input whose publisher has matched: /diagnostics turns WARN with the cause and the fix, and clears.

A live node over real Fast DDS (the node harness): the probe's publishers match the node's inputs and then send
nothing, as when every large cloud is lost in transport. The once-only log is checked on :class:`InputHealth`
itself, with explicit times.
"""
from __future__ import annotations

from typing import Any

import pytest
from node_harness import stamp, wait_for

from flat_ros.ros.input_health import InputHealth

pytestmark = pytest.mark.ros


def pipeline_status(harness: Any) -> Any:
    """The newest pipeline status of the harness's node, or None."""
    for array in reversed(harness.messages("diagnostics")):
        for status in array.status:
            if status.name == f"{harness.node.get_name()}: pipeline":
                return status
    return None


def test_matched_silent_input_warns_with_the_fix_and_clears_on_arrival(harness_factory, room):
    from diagnostic_msgs.msg import DiagnosticStatus

    harness = harness_factory(mode="pair", input_silence_timeout=2.0)

    def silent() -> Any:
        status = pipeline_status(harness)
        return status if status is not None and "silent" in status.message else None

    assert wait_for(silent, 15.0), "the pipeline never reported the silent inputs"
    status = silent()
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == DiagnosticStatus.WARN
    assert "qos_overrides" in status.message and "net.core.rmem_max" in status.message
    assert values["source_publishers"] == "1" and float(values["source_silent_s"]) >= 2.0

    harness.send_points("source", room.sample(2000, 0), stamp(1.0), "lidar")
    assert wait_for(lambda: float(harness.diagnostics("pipeline").get("source_silent_s", "nan")) == 0.0, 15.0)
    assert float(harness.diagnostics("pipeline")["target_silent_s"]) >= 2.0  # the target is still silent


def test_silence_is_logged_once_per_episode_and_not_before_the_timeout():
    health = InputHealth(timeout_s=5.0)
    health.watch("source", "/points")
    assert health.update_publishers("source", 1, now=100.0) is None  # matched: the clock starts
    assert health.update_publishers("source", 1, now=104.0) is None  # not yet past the timeout
    warning = health.update_publishers("source", 1, now=105.5)
    assert warning is not None and "/points" in warning and "1 publisher(s) matched" in warning
    assert "qos_overrides./points.subscription.reliability:=reliable" in warning
    assert health.update_publishers("source", 1, now=120.0) is None  # said once
    health.record_arrival("source", now=121.0)
    assert health.silent_for("source", now=122.0) is None
    assert health.update_publishers("source", 1, now=127.0) is not None  # a new silence is a new episode
    assert health.update_publishers("source", 0, now=128.0) is None  # no publisher: nothing to expect
    assert health.silent_for("source", now=200.0) is None


def test_lost_samples_are_counted_and_warn_for_a_while():
    health = InputHealth(timeout_s=0.0)  # silence check off
    health.watch("target", "/submap")
    text = health.record_loss("target", 2, now=10.0)
    assert "/submap: 2 sample(s) lost" in text and "net.core.rmem_max" in text
    assert health.values("target", now=11.0)["target_lost_samples"] == 2
    assert any("lost 2 sample(s)" in p for p in health.problems(now=11.0))
    assert health.problems(now=100.0) == []
