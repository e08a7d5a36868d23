"""``flat-ros make-bag OUT``: write a rosbag2 bag (sqlite3 or mcap) with clouds and ground-truth poses.

Sources: a KITTI odometry sequence directory, a scan directory, a pairs-format directory, or a simulated LiDAR
drive. Ground truth is
world_T_sensor of the LiDAR on its own topic (PoseStamped, Odometry or TF), so ``bag-eval --gt-topic`` reads it.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from flat_ros.bags.ground_truth import kitti_rows_to_poses, read_kitti_poses
from flat_ros.bags.sequence_bag import GT_TYPES, BagLayout, write_ground_truth, write_sequence_bag
from flat_ros.bags.writer import BagWriter
from flat_ros.geometry.transforms import invert_transform
from flat_ros.io.files import load_cloud

NAME = "make-bag"
HELP = ("write a rosbag2 bag from a KITTI sequence, a scan directory, a pairs-format directory or the simulator, "
        "with ground truth")


def write_drive_bag(out: str | Path, num_scans: int, layout: BagLayout, storage: str = "sqlite3", seed: int = 0,
                    spacing_m: float = 1.0, speed_mps: float = 10.0, beams: int = 64,
                    azimuth_steps: int = 1024) -> int:
    """A simulated street-loop LiDAR drive with exact ground truth."""
    from flat_ros.data.sensors import SpinningLidar
    from flat_ros.data.simulator import simulate_drive

    drive = simulate_drive(seed, num_scans, spacing_m, speed_mps=speed_mps,
                           lidar=SpinningLidar(beams=beams, azimuth_steps=azimuth_steps))
    stamps = np.round(np.asarray(drive.stamps) * 1e9).astype(np.int64)
    origin = f"simulate_drive(seed={seed}, num_scans={num_scans}, spacing_m={spacing_m}) {json.dumps(drive.meta)}"
    return write_sequence_bag(out, drive.scans, stamps, np.stack(drive.poses), layout, storage, origin)


def read_kitti_calib(path: Path) -> np.ndarray:
    """Tr (velodyne -> camera 0) from a KITTI calib.txt, as a 4x4 matrix."""
    for line in path.read_text(encoding="utf-8").splitlines():
        name, _, values = line.partition(":")
        if name.strip() == "Tr":
            numbers = [float(v) for v in values.split()]
            if len(numbers) != 12:
                raise ValueError(f"{path}: Tr must have 12 numbers, got {len(numbers)}")
            return kitti_rows_to_poses(np.array([numbers]))[0]
    raise ValueError(f"{path}: no 'Tr:' line (velodyne to camera calibration)")


def _kitti_poses_file(sequence: Path, explicit: str | None) -> Path | None:
    """The poses file: explicit, else <seq>/poses.txt, else the dataset's poses/<seq>.txt two levels up."""
    if explicit:
        return Path(explicit)
    for candidate in (sequence / "poses.txt", sequence.parent.parent / "poses" / f"{sequence.name}.txt"):
        if candidate.is_file():
            return candidate
    return None


