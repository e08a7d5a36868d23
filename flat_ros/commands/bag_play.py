"""``flat-ros bag-play BAG --gt-topic G --node-namespace NS --out DIR``: evaluate a RUNNING node on a bag over DDS.

The end-to-end check of the node as deployed: the bag's clouds (and /clock) are published into the node, its
outputs are recorded into ``DIR/node_bag``, and the same tables, summary and plots as ``bag-eval`` are written
(``--loop-check``: the loop-closure report of ``loop-check``, for a node in ``pair`` mode). Input, ground-truth,
policy and output options are those of ``bag-eval``; the method is the node's.
"""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from flat_ros.bags.pair_policies import POLICIES, Pair
from flat_ros.commands.bag_eval import (add_input_arguments, add_loop_policy_arguments, add_output_arguments,
                                        format_summary, ground_truth_from_args, inputs_from_args,
                                        overlap_radius_from_args, print_skips, protocol_from_args)
from flat_ros.interface import NODE_NAME

if TYPE_CHECKING:
    from flat_ros.evaluation.bag_eval import EvalInputs
    from flat_ros.evaluation.bag_play import NodeRegistrar, PlayOptions

# The bag, plotting and ROS modules are imported by the functions that use them, so that the parser starts
# without them.

NAME = "bag-play"
HELP = ("replay a bag's clouds (and /clock) into a running registration node over DDS, record its outputs and "
        "evaluate them like bag-eval (or loop-check)")


def add_node_arguments(parser: argparse.ArgumentParser) -> None:
    """Which node, on which domain, and how patient to be."""
    group = parser.add_argument_group("node")
    group.add_argument("--node-namespace", default="", help="namespace of the running node (default: none)")
    group.add_argument("--node-name", default=NODE_NAME, help=f"name of the running node (default {NODE_NAME})")
    group.add_argument("--domain-id", type=int, default=None, help="ROS domain (default: $ROS_DOMAIN_ID or 0)")
    group.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for each result (default 60)")
    group.add_argument("--discovery-timeout", type=float, default=20.0,
                       help="seconds to wait for the node to answer at start (default 20)")
    group.add_argument("--rate", type=float, default=0.0,
                       help="publish at most at this multiple of bag time (default 0: as fast as the node answers)")
    group.add_argument("--stamp-offset", type=float, default=0.0,
                       help="seconds added to every stamp sent (the node drops clouds stamped 0)")
    group.add_argument("--no-clock", action="store_true", help="do not publish /clock from the bag stamps")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    add_input_arguments(parser)
    parser.add_argument("--policy", default="consecutive", choices=POLICIES,
                        help="how scans are paired (a sequential node needs chained pairs: consecutive, every_k, "
                             "keyframes)")
    parser.add_argument("--k", type=int, default=5, help="every_k: keep every k-th scan")
    parser.add_argument("--keyframe-distance", type=float, default=5.0, help="keyframes: metres between keyframes")
    add_loop_policy_arguments(parser)
    add_node_arguments(parser)
    evaluation = parser.add_argument_group("evaluation")
    evaluation.add_argument("--preset", default=None,
                            help="success protocol: indoor (3DMatch RMSE) or outdoor (KITTI RRE/RTE); default: the "
                                 "node's preset parameter")
    evaluation.add_argument("--max-rre", type=float, default=None, help="success bound on rotation error, degrees")
    evaluation.add_argument("--max-rte", type=float, default=None, help="success bound on translation error, metres")
    evaluation.add_argument("--overlap-radius", type=float, default=None,
                            help="distance (m) under which a point counts as overlapping")
    loops = parser.add_argument_group("loop closures (a node in pair mode)")
    loops.add_argument("--loop-check", action="store_true",
                       help="check loop candidates through the node (from --candidates, else the radius policy) "
                            "and report precision, recall and the PR curve instead of the bag-eval tables")
    loops.add_argument("--candidates", default=None, help="--loop-check: CSV/JSON candidates file (as loop-check)")
    loops.add_argument("--min-confidence", type=float, default=0.0,
                       help="--loop-check: accept node-accepted results with at least this confidence")
    loops.add_argument("--min-inliers", type=int, default=0,
                       help="--loop-check: accept node-accepted results with at least this many inliers")
    loops.add_argument("--min-overlap", type=float, default=0.3,
                       help="--loop-check: a candidate is a true loop when its scans overlap this much")
    add_output_arguments(parser)


