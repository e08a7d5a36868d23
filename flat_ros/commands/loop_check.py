"""``flat-ros loop-check BAG --candidates FILE | --gt-topic G --out DIR``: accept or reject loop-closure candidates.

Candidates come from a CSV/JSON file (scan indices or stamps, optional ``is_loop``) or, without a file, from the
bag by the radius policy over the ground-truth (or KISS-ICP) positions. With ground truth the command reports
precision and recall of the acceptances, the precision-recall curve over confidence, and the confidence threshold
that keeps precision at 100%.
"""
from __future__ import annotations

import argparse

from flat_ros.commands.bag_eval import (add_input_arguments, add_loop_policy_arguments, add_output_arguments,
                                        add_registrar_arguments, inputs_from_args, protocol_from_args,
                                        overlap_radius_from_args, print_skips, registrar_from_args)

# The bag and plotting modules are imported by run(), so that the parser starts without them.

NAME = "loop-check"
HELP = "accept/reject loop-closure candidates from a file or a bag; precision, recall and PR curve against truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    add_input_arguments(parser)
    parser.add_argument("--candidates", default=None,
                        help="CSV/JSON candidates: target,source (indices) or target_stamp,source_stamp (s), "
                             "optional is_loop; default: the radius policy over the ground truth")
    add_loop_policy_arguments(parser)
    parser.add_argument("--min-confidence", type=float, default=0.0, help="accept at confidence >= this")
    parser.add_argument("--min-inliers", type=int, default=0, help="accept with at least this many inliers")
    parser.add_argument("--min-p-correct", type=float, default=-1.0,
                        help="accept at a calibrated p_correct >= this (FLAT with a calibration); default -1: the "
                             "registrar's default gate (the preset's, or the calibration's choice); 0: off")
    parser.add_argument("--min-overlap", type=float, default=0.3,
                        help="a candidate is a true loop when its scans overlap at least this much (ground truth)")
    add_registrar_arguments(parser)
    add_output_arguments(parser)


def p_correct_gate(requested: float, registrar: object) -> float:
    """The p_correct a candidate must reach: ``requested`` when >= 0 (0: no gate), else the registrar's default
    gate (FLAT with a calibration: the preset's, or the calibration's choice; 0 for registrars without one)."""
    if requested >= 0.0:
        return requested
    return float(getattr(registrar, "min_p_correct", None) or 0.0)


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def run(args: argparse.Namespace) -> int:
    """Check the candidates and print the verdict counts (and precision / recall with ground truth)."""
    from flat_ros.evaluation.bag_eval import make_pairs
    from flat_ros.evaluation.loop_closure import AcceptancePolicy, check_loops, read_candidates
    inputs = inputs_from_args(args)
    print_skips(inputs)
    flags = None
    if args.candidates:
        pairs, flags = read_candidates(args.candidates, inputs.source.frames, inputs.target.frames,
                                       args.sync_tolerance)
    else:
        if inputs.trajectory is None:
            raise ValueError("without --candidates, loop candidates come from positions: give --gt-topic, "
                             "--gt-file or --gt-kiss-icp")
        pairs = make_pairs(inputs, "loops", loop_radius=args.loop_radius, loop_min_gap_s=args.loop_min_gap,
                           loop_max_per_source=args.loop_max_per_source)
    registrar = registrar_from_args(args)
    gate = p_correct_gate(args.min_p_correct, registrar)
    summary = check_loops(inputs, pairs, registrar, protocol_from_args(args),
                          AcceptancePolicy(args.min_confidence, args.min_inliers, gate), args.out,
                          overlap_radius_from_args(args), args.min_overlap, flags, progress=not args.no_progress)
    print(f"{summary['candidates']} candidates, {summary['accepted']} accepted "
          f"(confidence >= {args.min_confidence:g}, inliers >= {args.min_inliers}, p_correct >= {gate:.4g})")
    if "at_thresholds" in summary:
        pr = summary["at_thresholds"]
        print(f"against {summary['ground_truth']}: {pr['true_loops']} true loops, "
              f"precision {_percent(pr['precision'])}, recall {_percent(pr['recall'])}")
        if summary["full_precision_confidence"] is None:
            print("no confidence threshold reaches 100% precision on these candidates")
        else:
            print(f"100% precision at confidence >= {summary['full_precision_confidence']:.4g} "
                  f"(recall {_percent(summary['full_precision_recall'])})")
        if summary.get("full_precision_p_correct") is not None:
            print(f"100% precision at p_correct >= {summary['full_precision_p_correct']:.8g} "
                  f"(recall {_percent(summary['full_precision_p_correct_recall'])})")
    print(f"outputs in {args.out}")
    return 0
