"""``flat-ros benchmark DIR``: score a method (and optionally the baselines) on a pairs-format directory."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from flat_ros.cli_options import add_refine_argument, add_time_budget_argument
from flat_ros.config import load_config
from flat_ros.evaluation.metrics import SAMPLE_COUNTS
from flat_ros.registration.factory import GLOBAL_BASELINES, METHODS, build_registrar

if TYPE_CHECKING:
    from flat_ros.evaluation.benchmark import PairRecord
    from flat_ros.registration.result import Registrar

# The benchmark, plotting and baseline modules (torch, open3d, matplotlib) are imported by the functions that use
# them, so that the parser starts without them.

NAME = "benchmark"
HELP = ("score registration on a pairs-format directory (pairs.json + clouds): IR, FMR, RR, RRE, RTE, time, "
        "the paper's sampled-correspondence table, recall by yaw, and with --rotations recall by rotation angle")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("directory", help="pairs-format directory (pairs.json and the clouds it names)")
    parser.add_argument("--preset", default="indoor", help="indoor | outdoor | path to a preset YAML")
    parser.add_argument("--method", default="flat", choices=METHODS)
    parser.add_argument("--weights", default=None, help="FLAT weights file (default: the preset's shipped weights)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    add_refine_argument(parser)
    parser.add_argument("--baselines", action="store_true",
                        help="also score FPFH+RANSAC, KISS-Matcher and point-to-plane ICP from identity in the "
                             "same run")
    parser.add_argument("--rotations", type=int, default=0,
                        help="also score each pair with its source turned by this many random rotations (uniform "
                             "on SO(3), the ground truth turned with it) and print recall by rotation angle; with "
                             "--out, a PNG of recall against angle is written next to the JSON")
    parser.add_argument("--rotation-seed", type=int, default=0, help="seed of the random rotations (default 0)")
    parser.add_argument("--category", default=None,
                        help="score only the pairs whose category starts with this (e.g. indoor)")
    parser.add_argument("--samples", type=int, nargs="+", default=list(SAMPLE_COUNTS),
                        help="correspondence budgets of the sampled table (default: 5000 2500 1000 500 250)")
    parser.add_argument("--inlier-threshold", type=float, default=None,
                        help="inlier residual in metres (default: per protocol, 0.1 m indoor)")
    parser.add_argument("--limit", type=int, default=None, help="score only the first N pairs")
    parser.add_argument("--out", default=None,
                        help="write the records to this file (a JSON list: one per pair, case and method)")
    parser.add_argument("--trusted", action="store_true", help="allow pickled 3DMatch .pth clouds (trusted only)")
    add_time_budget_argument(parser)


def _registrars(args: argparse.Namespace) -> list[Registrar]:
    from flat_ros.registration.icp_baseline import IcpRegistrar
    options = {} if args.method != "flat" or args.time_budget == "preset" else {"time_budget_s": args.time_budget}
    registrars = [build_registrar(args.method, preset=args.preset, weights=args.weights, device=args.device,
                                  refine=args.refine, **options)]
    if args.baselines:
        registrars += [build_registrar(method, preset=args.preset) for method in GLOBAL_BASELINES
                       if method != args.method]
        registrars.append(IcpRegistrar(args.preset))
    return registrars


def _progress(record: PairRecord) -> None:
    verdict = "ok" if record.success else "FAIL"
    print(f"{record.id} {record.method}: {verdict} rre {record.rre:.2f} deg, rte {record.rte:.3f} m, "
          f"rmse {record.rmse:.3f} m, {record.seconds:.2f} s" + (f" ({record.reason})" if record.reason else ""),
          file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Run, print the markdown summary on stdout, optionally write the JSON records; 0 unless an error."""
    from flat_ros.evaluation.benchmark import (RansacSettings, load_pairs, rotated_cases, run_benchmark,
                                               select_category, summary_markdown, write_records)
    if any(k < 1 for k in args.samples):
        raise ValueError(f"--samples must be positive counts, got {args.samples}")
    if args.inlier_threshold is not None and not args.inlier_threshold > 0:
        raise ValueError(f"--inlier-threshold must be positive, got {args.inlier_threshold}")
    pairs = load_pairs(args.directory, args.limit)
    if args.category is not None:
        pairs = select_category(pairs, args.category)
    cases = rotated_cases(pairs, args.rotations, args.rotation_seed)
    ransac = RansacSettings.from_config(load_config(args.preset)["estimation"])
    records = run_benchmark(cases, _registrars(args), args.inlier_threshold, args.samples, ransac, args.trusted,
                            progress=_progress)
    turned = f", {len(cases)} cases with {args.rotations} rotations each" if args.rotations else ""
    title = f"flat-ros benchmark: {args.directory} ({len(pairs)} pairs{turned}, preset {args.preset})"
    print(summary_markdown(records, title, args.samples, args.inlier_threshold), end="")
    if args.out:
        write_records(args.out, records)
        if args.rotations:
            print(f"\nrecall against rotation angle: {_plot_rotations(records, Path(args.out), title)}")
        calibrated = [r for r in records if r.p_correct is not None]
        if calibrated:
            from flat_ros.registration.calibration import save_reliability_diagram
            png = Path(args.out).with_name(Path(args.out).stem + "_reliability.png")
            save_reliability_diagram([r.p_correct for r in calibrated], [r.success for r in calibrated], png,
                                     f"p_correct on {Path(args.directory).name} (preset {args.preset})")
            print(f"\nreliability diagram of p_correct: {png}")
    elif args.rotations:
        print("\n(no PNG of recall against rotation angle: it is written next to --out)")
    return 0


def _plot_rotations(records: list[PairRecord], out: Path, title: str) -> Path:
    """The PNG of recall by rotation angle, next to the records file (``results.json`` -> ``results_rotations.png``)."""
    from flat_ros.evaluation.benchmark import rotation_bins
    from flat_ros.evaluation.recall_plot import plot_recall_by_angle
    return plot_recall_by_angle(rotation_bins(records), out.with_name(f"{out.stem}_rotations.png"), title)