def write_kitti_bag(out: str | Path, sequence: str | Path, layout: BagLayout, storage: str = "sqlite3",
                    poses_file: str | None = None, max_scans: int | None = None, rate_hz: float = 10.0) -> int:
    """A KITTI odometry sequence (velodyne/*.bin, times.txt, calib.txt, poses): LiDAR poses in the first scan's
    LiDAR-aligned world, i.e. Tr^-1 P Tr with P the camera pose and Tr the velodyne-to-camera calibration.

    Without times.txt scans are stamped at ``rate_hz``; without a poses file the bag has clouds only.
    """
    sequence = Path(sequence)
    scans = sorted((sequence / "velodyne").glob("*.bin"))
    if not scans:
        raise ValueError(f"{sequence}: no velodyne/*.bin scans; expected a KITTI sequence directory")
    if max_scans is not None:
        scans = scans[:max_scans]
    times_file = sequence / "times.txt"
    if times_file.is_file():
        seconds = np.loadtxt(times_file, ndmin=1)[: len(scans)]
        if len(seconds) != len(scans):
            raise ValueError(f"{times_file}: {len(seconds)} times for {len(scans)} scans")
    else:
        seconds = np.arange(len(scans)) / rate_hz
    stamps = np.round(np.asarray(seconds) * 1e9).astype(np.int64)
    poses = None
    found = _kitti_poses_file(sequence, poses_file)
    if found is not None:
        camera = read_kitti_poses(found)[: len(scans)]
        if len(camera) != len(scans):
            raise ValueError(f"{found}: {len(camera)} poses for {len(scans)} scans")
        Tr = read_kitti_calib(sequence / "calib.txt")
        poses = invert_transform(Tr) @ camera @ Tr
    clouds = [load_cloud(path).astype(np.float32) for path in scans]
    return write_sequence_bag(out, clouds, stamps, poses, layout, storage, f"KITTI sequence {sequence}")


def write_scans_bag(out: str | Path, directory: str | Path, layout: BagLayout, storage: str = "sqlite3",
                    poses_file: str | None = None, times: str | None = None) -> tuple[int, bool]:
    """A scan directory (``flat_ros.data.sequences``: cloud files sorted by name, or ``scans/`` with ``poses.txt``
    and ``times.txt`` beside it) at its stamps, with the poses of ``poses_file`` (KITTI or TUM) or of its
    ``poses.txt`` when there are any. Returns the number of clouds and whether poses were written."""
    from flat_ros.data.sequences import attach_poses, read_scan_directory

    sequence = read_scan_directory(directory, times)
    if poses_file is not None:
        attach_poses(sequence, poses_file)
    count = write_sequence_bag(out, sequence.scans, sequence.stamps_ns, sequence.poses, layout, storage,
                               f"{sequence.origin}, poses: {sequence.pose_source}")
    return count, sequence.poses is not None


