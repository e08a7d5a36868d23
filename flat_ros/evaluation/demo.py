"""The pieces of ``flat-ros demo``: a cached simulated drive bag, node processes, result lines and the demo plot.

The demo drives the product as a user would: ``flat_registration_node`` started from its console entry point with
the shipped parameters file, fed over DDS by bag-play (:mod:`flat_ros.evaluation.bag_play`) on a private
ROS_DOMAIN_ID, so nothing else on the machine hears it.
"""
from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.figure import Figure

from flat_ros.bags.ground_truth import relative_transform
from flat_ros.bags.reader import CloudFrame
from flat_ros.config import config_dirs
from flat_ros.evaluation.bag_eval import EvalInputs
from flat_ros.evaluation.bag_play import NodeAddress
from flat_ros.evaluation.metrics import rre_deg, rte
from flat_ros.registration.result import RegistrationResult

#: Where the demo bag's stamps start (seconds since the epoch), as a recorded bag's do; the node drops stamp 0.
EPOCH_S = 1_700_000_000.0
NODE_EXECUTABLE = "flat_registration_node"
PARAMS_FILE = "flat_node.yaml"


@dataclass(frozen=True)
class DemoDrive:
    """The simulated drive: enough scans spaced so that it laps its street loop (loop closures exist)."""

    scans: int = 36
    spacing_m: float = 2.5
    seed: int = 0
    beams: int = 32
    azimuth_steps: int = 1024

    def __post_init__(self) -> None:
        if self.scans < 3 or not self.spacing_m > 0 or self.beams < 1 or self.azimuth_steps < 8:
            raise ValueError(f"a demo drive needs >= 3 scans, a positive spacing, >= 1 beam and >= 8 azimuth steps, "
                             f"got {self}")

    @property
    def key(self) -> str:
        """A directory name that changes whenever the drive would."""
        return (f"drive_seed{self.seed}_n{self.scans}_d{self.spacing_m:g}m_{self.beams}x{self.azimuth_steps}")


def ensure_drive_bag(cache_dir: str | Path, drive: DemoDrive) -> tuple[Path, bool]:
    """The drive's bag in ``cache_dir`` (LiDAR on /points, ground truth on /ground_truth): reused when present,
    else simulated and written. Returns (path, reused). The bag is written next to its final place and moved
    there complete, so an interrupted run never leaves a half bag to reuse."""
    from flat_ros.bags.sequence_bag import BagLayout, write_sequence_bag
    from flat_ros.data.sensors import SpinningLidar
    from flat_ros.data.simulator import simulate_drive

    cache_dir = Path(cache_dir)
    path = cache_dir / drive.key
    if (path / "metadata.yaml").is_file():
        return path, True
    partial = cache_dir / ".partial" / drive.key
    if partial.exists():
        shutil.rmtree(partial)
    partial.parent.mkdir(parents=True, exist_ok=True)
    sim = simulate_drive(drive.seed, drive.scans, drive.spacing_m,
                         lidar=SpinningLidar(beams=drive.beams, azimuth_steps=drive.azimuth_steps))
    stamps = np.round((np.asarray(sim.stamps) + EPOCH_S) * 1e9).astype(np.int64)
    write_sequence_bag(partial, sim.scans, stamps, np.stack(sim.poses), BagLayout(), "sqlite3",
                       f"flat-ros demo {drive} {sim.meta}")
    partial.rename(path)
    return path, False


def params_file() -> Path | None:
    """The shipped node parameters (config/flat_node.yaml in a checkout, or the installed share dir)."""
    for directory in config_dirs():
        if (directory / PARAMS_FILE).is_file():
            return directory / PARAMS_FILE
    return None


