"""``flat-ros bag-eval BAG --topic T --gt-topic G --out DIR``: evaluate registration on a recorded rosbag2 bag.

The input and registrar options are shared with ``loop-check`` (``add_input_arguments``, ``add_registrar_arguments``
and the ``*_from_args`` helpers below).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from flat_ros.bags.pair_policies import POLICIES
from flat_ros.cli_options import add_refine_argument
from flat_ros.registration.factory import GLOBAL_BASELINES, METHODS, build_registrar

if TYPE_CHECKING:
    from flat_ros.bags.ground_truth import GroundTruthSpec
    from flat_ros.evaluation.bag_eval import EvalInputs
    from flat_ros.evaluation.metrics import BenchmarkProtocol
    from flat_ros.registration.result import Registrar

# The bag and plotting modules (rosbags, matplotlib) are imported by the functions that use them, so that the
# parser (``--help``, the commands that share these options) starts without them.

NAME = "bag-eval"
HELP = "evaluate registration on a rosbag2 bag (sqlite3 or mcap) against ground truth; writes tables, plots, a bag"


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """The bag, its cloud topic(s) and the ground truth source."""
    parser.add_argument("bag", help="rosbag2 directory, or a single .db3 / .mcap file")
    parser.add_argument("--topic", default=None, help="PointCloud2 topic of the source scans (default: the only one)")
    parser.add_argument("--target-topic", default=None,
                        help="second PointCloud2 topic for the targets; each source pairs with the nearest stamp")
    parser.add_argument("--sync-tolerance", type=float, default=0.05,
                        help="seconds between paired stamps with --target-topic (default 0.05)")
    gt = parser.add_mutually_exclusive_group()
    gt.add_argument("--gt-topic", default=None,
                    help="ground truth from a PoseStamped / PoseWithCovarianceStamped / Odometry / TF topic")
    gt.add_argument("--gt-file", default=None, help="ground truth from a TUM (8 columns) or KITTI (12) poses file")
    gt.add_argument("--gt-kiss-icp", action="store_true",
                    help="no ground truth available: KISS-ICP odometry over the bag (reported as pseudo ground truth)")
    parser.add_argument("--gt-child-frame", default=None, help="child frame to take from a TF ground-truth topic")
    parser.add_argument("--extrinsic", type=float, nargs="+", default=None, metavar="V",
                        help="body_T_sensor applied to ground-truth poses: 16 (4x4), 12 (3x4) or 7 (t, quat xyzw)")
    parser.add_argument("--gt-tolerance", type=float, default=0.05,
                        help="seconds a cloud may lie outside the ground truth's time span (default 0.05)")
    parser.add_argument("--kiss-max-range", type=float, default=100.0, help="KISS-ICP max range (m)")
    parser.add_argument("--kiss-voxel", type=float, default=None, help="KISS-ICP voxel (m; default max range / 100)")


def add_registrar_arguments(parser: argparse.ArgumentParser) -> None:
    """Method, preset, weights and the success criterion."""
    parser.add_argument("--method", default="flat", choices=METHODS)
    parser.add_argument("--preset", default="outdoor", help="indoor | outdoor | path to a preset YAML")
    parser.add_argument("--weights", default=None, help="weights file (default: the preset's shipped weights)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    add_refine_argument(parser)
    parser.add_argument("--voxel-size", type=float, default=None,
                        help="fpfh_ransac / kiss_matcher voxel (m; default: the preset's baselines)")
    parser.add_argument("--max-rre", type=float, default=None,
                        help="success bound on rotation error, degrees (default: the preset's protocol: "
                             "indoor 3DMatch RMSE < 0.2 m, LiDAR KITTI RRE < 5 deg and RTE < 2 m)")
    parser.add_argument("--max-rte", type=float, default=None, help="success bound on translation error, metres")
    parser.add_argument("--overlap-radius", type=float, default=None,
                        help="distance (m) under which a point counts as overlapping "
                             "(default 0.0375 indoor, 0.5 LiDAR)")


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """Output directory, output bag storage, progress bar."""
    parser.add_argument("--out", required=True, help="output directory (created)")
    parser.add_argument("--out-storage", default=None, choices=("sqlite3", "mcap"),
                        help="storage of the output bag (default: the input's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    add_input_arguments(parser)
    parser.add_argument("--policy", default="consecutive", choices=POLICIES, help="how scans are paired")
    parser.add_argument("--k", type=int, default=5, help="every_k: keep every k-th scan")
    parser.add_argument("--keyframe-distance", type=float, default=5.0, help="keyframes: metres between keyframes")
    add_loop_policy_arguments(parser)
    add_registrar_arguments(parser)
    add_output_arguments(parser)


def add_loop_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the loop-candidate (radius) policy."""
    parser.add_argument("--loop-radius", type=float, default=10.0, help="loops: metres between revisiting scans")
    parser.add_argument("--loop-min-gap", type=float, default=30.0, help="loops: seconds between revisiting scans")
    parser.add_argument("--loop-max-per-source", type=int, default=1, help="loops: candidates per scan")


