"""The registration node under a steady stream: throughput, drops, latency and memory, from the node's outputs.

An in-process node (fpfh_ransac on small clouds of the furnished test room, so the run takes a few minutes on a
2-core CPU) receives N source/target pairs at a fixed rate over Fast DDS, each pair stamped with the wall clock
when it is published. The probe records every ~/pose; the figures come from the node's outputs:

- processed and dropped-by-reason counts (the node's pipeline diagnostics; the pipeline must balance),
- latency from the source stamp to the pose's arrival (median, p95),
- the process's resident memory, and its anonymous part (heap: what a leak grows; the rest is library code the
  kernel may evict under memory pressure), after a warm-up, every 100 pairs and after the last pair (growth in
  percent; the probe in the same process keeps only the poses, a few hundred bytes each),
- accuracy of the poses against the ground truth,
- the ratio of the node's median latency to the bare registrar's median time on the same pairs, measured in the
  same process (the node's overhead: conversion, pairing, queueing, publishing, DDS).

Run: ``.venv/bin/python benchmarks/bench_node.py [--pairs 500] [--rate 2] [--points 4000] [--voxel 0.25]``

Real-size mode (``--real-size [--duration 600] [--rate 1] [--real-points 120000] [--reliability best_effort]``):
the node as shipped, in its own process (console entry point, ``mode:=pair``, ``preset:=outdoor``, FLAT, the
entry point's Fast DDS profile), fed by this process with Fast DDS's defaults (as a LiDAR driver) with simulated
HDL-64E pairs densified to about 120 000 points, x y z intensity (1.9 MB a cloud), for ``--duration`` seconds:
processed, dropped by reason, samples lost in transport, latency source stamp -> pose (median, p95), accuracy, and
the node process's memory (its /diagnostics) after the warm-up and at the end. The baseline, measured in this
process before the node starts, is the bare FLAT registrar (preset outdoor) on the same clouds: the node's median
latency over its median time, and the pairs it processed per second over the pairs the bare registrar can.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

from node_harness import NodeHarness, Room, motion, wait_for  # noqa: E402  (test helpers, after sys.path)

from flat_ros.geometry.transforms import rotation_error_deg, translation_error  # noqa: E402
from flat_ros.io.pointcloud2 import create_xyz_cloud  # noqa: E402
from flat_ros.registration.factory import build_registrar  # noqa: E402
from flat_ros.ros.messages import matrix_from_pose, status_values, to_ns, to_time  # noqa: E402
from flat_ros.ros.node import process_memory_mb  # noqa: E402

WARMUP_PAIRS = 20
REAL_SIZE_VARIANTS = 3
RSS_EVERY = 100
VARIANTS = 8


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100) of ``values``."""
    return float(np.percentile(np.asarray(values), q))


