"""``flat-ros demo`` end to end with the classical baseline on a short drive (two node processes, real Fast DDS on a
private domain): one line per result, the summary against ground truth, the node output bags, the plot, the cached
bag, and clear refusals (FLAT without weights, refinement for the baseline, a results directory not its own)."""
from __future__ import annotations

import json
import re

import pytest

from flat_ros.bags.reader import BagReader
from flat_ros.cli import main
from flat_ros.config import load_config, resolve_weights
from flat_ros.evaluation.demo import DemoDrive, ensure_drive_bag

pytestmark = pytest.mark.ros

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: 26 scans 4 m apart lap a ~91 m loop: scans 22-25 revisit scans 0-2.
SHORT = ["--scans", "26", "--spacing", "4", "--seed", "2", "--beams", "16", "--azimuth-steps", "512"]


def test_demo_with_the_baseline(tmp_path, capsys):
    assert main(["demo", "--method", "fpfh_ransac", *SHORT, "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    lines = printed.splitlines()
    odometry_lines = [line for line in lines if line.startswith("odometry ")]
    loop_lines = [line for line in lines if line.startswith("loop ")]
    assert len(odometry_lines) == 25 and loop_lines
    assert all(re.search(r"accepted .* RTE .* m|rejected by the node", line) for line in odometry_lines + loop_lines)
    assert "registration recall" in printed and "precision" in printed

    latest = tmp_path / "latest"
    odometry = json.loads((latest / "odometry" / "summary.json").read_text())
    assert odometry["pairs"] == 25 and odometry["registration_recall"] >= 0.8
    loops = json.loads((latest / "loops" / "loop_summary.json").read_text())
    assert loops["candidates"] == len(loop_lines) and loops["at_thresholds"]["true_loops"] == len(loop_lines)
    assert loops["at_thresholds"]["recall"] >= 0.5
    with BagReader(latest / "odometry" / "node_bag") as recording:
        skipped: list = []
        poses = list(recording.messages(["/flat_demo/odometry/pose"], skipped))
        verdicts = list(recording.messages(["/flat_demo/odometry/quality"], skipped))
    assert len(poses) == odometry["registered"] and len(verdicts) == odometry["pairs"] and not skipped
    assert (latest / "demo.png").read_bytes()[:8] == PNG_MAGIC
    for log in ("odometry_node.log", "loops_node.log"):
        assert "method=fpfh_ransac" in (latest / log).read_text()


def test_the_drive_bag_is_cached(tmp_path):
    drive = DemoDrive(scans=3, spacing_m=2.0, beams=8, azimuth_steps=64)
    path, reused = ensure_drive_bag(tmp_path, drive)
    assert not reused and path.name == drive.key
    assert ensure_drive_bag(tmp_path, drive) == (path, True)
    with BagReader(path) as bag:
        assert bag.topics == {"/ground_truth": "geometry_msgs/msg/PoseStamped",
                              "/points": "sensor_msgs/msg/PointCloud2"}
        assert len(bag.read_clouds("/points").frames) == 3


def test_refusals(tmp_path, capsys):
    assert main(["demo", "--method", "fpfh_ransac", "--refine", "kiss_icp", "--out", str(tmp_path)]) == 2
    assert "runs unrefined" in capsys.readouterr().err
    assert main(["demo", "--weights", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "mine" / "latest").mkdir(parents=True)
    assert main(["demo", "--method", "fpfh_ransac", "--out", str(tmp_path / "mine")]) == 2
    assert "not written by the demo" in capsys.readouterr().err
    if resolve_weights(load_config("outdoor"), None) is None:   # until FLAT's weights ship, the default says so
        assert main(["demo", "--out", str(tmp_path)]) == 2
        error = capsys.readouterr().err
        assert "no trained weights" in error and "--method fpfh_ransac" in error
