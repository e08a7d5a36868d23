"""PointCloud2 conversion speed: flat_ros.io against the obvious per-point ``struct`` loop, in the same run.

Cloud: 130 000 points of x, y, z, intensity float32 (16 bytes per point, a typical 128-beam LiDAR scan), as an
rclpy ``sensor_msgs/PointCloud2`` when rclpy is installed, else a rosbags one. Both directions are timed; each
result is checked against the loop's so that the two compute the same thing.

Run: ``.venv/bin/python benchmarks/bench_pointcloud2.py [--points N] [--repeats R]``
"""
from __future__ import annotations

import argparse
import array
import math
import statistics
import struct
import time
from typing import Any, Callable

import numpy as np

from flat_ros.io.pointcloud2 import create_cloud, read_points, read_xyz

RECORD = struct.Struct("<ffff")  # x y z intensity, little-endian float32
NAMES = ("x", "y", "z", "intensity")


def cloud_class() -> tuple[type, str]:
    """Pick the PointCloud2 class to benchmark with: rclpy's when importable, else the rosbags Jazzy one."""
    try:
        from sensor_msgs.msg import PointCloud2
        return PointCloud2, "rclpy sensor_msgs/PointCloud2"
    except ImportError:
        from rosbags.typesys import Stores, get_typestore
        return get_typestore(Stores.ROS2_JAZZY).types["sensor_msgs/msg/PointCloud2"], "rosbags PointCloud2"


def median_seconds(function: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Median wall time of ``repeats`` calls, and the last call's result."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def loop_decode(msg: Any) -> dict[str, np.ndarray]:
    """Per-point decode: unpack each record, drop it when x, y or z is not finite."""
    data, step = msg.data, msg.point_step
    kept = []
    for i in range(msg.width * msg.height):
        record = RECORD.unpack_from(data, i * step)
        if math.isfinite(record[0]) and math.isfinite(record[1]) and math.isfinite(record[2]):
            kept.append(record)
    table = np.array(kept, dtype=np.float32).reshape(-1, 4)
    return {name: table[:, k] for k, name in enumerate(NAMES)}


def loop_encode(columns: dict[str, np.ndarray], message_class: type, template: Any) -> Any:
    """Per-point encode: pack each record into a byte buffer, then wrap it in a message like ``template``."""
    n = columns["x"].shape[0]
    buffer = bytearray(n * RECORD.size)
    for i, values in enumerate(zip(*(columns[name].tolist() for name in NAMES))):
        RECORD.pack_into(buffer, i * RECORD.size, *values)
    data = array.array("B", buffer) if isinstance(template.data, array.array) else np.frombuffer(buffer, np.uint8)
    return message_class(header=template.header, height=1, width=n, fields=template.fields, is_bigendian=False,
                         point_step=RECORD.size, row_step=RECORD.size * n, data=data, is_dense=True)


def report(label: str, fast: float, slow: float) -> None:
    """Print one comparison line."""
    print(f"{label:<44} {fast * 1e3:9.2f} ms   loop {slow * 1e3:9.1f} ms   ratio {slow / fast:8.0f}x")


def main() -> None:
    """Time both directions and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=130_000)
    parser.add_argument("--repeats", type=int, default=20, help="repeats of the vectorised code (loop: 3)")
    args = parser.parse_args()
    message_class, flavour = cloud_class()
    rng = np.random.default_rng(0)
    columns = {name: rng.normal(scale=20.0, size=args.points).astype(np.float32) for name in NAMES}
    msg = create_cloud(columns, frame_id="lidar", stamp=1, message_class=message_class)
    columns_nan = dict(columns, x=columns["x"].copy())
    columns_nan["x"][rng.choice(args.points, args.points // 100, replace=False)] = np.nan
    msg_nan = create_cloud(columns_nan, frame_id="lidar", stamp=1, message_class=message_class)
    print(f"{args.points} points x {msg.point_step} bytes ({flavour}); median of {args.repeats} (loop: 3) runs")

    loop_read, expected = median_seconds(lambda: loop_decode(msg), 3)
    fast_read, decoded = median_seconds(lambda: read_points(msg), args.repeats)
    assert all(np.array_equal(decoded[name], expected[name]) for name in NAMES)
    report("decode read_points (all finite, zero-copy)", fast_read, loop_read)
    fast_xyz, xyz = median_seconds(lambda: read_xyz(msg), args.repeats)
    assert np.array_equal(xyz, np.stack([expected[n] for n in "xyz"], axis=1))
    report("decode read_xyz -> (N,3) float64", fast_xyz, loop_read)
    loop_nan, expected_nan = median_seconds(lambda: loop_decode(msg_nan), 3)
    fast_nan, decoded_nan = median_seconds(lambda: read_points(msg_nan), args.repeats)
    assert all(np.array_equal(decoded_nan[name], expected_nan[name]) for name in NAMES)
    report("decode read_points (1% NaN dropped, copies)", fast_nan, loop_nan)

    loop_write, looped = median_seconds(lambda: loop_encode(columns, message_class, msg), 3)
    fast_write, written = median_seconds(lambda: create_cloud(columns, frame_id="lidar", stamp=1,
                                                              message_class=message_class), args.repeats)
    assert bytes(written.data) == bytes(looped.data)
    report("encode create_cloud (4 float32 fields)", fast_write, loop_write)


if __name__ == "__main__":
    main()