def make_pairs(points: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``VARIANTS`` (source, target, ground truth) triples of the room, each a fresh sample and motion."""
    room = Room()
    rng = np.random.default_rng(7)
    pairs = []
    for k in range(VARIANTS):
        truth = motion(rng.uniform(-0.8, 0.8), rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4))
        pairs.append((room.seen_from(truth, points, 2 * k + 1), room.sample(points, 2 * k), truth))
    return pairs


def bare_registrar_seconds(pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], voxel: float,
                           repeats: int) -> float:
    """Median time of the registrar alone on the benchmark's pairs (the baseline of the overhead ratio)."""
    registrar = build_registrar("fpfh_ransac", voxel_size=voxel)
    times = []
    for k in range(repeats):
        source, target, _ = pairs[k % len(pairs)]
        start = time.perf_counter()
        registrar.register(source, target)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def run(args: argparse.Namespace) -> int:
    import rclpy

    pairs = make_pairs(args.points)
    baseline = bare_registrar_seconds(pairs, args.voxel, repeats=2 * VARIANTS)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=args.domain)
    harness = NodeHarness(context, {"mode": "pair", "voxel_size": args.voxel, "queue_size": args.queue_size,
                                    "diagnostics_period": 0.5, "min_inliers": 10}, record=("pose",))
    try:
        harness.wait_connected()
        messages = [(create_xyz_cloud(s, "lidar"), create_xyz_cloud(t, "map"), truth) for s, t, truth in pairs]
        truths: dict[int, np.ndarray] = {}
        period = 1.0 / args.rate
        memory: dict[int, tuple[float, float]] = {}
        start = time.perf_counter()
        for k in range(args.pairs):
            if k == WARMUP_PAIRS or (k and k % RSS_EVERY == 0):
                memory[k] = process_memory_mb()
            source, target, truth = messages[k % len(messages)]
            stamp_ns = time.time_ns()
            source.header.stamp = target.header.stamp = to_time(stamp_ns)
            truths[stamp_ns] = truth
            harness.publishers["target"].publish(target)
            harness.publishers["source"].publish(source)
            delay = start + (k + 1) * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        publish_s = time.perf_counter() - start
        wait_for(lambda: sum(harness.node.engine.accounting().pending.values()) == 0, 60.0)
        time.sleep(1.0)
        memory[args.pairs] = process_memory_mb()
        node = harness.node
        values = status_values(node.diagnostic_statuses(node.engine.accounting())[0])
    finally:
        harness.close()
        context.try_shutdown()

    arrivals = harness.messages("pose")
    latencies, rot_err, trans_err = [], [], []
    for pose, received_ns in zip(arrivals, harness.arrivals_ns["pose"]):
        stamp_ns = to_ns(pose.header.stamp)
        latencies.append((received_ns - stamp_ns) * 1e-9)
        T, truth = matrix_from_pose(pose.pose), truths[stamp_ns]
        rot_err.append(rotation_error_deg(T[:3, :3], truth[:3, :3]))
        trans_err.append(translation_error(T[:3, 3], truth[:3, 3]))
    dropped = {k[len("source_dropped_"):]: int(v) for k, v in values.items() if k.startswith("source_dropped_")}
    processed = int(values.get("source_registered", 0))
    accurate = sum(r < 5.0 and t < 0.3 for r, t in zip(rot_err, trans_err))
    median_latency = statistics.median(latencies) if latencies else float("nan")
    print(f"node benchmark: {args.pairs} pairs at {args.rate:g} Hz ({publish_s:.1f} s), {args.points} points per "
          f"cloud, fpfh_ransac voxel {args.voxel} m, queue_size {args.queue_size}")
    print(f"  inputs: {values.get('source_received')} sources, {values.get('target_received')} targets; "
          f"pipeline balanced: {values.get('balanced')}")
    print(f"  processed: {processed}; poses received: {len(arrivals)}; dropped by reason: {dropped or 'none'}")
    if latencies:
        print(f"  latency source stamp -> pose: median {median_latency * 1e3:.1f} ms, "
              f"p95 {percentile(latencies, 95) * 1e3:.1f} ms, max {max(latencies) * 1e3:.1f} ms")
        print(f"  accuracy: {accurate}/{len(arrivals)} poses within 5 deg / 0.3 m; median errors "
              f"{statistics.median(rot_err):.2f} deg, {statistics.median(trans_err) * 100:.1f} cm")
    print(f"  bare registrar (same process, same pairs): median {baseline * 1e3:.1f} ms; "
          f"node latency / registrar time = {median_latency / baseline:.2f}")
    for label, index in (("resident", 0), ("anonymous resident", 1)):
        first, last = memory[WARMUP_PAIRS][index], memory[args.pairs][index]
        print(f"  {label} memory (node and probe, one process): {first:.1f} MiB after {WARMUP_PAIRS} pairs, "
              f"{last:.1f} MiB after {args.pairs} ({(last / first - 1) * 100:+.1f} %); by pairs: "
              + ", ".join(f"{k}: {v[index]:.1f}" for k, v in sorted(memory.items())))
    return 0 if values.get("balanced") == "True" else 1


def make_real_size_pairs(points: int) -> list[tuple[object, object, np.ndarray]]:
    """``REAL_SIZE_VARIANTS`` (source message, target message, ground truth) of simulated HDL-64E pairs."""
    from shipped_node import densified, xyzi_cloud

    from flat_ros.data.simulator import simulate_pair

    pairs = []
    for seed in range(REAL_SIZE_VARIANTS):
        pair = simulate_pair("outdoor", seed, (0.5, 0.9), separation_range_m=(2.0, 10.0), sensor="hdl64e")
        pairs.append((xyzi_cloud(densified(pair.source.astype(np.float64), points, 2 * seed), "lidar", 0),
                      xyzi_cloud(densified(pair.target.astype(np.float64), points, 2 * seed + 1), "lidar", 0),
                      pair.T_target_source))
    return pairs