def _ros_value(value: Any) -> str:
    """A parameter value as ``-p name:=value`` needs it (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


class NodeProcess:
    """``flat_registration_node`` in a child process on ``domain_id``, its log in ``log_path``; stopped by SIGINT."""

    def __init__(self, address: NodeAddress, parameters: dict[str, Any], domain_id: int, log_path: Path) -> None:
        executable = Path(sys.executable).parent / NODE_EXECUTABLE
        if not executable.is_file():
            raise RuntimeError(f"the node's console entry point {executable} is missing: install the package "
                               "(make setup, or pip install -e .)")
        self.address = address
        self.log_path = log_path
        self.command = [str(executable), "--ros-args", "-r", f"__ns:={address.namespace or '/'}",
                        "-r", f"__node:={address.name}"]
        found = params_file()
        if found is not None:
            self.command += ["--params-file", str(found)]
        for name, value in parameters.items():
            self.command += ["-p", f"{name}:={_ros_value(value)}"]
        env = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        self._log = open(log_path, "w", encoding="utf-8")
        self.process = subprocess.Popen(self.command, stdout=self._log, stderr=subprocess.STDOUT, env=env)

    @property
    def command_line(self) -> str:
        """The command as a user would type it (with ROS_DOMAIN_ID set)."""
        return shlex.join(self.command)

    def check_alive(self) -> None:
        """Raise RuntimeError with the end of the node's log when the process has exited."""
        code = self.process.poll()
        if code is not None:
            self._log.flush()
            tail = self.log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-8:]
            raise RuntimeError(f"{self.address.full_name} exited with code {code}:\n  " + "\n  ".join(tail))

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGINT (a clean shutdown), then SIGKILL after ``timeout_s``; returns the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()
        return int(self.process.returncode)


class ResultPrinter:
    """Prints one line per node result with its error against the ground truth (a callback of NodeRegistrar)."""

    def __init__(self, label: str, inputs: EvalInputs, total: int) -> None:
        if inputs.source_poses is None or inputs.target_poses is None:
            raise ValueError("the demo's result lines need ground truth")
        self.label, self.total, self.count = label, total, 0
        sequences = ((inputs.source.frames, inputs.source_poses), (inputs.target.frames, inputs.target_poses))
        self._poses = {id(frame): pose for frames, poses in sequences for frame, pose in zip(frames, poses)}

    def __call__(self, source: CloudFrame, target: CloudFrame, result: RegistrationResult) -> None:
        self.count += 1
        head = f"{self.label:<8} {self.count:>3}/{self.total:<3} scan {source.index:>3} -> {target.index:<3}"
        seconds = result.timings.get("node_round_trip", 0.0)
        if not result.success:
            print(f"{head} {result.reason}  ({seconds:.2f} s)", flush=True)
            return
        truth = relative_transform(self._poses[id(target)], self._poses[id(source)])
        print(f"{head} accepted  {result.inliers:>5} inliers  confidence {result.confidence:.2f}  "
              f"RRE {rre_deg(result.T_target_source, truth):5.2f} deg  RTE {rte(result.T_target_source, truth):5.2f} m"
              f"  ({seconds:.2f} s)", flush=True)


def chained_poses(start: np.ndarray, records: Sequence[dict[str, Any]]) -> np.ndarray:
    """World poses from a start pose and consecutive relative estimates (``T_est`` of pairs.json rows, in order)."""
    poses = [np.asarray(start, dtype=float)]
    for record in records:
        poses.append(poses[-1] @ np.asarray(record["T_est"], dtype=float))
    return np.stack(poses)


def plot_demo(inputs: EvalInputs, odometry: Sequence[dict[str, Any]], loops: Sequence[dict[str, Any]],
              title: str, path: Path) -> None:
    """Top view: ground truth, the node's odometry chained from its consecutive-scan poses, and every loop candidate
    (green: closed correctly, red: accepted but wrong, grey: rejected)."""
    if inputs.source_poses is None:
        raise ValueError("the demo plot needs ground truth")
    truth = inputs.source_poses[:, :3, 3]
    by_index = {frame.index: pose[:3, 3] for frame, pose in zip(inputs.source.frames, inputs.source_poses)}
    estimate = chained_poses(inputs.source_poses[0], odometry)[:, :3, 3]
    figure = Figure(figsize=(7, 7))
    axes = figure.subplots()
    axes.plot(truth[:, 0], truth[:, 1], "-", color="black", lw=1.5, label="ground truth")
    axes.plot(estimate[:, 0], estimate[:, 1], "--", color="tab:blue", lw=1.5, label="node odometry (chained)")
    colours = {"closed": "tab:green", "wrong": "tab:red", "rejected": "tab:gray"}
    for decision in loops:
        outcome = ("closed" if decision["true_positive"] else "wrong") if decision["accepted"] else "rejected"
        a, b = by_index[decision["target_index"]], by_index[decision["source_index"]]
        axes.plot([a[0], b[0]], [a[1], b[1]], "-o", color=colours[outcome], lw=2.5, ms=6, zorder=3)
    for outcome, colour in colours.items():
        axes.plot([], [], "-o", color=colour, lw=2.5, ms=6, label=f"loop candidate: {outcome}")
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_title(title)
    axes.legend(loc="best")
    figure.savefig(path, dpi=110, bbox_inches="tight")
