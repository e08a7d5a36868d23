"""A user's recording as one scan sequence: read from a rosbag2 bag or a scan directory, posed and index-selected.

A scan directory holds cloud files (``.npy .pcd .ply .bin``, sorted by name), either directly or under
``scans/`` with ``poses.txt`` (KITTI, world <- scan) and ``times.txt`` (seconds) beside it, the layout of
``real_lidar/sequences/<name>/``. Poses come from, in this order: a poses file given explicitly (KITTI, one line per
scan, or TUM, stamped and interpolated), a pose / odometry / TF topic of the bag, the directory's own
``poses.txt``, or KISS-ICP odometry over the whole sequence (pseudo ground truth). Index ranges (``"0-33,35-109"``)
then keep the scans to use; poses are always found for the whole recording first, so odometry sees every scan.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from flat_ros.bags.ground_truth import (Trajectory, kiss_icp_trajectory, trajectory_from_bag, trajectory_from_file)
from flat_ros.bags.reader import BagReader
from flat_ros.io.files import load_cloud

#: Cloud files a scan directory may hold (3DMatch's pickled .pth is not a LiDAR recording format).
SCAN_SUFFIXES = (".npy", ".pcd", ".ply", ".bin")
#: Stamps given to scans of a directory without times: a 10 Hz spinning LiDAR.
DEFAULT_RATE_HZ = 10.0
#: How far outside a stamped trajectory a scan's stamp may lie and still take its end pose.
POSE_TOLERANCE_NS = 50_000_000


@dataclass
class ScanSequence:
    """The scans of one recording (float32 (N, 3) each, in time order), their stamps and world <- scan poses.

    ``indices`` are the scans' numbers in the recording (kept after an index selection); ``pose_source`` says
    where the poses came from and ``pseudo`` whether they are odometry rather than ground truth; ``skipped``
    counts the messages of a bag that held no usable cloud, by reason.
    """

    name: str
    scans: list[np.ndarray]
    stamps_ns: np.ndarray
    poses: np.ndarray | None = None
    pose_source: str = "none"
    pseudo: bool = False
    indices: np.ndarray | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    origin: str = ""

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, dtype=np.int64)
        if self.indices is None:
            self.indices = np.arange(len(self.scans))
        if not self.scans or len(self.stamps_ns) != len(self.scans) or len(self.indices) != len(self.scans):
            raise ValueError(f"{self.name}: need at least one scan and one stamp and index per scan, got "
                             f"{len(self.scans)} scans, {len(self.stamps_ns)} stamps, {len(self.indices)} indices")
        if np.any(np.diff(self.stamps_ns) <= 0):
            raise ValueError(f"{self.name}: scan stamps must be strictly increasing")

    @property
    def stamps_s(self) -> np.ndarray:
        """Stamps in seconds."""
        return self.stamps_ns.astype(np.float64) * 1e-9

    def select(self, indices: Sequence[int]) -> "ScanSequence":
        """The scans whose recording numbers are in ``indices`` (every one must exist)."""
        position = {int(number): k for k, number in enumerate(self.indices)}
        missing = sorted(int(i) for i in indices if int(i) not in position)
        if missing:
            raise ValueError(f"{self.name}: no scan numbered {missing[0]} ({len(missing)} indices outside "
                             f"0..{int(self.indices[-1])})")
        keep = sorted({position[int(i)] for i in indices})
        return ScanSequence(self.name, [self.scans[k] for k in keep], self.stamps_ns[keep],
                            None if self.poses is None else self.poses[keep], self.pose_source, self.pseudo,
                            self.indices[keep], dict(self.skipped), self.origin)


def parse_index_ranges(text: str) -> list[int]:
    """``"0-33,35-109,116"`` -> [0, ..., 33, 35, ..., 109, 116] (inclusive ranges, comma separated)."""
    indices: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            lo, _, hi = part.partition("-")
            first, last = int(lo), int(hi) if hi else int(lo)
        except ValueError:
            raise ValueError(f"index range {part!r} of {text!r} is not N or N-M") from None
        if first < 0 or last < first:
            raise ValueError(f"index range {part!r} of {text!r} must satisfy 0 <= N <= M")
        indices.extend(range(first, last + 1))
    return indices


def scan_files(directory: str | Path) -> list[Path]:
    """The cloud files of a scan directory (or of its ``scans/``), sorted by name."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"scan directory '{directory}' does not exist")
    folder = directory / "scans" if (directory / "scans").is_dir() else directory
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)
    if not files:
        raise ValueError(f"{folder}: no scans ({', '.join(SCAN_SUFFIXES)} files)")
    return files


