"""``flat-ros simulate OUT_DIR``: generate simulated registration pairs in the pairs format and report pairs/s."""
from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from flat_ros.data.simulator import KINDS, SENSORS, simulate_pair, write_pairs_dir

NAME = "simulate"
HELP = "simulate indoor RGB-D or outdoor LiDAR pairs with ground truth and write them in the pairs format"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("out_dir", help="output directory (pairs.json + clouds/)")
    parser.add_argument("--kind", required=True, choices=KINDS)
    parser.add_argument("--pairs", type=int, default=10, help="number of pairs (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="first seed; pair k uses seed + k (default 0)")
    parser.add_argument("--overlap", type=float, nargs=2, metavar=("LO", "HI"), default=(0.1, 0.9),
                        help="overlap range of the pairs (default 0.1 0.9; 0.1 0.3 for a 3DLoMatch-like set)")
    parser.add_argument("--min-separation", type=float, default=0.0,
                        help="outdoor: least distance between the two scans in metres (10 for the KITTI protocol)")
    parser.add_argument("--max-separation", type=float, default=60.0,
                        help="outdoor: largest distance between the two scans in metres (default 60)")
    parser.add_argument("--sensor", choices=SENSORS, default=None,
                        help="outdoor: a real sensor's model, or 'random' (one per pair); default: the simulator's "
                             "HDL-64-like LiDAR")
    parser.add_argument("--clutter", action="store_true",
                        help="outdoor: vegetation, vans, signs, lamp posts, mounds and moving traffic")
    parser.add_argument("--height-jitter", type=float, default=0.0,
                        help="outdoor: draw the sensor's mount height within +- this many metres (default 0)")
    parser.add_argument("--pitch-jitter", type=float, default=0.0,
                        help="outdoor: pitch and roll each scan's sensor by up to this many degrees (default 0)")


def run(args: argparse.Namespace) -> int:
    """Generate the pairs, write them, print the rate and the overlap spread."""
    if args.pairs < 1:
        raise ValueError(f"--pairs must be >= 1, got {args.pairs}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    options = {}
    if args.kind == "outdoor":
        options.update(separation_range_m=(args.min_separation, args.max_separation), sensor=args.sensor,
                       clutter=args.clutter, height_jitter_m=args.height_jitter, pitch_jitter_deg=args.pitch_jitter)
    elif args.sensor is not None or args.clutter or args.height_jitter or args.pitch_jitter:
        raise ValueError("--sensor, --clutter, --height-jitter and --pitch-jitter apply to --kind outdoor only")
    start, cpu_start = time.perf_counter(), time.process_time()
    pairs = [simulate_pair(args.kind, args.seed + k, tuple(args.overlap), **options)
             for k in tqdm(range(args.pairs), desc=f"simulate {args.kind}", unit="pair")]
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    path = write_pairs_dir(args.out_dir, pairs)
    overlaps = np.array([p.overlap for p in pairs])
    points = np.array([len(p.source) + len(p.target) for p in pairs]) / 2
    print(f"wrote {len(pairs)} {args.kind} pairs to {path}")
    print(f"overlap: min {overlaps.min():.3f}, median {np.median(overlaps):.3f}, max {overlaps.max():.3f}; "
          f"{int(np.sum(overlaps < 0.3))} pairs below 30 %; mean points per cloud {points.mean():.0f}")
    print(f"simulation: {seconds:.2f} s wall ({cpu_seconds:.2f} s CPU), {len(pairs) / seconds:.2f} pairs/s "
          f"(writing excluded)")
    return 0
