"""``flat-ros benchmark DIR``: score a method (and optionally the baselines) on a pairs-format directory."""
from __future__ import annotations

import argparse
import sys

from flat_ros.cli_options import add_refine_argument
from flat_ros.config import load_config
from flat_ros.evaluation.benchmark import (RansacSettings, PairRecord, load_pairs, run_benchmark, summary_markdown,
                                           write_records)
from flat_ros.evaluation.metrics import SAMPLE_COUNTS
from flat_ros.registration.factory import METHODS, build_registrar
from flat_ros.registration.icp_baseline import IcpRegistrar
from flat_ros.registration.result import Registrar

NAME = "benchmark"
HELP = ("score registration on a pairs-format directory (pairs.json + clouds): IR, FMR, RR, RRE, RTE, time, "
        "and the paper's sampled-correspondence table")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("directory", help="pairs-format directory (pairs.json and the clouds it names)")
    parser.add_argument("--preset", default="indoor", help="indoor | outdoor | path to a preset YAML")
    parser.add_argument("--method", default="flat", choices=METHODS)
    parser.add_argument("--weights", default=None, help="FLAT weights file (default: the preset's shipped weights)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    add_refine_argument(parser)
    parser.add_argument("--baselines", action="store_true",
                        help="also score FPFH+RANSAC and point-to-plane ICP from identity in the same run")
    parser.add_argument("--samples", type=int, nargs="+", default=list(SAMPLE_COUNTS),
                        help="correspondence budgets of the sampled table (default: 5000 2500 1000 500 250)")
    parser.add_argument("--inlier-threshold", type=float, default=None,
                        help="inlier residual in metres (default: per protocol, 0.1 m indoor)")
    parser.add_argument("--limit", type=int, default=None, help="score only the first N pairs")
    parser.add_argument("--out", default=None, help="write one JSON object per pair and method to this file")
    parser.add_argument("--trusted", action="store_true", help="allow pickled 3DMatch .pth clouds (trusted only)")


def _registrars(args: argparse.Namespace) -> list[Registrar]:
    registrars = [build_registrar(args.method, preset=args.preset, weights=args.weights, device=args.device,
                                  refine=args.refine)]
    if args.baselines:
        if args.method != "fpfh_ransac":
            registrars.append(build_registrar("fpfh_ransac", preset=args.preset))
        registrars.append(IcpRegistrar(args.preset))
    return registrars


def _progress(record: PairRecord) -> None:
    verdict = "ok" if record.success else "FAIL"
    print(f"{record.id} {record.method}: {verdict} rre {record.rre:.2f} deg, rte {record.rte:.3f} m, "
          f"rmse {record.rmse:.3f} m, {record.seconds:.2f} s" + (f" ({record.reason})" if record.reason else ""),
          file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Run, print the markdown summary on stdout, optionally write the JSON records; 0 unless an error."""
    if any(k < 1 for k in args.samples):
        raise ValueError(f"--samples must be positive counts, got {args.samples}")
    if args.inlier_threshold is not None and not args.inlier_threshold > 0:
        raise ValueError(f"--inlier-threshold must be positive, got {args.inlier_threshold}")
    pairs = load_pairs(args.directory, args.limit)
    ransac = RansacSettings.from_config(load_config(args.preset)["estimation"])
    records = run_benchmark(pairs, _registrars(args), args.inlier_threshold, args.samples, ransac, args.trusted,
                            progress=_progress)
    title = f"flat-ros benchmark: {args.directory} ({len(pairs)} pairs, preset {args.preset})"
    print(summary_markdown(records, title, args.samples, args.inlier_threshold), end="")
    if args.out:
        write_records(args.out, records)
    return 0