def _read_times(path: Path, count: int) -> np.ndarray:
    seconds = np.loadtxt(path, ndmin=1, dtype=np.float64)
    if seconds.ndim != 1 or len(seconds) != count or not np.isfinite(seconds).all():
        raise ValueError(f"{path}: expected {count} finite times (seconds, one a line), got {seconds.shape}")
    return np.round(seconds * 1e9).astype(np.int64)


def read_scan_directory(directory: str | Path, times: str | Path | None = None) -> ScanSequence:
    """A scan directory's clouds and stamps (``times``, else its ``times.txt``, else 10 Hz), with the poses of
    its ``poses.txt`` when there is one."""
    directory = Path(directory)
    files = scan_files(directory)
    times_file = Path(times) if times else directory / "times.txt"
    if times_file.is_file():
        stamps = _read_times(times_file, len(files))
    elif times:
        raise FileNotFoundError(f"times file '{times}' does not exist")
    else:
        stamps = np.round(np.arange(len(files)) / DEFAULT_RATE_HZ * 1e9).astype(np.int64)
    sequence = ScanSequence(directory.name, [load_cloud(p).astype(np.float32) for p in files], stamps,
                            origin=f"scan directory {directory}")
    if (directory / "poses.txt").is_file():
        _attach(sequence, trajectory_from_file(directory / "poses.txt", sequence.stamps_ns))
    return sequence


def read_bag_sequence(bag: str | Path, topic: str | None = None, pose_topic: str | None = None,
                      child_frame: str | None = None) -> ScanSequence:
    """The clouds of a bag's PointCloud2 ``topic`` (the only one when None), posed from ``pose_topic`` if given."""
    with BagReader(bag) as reader:
        clouds = reader.read_clouds(topic)
        trajectory = trajectory_from_bag(reader, pose_topic, child_frame) if pose_topic else None
    frames = sorted(clouds.frames, key=lambda frame: frame.stamp_ns)
    name = Path(bag).stem if Path(bag).is_file() else Path(bag).name
    sequence = ScanSequence(name, [f.points for f in frames], np.array([f.stamp_ns for f in frames]),
                            skipped=clouds.skipped_by_reason(), origin=f"bag {bag} topic {clouds.topic}")
    if trajectory is not None:
        _attach(sequence, trajectory)
    return sequence


def _attach(sequence: ScanSequence, trajectory: Trajectory) -> None:
    """Give every scan its pose from ``trajectory``; every scan must be covered."""
    poses, covered = trajectory.poses_at(sequence.stamps_ns, POSE_TOLERANCE_NS)
    if not covered.all():
        raise ValueError(f"{sequence.name}: the poses ({trajectory.label}) do not cover {int((~covered).sum())} of "
                         f"the {len(covered)} scans (first: scan {int(np.flatnonzero(~covered)[0])}); check the "
                         f"file, the topic or the stamps")
    sequence.poses, sequence.pose_source, sequence.pseudo = poses, trajectory.label, trajectory.pseudo


def attach_poses(sequence: ScanSequence, poses_file: str | Path | None = None, kiss_icp: bool = False,
                 kiss_max_range: float = 100.0) -> ScanSequence:
    """Pose ``sequence`` from ``poses_file`` (KITTI or TUM), or by KISS-ICP when it has no poses yet or
    ``kiss_icp`` asks for it; returns the same object."""
    if poses_file is not None and kiss_icp:
        raise ValueError("choose a poses file or KISS-ICP, not both")
    if poses_file is not None:
        _attach(sequence, trajectory_from_file(poses_file, sequence.stamps_ns))
    elif kiss_icp or sequence.poses is None:
        _attach(sequence, kiss_icp_trajectory(sequence.scans, sequence.stamps_ns, kiss_max_range))
    return sequence


def load_sequence(source: str | Path, topic: str | None = None, pose_topic: str | None = None,
                  poses_file: str | Path | None = None, times: str | Path | None = None, kiss_icp: bool = False,
                  indices: Sequence[int] | None = None) -> ScanSequence:
    """A bag (a directory with metadata.yaml, or a .db3 / .mcap file) or a scan directory, posed (see the module
    notes) and reduced to ``indices``; ``topic`` and ``pose_topic`` apply to bags, ``times`` to scan directories."""
    source = Path(source)
    is_bag = (source / "metadata.yaml").is_file() or source.suffix in (".db3", ".mcap")
    if is_bag:
        if times:
            raise ValueError(f"{source}: a bag's clouds carry their own stamps; --times is for scan directories")
        sequence = read_bag_sequence(source, topic, pose_topic)
    else:
        sequence = read_scan_directory(source, times)
    attach_poses(sequence, poses_file, kiss_icp)
    return sequence.select(indices) if indices is not None else sequence
