"""``flat-ros register SOURCE TARGET``: register two cloud files and print the result (or one JSON line)."""
from __future__ import annotations

import argparse
import json
import logging

import numpy as np

from flat_ros.cli_options import add_refine_argument, add_time_budget_argument
from flat_ros.io.files import load_cloud
from flat_ros.registration.factory import METHODS, build_registrar
from flat_ros.registration.result import RegistrationResult

NAME = "register"
HELP = "register a source cloud file onto a target cloud file (.ply .pcd .npy .bin, .pth with --trusted)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("source", help="source cloud file")
    parser.add_argument("target", help="target cloud file")
    parser.add_argument("--preset", default="indoor", help="indoor | outdoor | path to a preset YAML")
    parser.add_argument("--weights", default=None, help="weights file (default: the preset's shipped weights)")
    parser.add_argument("--method", default="flat", choices=METHODS)
    add_refine_argument(parser)
    add_time_budget_argument(parser)
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--trusted", action="store_true", help="allow pickled 3DMatch .pth files (trusted only)")
    parser.add_argument("--json", action="store_true", help="print exactly one JSON object on the last line")


def summary(result: RegistrationResult) -> str:
    """A readable multi-line summary of a result."""
    lines = [f"status: {result.status}" + (f" ({result.reason})" if result.reason else ""),
             f"method: {result.method} on {result.device}",
             "T_target_source:"]
    lines += ["  " + " ".join(f"{v: .6f}" for v in row) for row in np.asarray(result.T_target_source)]
    lines.append(f"correspondences: {len(result.correspondences)}, inliers: {result.inliers} "
                 f"({100 * result.inlier_ratio:.1f}%), inlier RMSE: {result.inlier_rmse:.4f} m, "
                 f"confidence: {result.confidence:.3f}")
    p_correct = "n/a (no calibration)" if result.p_correct is None else f"{result.p_correct:.3f}"
    gate = "" if result.min_p_correct is None else f" (gate p_correct >= {result.min_p_correct:.3f})"
    lines.append(f"p_correct: {p_correct}, accepted: {'yes' if result.accepted else 'no'}{gate}")
    if result.refinement is not None:
        r = result.refinement
        lines.append(f"refinement {r.method}: fitness {r.fitness:.3f}, rmse {r.rmse:.4f} m, moved "
                     f"{r.translation_change:.3f} m / {r.rotation_change_deg:.2f} deg")
    lines.append("timings: " + ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in result.timings.items())
                 + f" (total {result.seconds:.3f} s)")
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Load both clouds, register, print; exit 0 when registration succeeded, 1 when it failed."""
    if args.json:
        logging.disable(logging.WARNING)  # keep stdout machine-readable; warnings travel in the JSON
    # non-finite rows reach the registrar, which counts them in the result (or fails the pair when none is left)
    source = load_cloud(args.source, trusted=args.trusted, keep_non_finite=True)
    target = load_cloud(args.target, trusted=args.trusted, keep_non_finite=True)
    options = {} if args.method != "flat" or args.time_budget == "preset" else {"time_budget_s": args.time_budget}
    registrar = build_registrar(args.method, preset=args.preset, weights=args.weights, device=args.device,
                                refine=args.refine, **options)
    result = registrar.register(source, target)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(summary(result))
    return 0 if result.success else 1