def write_pairs_bag(out: str | Path, pairs_dir: str | Path, layout: BagLayout, storage: str = "sqlite3",
                    target_topic: str = "/target", period_s: float = 1.0, offset_s: float = 0.01,
                    trusted: bool = False) -> int:
    """A pairs-format directory: pair k's target on ``target_topic`` at k * period, its source on the layout's
    topic ``offset_s`` later; ground truth puts each target at the world origin and its source at T_target_source,
    so ``bag-eval --topic SOURCE --target-topic TARGET`` evaluates exactly the listed pairs. ``trusted`` allows
    pickled 3DMatch ``.pth`` clouds."""
    pairs_dir = Path(pairs_dir)
    listing = pairs_dir / "pairs.json"
    if not listing.is_file():
        raise FileNotFoundError(f"{listing} does not exist; expected a pairs-format directory")
    entries = json.loads(listing.read_text(encoding="utf-8"))
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{listing}: expected a non-empty list of pairs")
    if not 0 < offset_s < period_s / 2:
        raise ValueError(f"need 0 < offset_s < period_s / 2, got {offset_s} and {period_s}")
    with BagWriter(out, storage) as bag:
        bag.set_custom_data("flat_ros.origin", f"pairs directory {pairs_dir}")
        bag.set_custom_data("flat_ros.pairs", json.dumps([{"id": e.get("id"), "category": e.get("category")}
                                                          for e in entries]))
        for number, entry in enumerate(entries):
            try:
                T = np.asarray(entry["T_target_source"], dtype=float)
                source = load_cloud(pairs_dir / entry["source"], trusted=trusted)
                target = load_cloud(pairs_dir / entry["target"], trusted=trusted)
            except KeyError as error:
                raise ValueError(f"{listing} pair {number}: missing key {error}") from error
            target_stamp = int(round(number * period_s * 1e9))
            source_stamp = target_stamp + int(round(offset_s * 1e9))
            bag.write_cloud(target_topic, target_stamp, layout.frame_id, target)
            bag.write_cloud(layout.topic, source_stamp, layout.frame_id, source)
            write_ground_truth(bag, layout, target_stamp, np.eye(4))
            write_ground_truth(bag, layout, source_stamp, T)
    return len(entries)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("out", help="bag directory to create (must not exist)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--kitti", metavar="SEQ_DIR", help="KITTI odometry sequence directory (velodyne/*.bin)")
    source.add_argument("--pairs", metavar="DIR", help="pairs-format directory (pairs.json + clouds)")
    source.add_argument("--simulate-drive", type=int, metavar="N", help="simulate a LiDAR drive of N scans")
    source.add_argument("--scans", metavar="DIR",
                        help="scan directory: .npy .pcd .ply .bin files sorted by name (or scans/ with poses.txt "
                             "and times.txt beside it)")
    parser.add_argument("--storage", default="sqlite3", choices=("sqlite3", "mcap"))
    parser.add_argument("--topic", default="/points", help="cloud topic (the source topic for --pairs)")
    parser.add_argument("--target-topic", default="/target", help="--pairs: topic of the target clouds")
    parser.add_argument("--gt-topic", default="/ground_truth", help="ground-truth topic")
    parser.add_argument("--gt-type", default="pose", choices=GT_TYPES,
                        help="PoseStamped, nav_msgs/Odometry or tf2_msgs/TFMessage")
    parser.add_argument("--frame-id", default="lidar", help="frame of the clouds")
    parser.add_argument("--world-frame", default="world", help="frame of the ground-truth poses")
    parser.add_argument("--trusted", action="store_true", help="--pairs: allow pickled 3DMatch .pth clouds")
    parser.add_argument("--kitti-poses", default=None, help="KITTI poses file (default: found next to the sequence)")
    parser.add_argument("--poses", default=None, help="--scans: KITTI or TUM poses file (default: DIR/poses.txt)")
    parser.add_argument("--times", default=None, help="--scans: times in seconds, one a line (default: "
                        "DIR/times.txt, else 10 Hz)")
    parser.add_argument("--max-scans", type=int, default=None, help="KITTI: only the first N scans")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed")
    parser.add_argument("--spacing", type=float, default=1.0, help="simulator: metres between scans")
    parser.add_argument("--speed", type=float, default=10.0, help="simulator: speed (m/s) that sets the stamps")
    parser.add_argument("--beams", type=int, default=64, help="simulator: LiDAR beams")
    parser.add_argument("--azimuth-steps", type=int, default=1024, help="simulator: LiDAR azimuth steps")


def run(args: argparse.Namespace) -> int:
    """Write the bag and say what is in it."""
    layout = BagLayout(args.topic, args.gt_topic, args.gt_type, args.frame_id, args.world_frame)
    if args.kitti:
        count = write_kitti_bag(args.out, args.kitti, layout, args.storage, args.kitti_poses, args.max_scans)
        if _kitti_poses_file(Path(args.kitti), args.kitti_poses) is None:
            print(f"note: no poses file found for {args.kitti}; the bag holds clouds only")
    elif args.scans:
        count, posed = write_scans_bag(args.out, args.scans, layout, args.storage, args.poses, args.times)
        if not posed:
            print(f"note: no poses for {args.scans} (no --poses, no poses.txt); the bag holds clouds only")
    elif args.pairs:
        count = write_pairs_bag(args.out, args.pairs, layout, args.storage, args.target_topic, trusted=args.trusted)
    else:
        count = write_drive_bag(args.out, args.simulate_drive, layout, args.storage, args.seed, args.spacing,
                                args.speed, args.beams, args.azimuth_steps)
    print(f"wrote {args.out} ({args.storage}): {count} {'pairs' if args.pairs else 'clouds'} on {args.topic}, "
          f"ground truth on {args.gt_topic} ({args.gt_type})")
    return 0
