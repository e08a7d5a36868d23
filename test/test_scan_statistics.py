"""The scan statistics tool: known geometry, simulated scans, real scans (../shared) and the scan-stats command."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flat_ros.commands import scan_stats
from flat_ros.data.scan_statistics import (Preprocessing, fit_ground, markdown_table, scan_statistics,
                                           sequence_scan_paths, summarise)
from flat_ros.data.simulator import simulate_pair

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_lidar" / "sequences"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real_lidar is absent")


def _ground_and_wall(height: float = 1.8) -> np.ndarray:
    """A flat ground 1.8 m below the sensor out to 30 m and a 6 m wall 12 m ahead, sampled every 0.2 m."""
    g = np.arange(-30.0, 30.0, 0.2)
    x, y = np.meshgrid(g, g)
    inside = np.hypot(x, y) < 30.0
    ground = np.column_stack([x[inside], y[inside], np.full(inside.sum(), -height)])
    wy, wz = np.meshgrid(np.arange(-10.0, 10.0, 0.2), np.arange(-height + 0.2, -height + 6.0, 0.2))
    wall = np.column_stack([np.full(wy.size, 12.0), wy.ravel(), wz.ravel()])
    return np.concatenate([ground, wall])


def test_known_geometry_gives_its_ground_height_share_and_shapes():
    stats = scan_statistics(_ground_and_wall())
    assert stats["sensor height m"] == pytest.approx(1.8, abs=0.02)
    # 0.6 m voxels: the ground disc (1.5-30 m) has about pi (30^2 - 1.5^2) / 0.36 cells, the wall 33 x 10.
    ground_cells, wall_cells = np.pi * (30 ** 2 - 1.5 ** 2) / 0.36, (20 / 0.6) * (5.8 / 0.6)
    assert stats["ground share"] == pytest.approx(ground_cells / (ground_cells + wall_cells), abs=0.03)
    assert stats["planar share"] > 0.9 and stats["scattered (vegetation-like) share"] < 0.02
    assert stats["points"] == pytest.approx(ground_cells + wall_cells, rel=0.05)
    assert stats["elevation p1 deg"] < -10.0 and stats["elevation p99 deg"] > 10.0
    assert stats["height m 2..4"] > 0.0 and stats["height m 8..30"] == 0.0


def test_ground_fit_follows_a_tilted_plane_and_refuses_a_cloud_with_nothing_below():
    tilt = np.radians(5.0)
    points = _ground_and_wall()
    R = np.array([[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
    normal, offset = fit_ground(points @ R.T, np.random.default_rng(0))
    assert np.degrees(np.arccos(normal[2])) == pytest.approx(5.0, abs=0.5) and offset == pytest.approx(1.8, abs=0.05)
    assert fit_ground(np.abs(points), np.random.default_rng(0)) is None


def test_scattered_points_count_as_vegetation_like():
    rng = np.random.default_rng(1)
    bush = rng.uniform([0.0, 12.0, -1.0], [6.0, 20.0, 3.0], size=(20000, 3))   # a 6 x 8 x 4 m thicket
    stats = scan_statistics(np.concatenate([_ground_and_wall(), bush]))
    bush_share = (6 * 8 * 4 / 0.6 ** 3) / stats["points"]
    assert stats["scattered (vegetation-like) share"] > 0.5 * bush_share
    assert scan_statistics(_ground_and_wall())["scattered (vegetation-like) share"] < 0.1 * bush_share


def test_simulated_scan_statistics_match_the_sensor():
    pair = simulate_pair("outdoor", 3)
    stats = scan_statistics(pair.source)
    assert stats["sensor height m"] == pytest.approx(1.73, abs=0.3)
    assert stats["elevation p99 deg"] <= 2.5 and stats["elevation p1 deg"] > -25.5
    assert 1000 < stats["points"] < 20000
    wide = scan_statistics(simulate_pair("outdoor", 3, sensor="os1_64").source)
    assert wide["elevation p99 deg"] > 15.0 and wide["ground share"] < stats["ground share"]


def test_bad_input_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="only 1 points left"):
        scan_statistics(np.array([[5.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="no scans"):
        summarise([])
    with pytest.raises(FileNotFoundError, match="no such scan directory"):
        sequence_scan_paths(tmp_path / "missing")
    with pytest.raises(ValueError, match="no scan files"):
        sequence_scan_paths(tmp_path)


def test_summary_is_the_median_and_the_table_has_a_row_per_statistic():
    rows = [{"points": 1.0, "a": float("nan")}, {"points": 3.0, "a": 2.0}, {"points": 10.0, "a": 4.0}]
    summary = summarise(rows)
    assert summary == {"scans": 3.0, "points": 3.0, "a": 3.0}
    table = markdown_table({"x": summary, "y": {"points": 250.0}})
    assert table.splitlines()[0] == "| statistic | x | y |" and "| points | 3.00 | 250 |" in table
    assert "| a | 3.00 | - |" in table


@needs_real
def test_real_scans_kitti_hdl64_and_mulran_ouster():
    kitti = summarise(scan_statistics(np.load(path)) for path in sequence_scan_paths(REAL / "kitti_00", "all"))
    assert kitti["sensor height m"] == pytest.approx(1.73, abs=0.15)
    assert kitti["elevation p99 deg"] < 5.0 and kitti["vertical fov deg"] < 30.0
    ouster_paths = sequence_scan_paths(REAL / "mulran_riverside02_a", "train", limit=3)
    ouster = summarise(scan_statistics(np.load(path)) for path in ouster_paths)
    assert ouster["vertical fov deg"] > 28.0 and ouster["elevation p99 deg"] > 10.0


@needs_real
def test_train_role_keeps_train_scans_only():
    paths = sequence_scan_paths(REAL / "balm_realworld", "train")
    assert len(paths) == 124 and paths[-1].stem == "000123"
    with pytest.raises(ValueError, match="marks no train scans"):
        sequence_scan_paths(REAL / "mulran_riverside02_b", "train")
    assert len(sequence_scan_paths(REAL / "balm_realworld", "train", limit=5)) == 5


def test_scan_stats_command_simulated_and_real(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    scan_stats.add_arguments(parser)
    real = [str(REAL / "kitti_00")] if REAL.is_dir() else []
    out = tmp_path / "stats.json"
    args = parser.parse_args(["--simulate", "1", "--sensor", "vlp16", "--real", *real, "--role", "all",
                              "--out", str(out)])
    assert scan_stats.run(args) == 0
    columns = json.loads(out.read_text())
    assert list(columns)[:2] == ["simulated (default)", "simulated (sensor=vlp16)"]
    assert columns["simulated (sensor=vlp16)"]["elevation p99 deg"] == pytest.approx(15.0, abs=0.5)
    assert columns["simulated (default)"]["scans"] == 2.0
    assert len(columns) == 2 + len(real)
    assert "| statistic | simulated (default)" in capsys.readouterr().out
    with pytest.raises(ValueError, match="nothing to measure"):
        scan_stats.run(parser.parse_args([]))
    assert Preprocessing.from_preset({"preprocessing": {"voxel_size": 0.6, "range_crop": None}}).range_crop[1] > 1e9


def test_the_command_parser_starts_without_open3d():
    probe = ("import sys; from flat_ros.cli import build_parser; build_parser(['scan-stats', '--help']); "
             "print('open3d' in sys.modules, 'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "False False"