def ground_truth_from_args(args: argparse.Namespace) -> GroundTruthSpec | None:
    """The ground truth source the options name, or None when none is named."""
    if not (args.gt_topic or args.gt_file or args.gt_kiss_icp):
        return None
    from flat_ros.bags.ground_truth import GroundTruthSpec, parse_extrinsic
    extrinsic = parse_extrinsic(args.extrinsic) if args.extrinsic else None
    return GroundTruthSpec(topic=args.gt_topic, file=args.gt_file, kiss_icp=args.gt_kiss_icp,
                           child_frame=args.gt_child_frame, extrinsic=extrinsic,
                           kiss_max_range=args.kiss_max_range, kiss_voxel_size=args.kiss_voxel)


def inputs_from_args(args: argparse.Namespace) -> EvalInputs:
    """Read the bag and ground truth the options name."""
    from flat_ros.evaluation.bag_eval import load_inputs
    return load_inputs(args.bag, args.topic, args.target_topic, ground_truth_from_args(args), args.gt_tolerance)


def registrar_from_args(args: argparse.Namespace) -> Registrar:
    """The registrar the options name."""
    options: dict[str, Any] = {}
    if args.voxel_size is not None:
        if args.method not in GLOBAL_BASELINES:
            raise ValueError(f"--voxel-size applies to --method {' / '.join(GLOBAL_BASELINES)} only (FLAT's voxel "
                             f"is in the preset)")
        options["voxel_size"] = args.voxel_size
    return build_registrar(args.method, preset=args.preset, weights=args.weights, device=args.device,
                           refine=args.refine, **options)


def protocol_from_args(args: argparse.Namespace) -> BenchmarkProtocol:
    """The success criterion: the preset's protocol, with any explicit bound."""
    from flat_ros.evaluation.bag_eval import protocol_for_preset
    return protocol_for_preset(args.preset, args.max_rre, args.max_rte)


def overlap_radius_from_args(args: argparse.Namespace) -> float:
    """The overlap distance: explicit, else 3.75 cm indoor (3DMatch's) or 0.5 m for LiDAR."""
    if args.overlap_radius is not None:
        if args.overlap_radius <= 0:
            raise ValueError(f"--overlap-radius must be positive, got {args.overlap_radius}")
        return args.overlap_radius
    from flat_ros.evaluation.bag_eval import protocol_for_preset
    return 0.5 if protocol_for_preset(args.preset).name == "kitti" else 0.0375


def print_skips(inputs: EvalInputs) -> None:
    """One line about skipped messages and clouds without ground truth, when there are any."""
    skipped = inputs.source.skipped_by_reason()
    if skipped:
        print(f"skipped {sum(skipped.values())} messages: " + "; ".join(f"{n} x {r}" for r, n in skipped.items()))
    if inputs.without_ground_truth:
        print(f"left out {inputs.without_ground_truth} clouds outside the ground truth's time span")


def run(args: argparse.Namespace) -> int:
    """Evaluate and print the summary; exit 0 (the numbers are the result, not the exit code)."""
    from flat_ros.evaluation.bag_eval import evaluate_bag, make_pairs
    if ground_truth_from_args(args) is None:
        raise ValueError("bag-eval needs ground truth: --gt-topic, --gt-file or --gt-kiss-icp")
    inputs = inputs_from_args(args)
    print_skips(inputs)
    pairs = make_pairs(inputs, args.policy, args.sync_tolerance, k=args.k, keyframe_distance=args.keyframe_distance,
                       loop_radius=args.loop_radius, loop_min_gap_s=args.loop_min_gap,
                       loop_max_per_source=args.loop_max_per_source)
    summary = evaluate_bag(inputs, pairs, registrar_from_args(args), protocol_from_args(args), args.out,
                           overlap_radius_from_args(args), args.out_storage, progress=not args.no_progress)
    print(format_summary(summary))
    return 0


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as a few readable lines."""
    recall = summary["registration_recall"]
    lines = [f"ground truth: {summary['ground_truth']}",
             f"{summary['pairs']} pairs, {summary['registered']} registered, {summary['correct']} correct: "
             f"registration recall {100 * recall:.1f}% ({summary['protocol']['name']} protocol)"]
    if summary["rre_deg"]:
        lines.append(f"correct pairs: RRE mean {summary['rre_deg']['mean']:.3f} deg, "
                     f"RTE mean {summary['rte_m']['mean']:.3f} m, RMSE mean {summary['rmse_m']['mean']:.3f} m")
    seconds = summary["seconds_per_pair"]
    lines.append(f"time per pair: median {seconds['median']:.3f} s, p95 {seconds['p95']:.3f} s")
    for row in summary["recall_by_distance"]:
        high = "inf" if row["high"] is None else f"{row['high']:g}"
        lines.append(f"  distance [{row['low']:g}, {high}) m: {row['pairs']} pairs, recall {100 * row['recall']:.1f}%")
    lines.append(f"outputs in {Path(summary['output_bag']).parent}")
    return "\n".join(lines)