def _pairs(args: argparse.Namespace, inputs: EvalInputs) -> tuple[list[Pair], list[bool | None] | None]:
    """The pairs to replay (and, for a candidates file, their is_loop flags)."""
    from flat_ros.evaluation.bag_eval import make_pairs
    from flat_ros.evaluation.loop_closure import read_candidates
    if args.loop_check and args.candidates:
        return read_candidates(args.candidates, inputs.source.frames, inputs.target.frames, args.sync_tolerance)
    policy = "loops" if args.loop_check else args.policy
    return make_pairs(inputs, policy, args.sync_tolerance, k=args.k, keyframe_distance=args.keyframe_distance,
                      loop_radius=args.loop_radius, loop_min_gap_s=args.loop_min_gap,
                      loop_max_per_source=args.loop_max_per_source), None


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def format_loop_summary(summary: dict[str, Any]) -> str:
    """A loop-check summary as a few readable lines: acceptances, precision / recall, the 100%-precision point."""
    lines = [f"{summary['candidates']} loop candidates, {summary['accepted']} accepted"]
    if "at_thresholds" in summary:
        pr = summary["at_thresholds"]
        lines.append(f"against {summary['ground_truth']}: {pr['true_loops']} true loops, {pr['true_positives']} "
                     f"closed correctly, {pr['false_positives']} false accepted: precision {_percent(pr['precision'])}"
                     f", recall {_percent(pr['recall'])}")
        if summary["full_precision_confidence"] is None:
            lines.append("no confidence threshold reaches 100% precision on these candidates")
        else:
            lines.append(f"100% precision at confidence >= {summary['full_precision_confidence']:.4g} "
                         f"(recall {_percent(summary['full_precision_recall'])})")
    return "\n".join(lines)


def options_from_args(args: argparse.Namespace, storage: str) -> PlayOptions:
    """How to reach the node, from the options."""
    from flat_ros.evaluation.bag_play import NodeAddress, PlayOptions
    return PlayOptions(NodeAddress(args.node_namespace, args.node_name), args.domain_id, args.timeout,
                       args.discovery_timeout, args.rate, int(round(args.stamp_offset * 1e9)), not args.no_clock,
                       args.out_storage or storage)


def run(args: argparse.Namespace) -> int:
    """Replay, evaluate and print the summary; exit 0 (the numbers are the result, not the exit code)."""
    from flat_ros.evaluation.bag_eval import evaluate_bag
    from flat_ros.evaluation.bag_play import play
    from flat_ros.evaluation.loop_closure import AcceptancePolicy, check_loops
    if ground_truth_from_args(args) is None:
        raise ValueError("bag-play needs ground truth: --gt-topic, --gt-file or --gt-kiss-icp")
    if args.candidates and not args.loop_check:
        raise ValueError("--candidates goes with --loop-check")
    inputs = inputs_from_args(args)
    print_skips(inputs)
    pairs, flags = _pairs(args, inputs)
    progress = not args.no_progress

    def evaluate(registrar: NodeRegistrar) -> dict[str, Any]:
        if args.preset is None:
            args.preset = registrar.settings.preset
        protocol, radius = protocol_from_args(args), overlap_radius_from_args(args)
        if args.loop_check:
            return check_loops(inputs, pairs, registrar, protocol,
                               AcceptancePolicy(args.min_confidence, args.min_inliers), args.out, radius,
                               args.min_overlap, flags, progress=progress)
        return evaluate_bag(inputs, pairs, registrar, protocol, args.out, radius, args.out_storage,
                            progress=progress)

    summary, report = play(inputs, pairs, options_from_args(args, inputs.storage), args.out, evaluate)
    print(format_loop_summary(summary) if args.loop_check else format_summary(summary))
    print(f"node {report['node']} ({report['settings']['mode']} mode, {report['settings']['method']}): "
          f"{report['requests']} requests, {report['without_result']} without a result; its outputs are in "
          f"{report['output_bag']}")
    return 0
