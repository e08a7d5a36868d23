"""Shared fixtures: real rclpy contexts on a private DDS domain per test, the shared real-data directory, one torch
thread for small-tensor modules, and the node harnesses of the live-node tests (imported lazily: no rclpy here)."""
from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import Any, Iterator

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

REPO = Path(__file__).resolve().parents[1]
SHARED_REAL = REPO.parent / "shared" / "data" / "real"
# Spread test runs over DDS domains 1..100 so that concurrent runs on one machine never hear each other.
_DOMAIN_IDS = itertools.count(1 + (os.getpid() * 7) % 90)


@pytest.fixture
def ros_context():
    """An initialised rclpy Context on a DDS domain of its own; shut down after the test."""
    rclpy = pytest.importorskip("rclpy")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=(next(_DOMAIN_IDS) % 100) + 1)
    yield context
    context.try_shutdown()


@pytest.fixture
def real_pairs_dir() -> Path:
    """The shared real pairs (3DMatch fragments, LiDAR scans); skips when ../shared is absent."""
    if not (SHARED_REAL / "pairs.json").is_file():
        pytest.skip("../shared/data/real is not present")
    return SHARED_REAL


@pytest.fixture(scope="module")
def single_torch_thread() -> Iterator[None]:
    """One intra-op torch thread for a module (``pytest.mark.usefixtures``): small tensors run faster so, above all
    on a shared, loaded 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def room() -> Any:
    """The live-node tests' simulated room (``node_harness.Room``), built once per module."""
    from node_harness import Room

    return Room()


@pytest.fixture
def harness_factory(ros_context) -> Iterator[Any]:
    """Makes ``node_harness.NodeHarness`` instances on ``ros_context`` and closes them after the test."""
    from node_harness import harnesses

    yield from harnesses(ros_context)