def bare_flat_seconds(pairs: list[tuple[object, object, np.ndarray]], repeats: int) -> float:
    """Median time of the bare FLAT outdoor registrar on the clouds of ``pairs`` (read as the node reads them)."""
    from flat_ros.io.pointcloud2 import read_xyz

    registrar = build_registrar("flat", preset="outdoor")
    times = []
    for k in range(repeats):
        source, target, _ = pairs[k % len(pairs)]
        start = time.perf_counter()
        registrar.register(read_xyz(source), read_xyz(target))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def run_real_size(args: argparse.Namespace) -> int:
    from shipped_node import ShippedNode

    pairs = make_real_size_pairs(args.real_points)
    baseline = bare_flat_seconds(pairs, repeats=2 * REAL_SIZE_VARIANTS)
    node = ShippedNode(domain_id=args.domain)
    memory: dict[str, tuple[float, float]] = {}
    truths: dict[int, np.ndarray] = {}
    count = int(round(args.duration * args.rate))
    try:
        publishers = {role: node.publisher(role, args.reliability) for role in ("target", "source")}
        period = 1.0 / args.rate
        start = time.perf_counter()
        for k in range(count):
            if k == WARMUP_PAIRS and node.resources:
                memory["warm-up"] = (float(node.resources["rss_mb"]), float(node.resources["rss_anon_mb"]))
            source, target, truth = pairs[k % len(pairs)]
            stamp_ns = time.time_ns()
            source.header.stamp = target.header.stamp = to_time(stamp_ns)
            truths[stamp_ns] = truth
            publishers["target"].publish(target)
            publishers["source"].publish(source)
            node.spin_until(lambda: False, max(0.0, start + (k + 1) * period - time.perf_counter()))
        publish_s = time.perf_counter() - start
        node.spin_until(lambda: node.pipeline.get("queued_jobs") == "0" and node.pipeline.get("source_pending") == "0"
                        and node.pipeline.get("target_pending") == "0", 120.0)
        drained_s = time.perf_counter() - start
        node.spin_until(lambda: False, 2.0)
        memory["end"] = (float(node.resources["rss_mb"]), float(node.resources["rss_anon_mb"]))
        memory["start"] = (float(node.resources["rss_start_mb"]), float(node.resources["rss_anon_start_mb"]))
        values, verdicts = dict(node.pipeline), dict(node.verdicts)
        poses, arrivals = dict(node.poses), dict(node.pose_arrivals_ns)
    finally:
        node.close()

    latencies = [(arrivals[stamp] - stamp) * 1e-9 for stamp in poses]
    errors = [(rotation_error_deg(T[:3, :3], truths[s][:3, :3]), translation_error(T[:3, 3], truths[s][:3, 3]))
              for s, T in poses.items()]
    dropped = {k: int(v) for k, v in values.items() if "_dropped_" in k}
    print(f"real-size node benchmark: {count} pairs at {args.rate:g} Hz ({publish_s:.0f} s), FLAT preset outdoor, "
          f"{args.real_points} points x y z intensity ({len(pairs[0][0].data) / 1e6:.2f} MB a cloud), "
          f"{args.reliability} publisher in another process, node from its entry point")
    print(f"  inputs received: {values.get('source_received')} sources, {values.get('target_received')} targets; "
          f"lost in transport: {values.get('source_lost_samples')} / {values.get('target_lost_samples')}; "
          f"capped: {values.get('capped_inputs')}; pipeline balanced: {values.get('balanced')}")
    print(f"  processed (verdicts): {len(verdicts)}; registered: {values.get('source_registered')}; "
          f"accepted poses: {len(poses)}; dropped by reason: {dropped or 'none'}")
    if latencies:
        median_latency = statistics.median(latencies)
        accurate = sum(r < 5.0 and t < 0.5 for r, t in errors)
        print(f"  latency source stamp -> pose: median {median_latency * 1e3:.0f} ms, p95 "
              f"{percentile(latencies, 95) * 1e3:.0f} ms, max {max(latencies) * 1e3:.0f} ms; latency / publishing "
              f"period = {median_latency * args.rate:.2f}")
        print(f"  accuracy: {accurate}/{len(poses)} poses within 5 deg / 0.5 m")
        print(f"  bare FLAT registrar (this process, same clouds, before the node): median {baseline * 1e3:.0f} ms; "
              f"node latency / registrar time = {median_latency / baseline:.2f}; pairs processed per second / "
              f"1 over registrar time = {len(verdicts) / drained_s * baseline:.2f}")
    for label, index in (("resident", 0), ("anonymous resident", 1)):
        first, last = memory.get("warm-up", memory["start"])[index], memory["end"][index]
        print(f"  node {label} memory: {memory['start'][index]:.0f} MiB at start, {first:.0f} MiB after "
              f"{WARMUP_PAIRS} pairs, {last:.0f} MiB at the end ({(last / first - 1) * 100:+.1f} %)")
    return 0 if values.get("balanced") == "True" else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=500, help="pairs to publish (default 500)")
    parser.add_argument("--rate", type=float, default=None, help="pairs per second (default 2; real size 1)")
    parser.add_argument("--points", type=int, default=4000, help="points per cloud (default 4000)")
    parser.add_argument("--voxel", type=float, default=0.25, help="fpfh_ransac voxel size in m (default 0.25)")
    parser.add_argument("--queue-size", type=int, default=5, help="node queue_size (default 5)")
    parser.add_argument("--domain", type=int, default=101, help="ROS domain id (default 101; tests use 1-100)")
    parser.add_argument("--real-size", action="store_true", help="FLAT outdoor, node in its own process, "
                        "real-size clouds (the options below)")
    parser.add_argument("--duration", type=float, default=600.0, help="real size: seconds of publishing (600)")
    parser.add_argument("--real-points", type=int, default=120_000, help="real size: points a cloud (120000)")
    parser.add_argument("--reliability", choices=("best_effort", "reliable"), default="best_effort",
                        help="real size: the publisher's reliability (best_effort, as sensor drivers)")
    args = parser.parse_args()
    args.rate = args.rate if args.rate is not None else (1.0 if args.real_size else 2.0)
    if args.real_size:
        return run_real_size(args)
    if args.pairs <= WARMUP_PAIRS or args.rate <= 0:
        parser.error(f"--pairs must exceed {WARMUP_PAIRS} and --rate must be positive")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
