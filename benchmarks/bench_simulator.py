"""Cost of the outdoor simulator's realism options against the default simulator, in the same process.

Training generates pairs on the fly (about one pair per step), so a realistic pair should cost at most about
1.5x a default one. This script simulates the same seeds with the default options and with each variant
(interleaved, so machine load hits both alike), and prints the mean seconds per pair and the ratio variant /
default. Variants: ``realistic`` (``sensor='random'``, clutter and traffic, 0.2 m height and 2 degree tilt
jitter: the training setting), each sensor model with clutter, and clutter alone on the default sensor.

Run: ``.venv/bin/python benchmarks/bench_simulator.py [--pairs 12] [--seed 500]``
"""
from __future__ import annotations

import argparse
import time

from flat_ros.data.sensors import LIDAR_MODELS
from flat_ros.data.simulator import simulate_pair

REALISTIC = {"sensor": "random", "clutter": True, "height_jitter_m": 0.2, "pitch_jitter_deg": 2.0}


def seconds(seed: int, options: dict) -> float:
    """Wall seconds to simulate one outdoor pair (KITTI-like separations 0-60 m, overlap 0.1-0.9)."""
    start = time.perf_counter()
    simulate_pair("outdoor", seed, **options)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=12, help="seeds per variant (default 12)")
    parser.add_argument("--seed", type=int, default=500, help="first seed (default 500)")
    parser.add_argument("--variants", nargs="*", default=None, help="only these variants (default all)")
    args = parser.parse_args()
    variants = {"default": {}, "realistic": REALISTIC, "clutter only": {"clutter": True},
                **{f"{name} + clutter": {"sensor": name, "clutter": True} for name in LIDAR_MODELS}}
    if args.variants:
        variants = {name: variants[name] for name in ["default", *args.variants]}
    for options in variants.values():   # warm up: ray tables, lazy imports
        seconds(args.seed - 1, options)
    totals = dict.fromkeys(variants, 0.0)
    for k in range(args.pairs):
        for name, options in variants.items():
            totals[name] += seconds(args.seed + k, options)
    base = totals["default"] / args.pairs
    print(f"{'variant':<22} {'s / pair':>9} {'x default':>10}")
    for name, total in totals.items():
        print(f"{name:<22} {total / args.pairs:9.3f} {total / args.pairs / base:10.2f}")


if __name__ == "__main__":
    main()
