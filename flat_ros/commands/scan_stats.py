"""``flat-ros scan-stats``: the statistics a network sees, simulated outdoor scans against real ones, as a table."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

NAME = "scan-stats"
HELP = ("compare simulated outdoor LiDAR scans with real scan directories on the statistics the network sees "
        "(after the preset's voxelisation): points, ranges, ground, elevation, density, local shape, height")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options (without importing open3d: the simulator checks the sensor name)."""
    parser.add_argument("--real", nargs="*", default=[], metavar="DIR",
                        help="real sequence directories (scans/ beside a meta.json) or plain scan directories")
    parser.add_argument("--role", choices=("train", "all"), default="train",
                        help="real sequences with a meta.json: only their train scans (default) or all")
    parser.add_argument("--scans-per-sequence", type=int, default=20,
                        help="evenly spaced scans measured per real directory (default 20)")
    parser.add_argument("--simulate", type=int, default=0, metavar="N",
                        help="also measure the source and target scans of N simulated outdoor pairs: with the "
                             "default simulator and, when any option below is given, with those options")
    parser.add_argument("--seed", type=int, default=0, help="first simulator seed (default 0)")
    parser.add_argument("--sensor", default=None,
                        help="simulated sensor: a model of flat_ros.data.sensors.LIDAR_MODELS (hdl64e, os1_64, ...) "
                             "or 'random' (one per pair)")
    parser.add_argument("--clutter", action="store_true", help="simulate clutter and traffic")
    parser.add_argument("--height-jitter", type=float, default=0.0, help="mount height jitter, metres")
    parser.add_argument("--pitch-jitter", type=float, default=0.0, help="pitch and roll jitter, degrees")
    parser.add_argument("--preset", default="outdoor", help="preset whose preprocessing is applied (outdoor)")
    parser.add_argument("--out", default=None, help="also write the table (.md) or the figures (.json) here")


def run(args: argparse.Namespace) -> int:
    """Measure every column, print the Markdown table, write ``--out``."""
    from flat_ros.config import load_config
    from flat_ros.data.scan_statistics import (Preprocessing, files_statistics, markdown_table,
                                               scan_statistics, sequence_scan_paths, summarise)
    from flat_ros.data.simulator import simulate_pair

    if args.simulate < 0 or args.scans_per_sequence < 1:
        raise ValueError(f"--simulate must be >= 0 and --scans-per-sequence >= 1, got {args.simulate}, "
                         f"{args.scans_per_sequence}")
    if args.simulate == 0 and not args.real:
        raise ValueError("nothing to measure: give --simulate N and/or --real DIR ...")
    preprocessing = Preprocessing.from_preset(load_config(args.preset))
    options = {"sensor": args.sensor, "clutter": args.clutter, "height_jitter_m": args.height_jitter,
               "pitch_jitter_deg": args.pitch_jitter}
    variants = {"simulated (default)": {}}
    if args.sensor is not None or args.clutter or args.height_jitter > 0 or args.pitch_jitter > 0:
        variants["simulated (" + ", ".join(f"{k}={v}" for k, v in options.items() if v) + ")"] = options
    columns: dict[str, dict[str, float]] = {}
    for name, variant in (variants.items() if args.simulate else ()):
        pairs = [simulate_pair("outdoor", args.seed + k, **variant) for k in range(args.simulate)]
        columns[name] = summarise(scan_statistics(cloud, preprocessing, seed=k)
                                  for k, pair in enumerate(pairs) for cloud in (pair.source, pair.target))
    for directory in args.real:
        paths = sequence_scan_paths(directory, args.role, args.scans_per_sequence)
        columns[Path(directory).name] = files_statistics(paths, preprocessing)
    table = markdown_table(columns)
    print(table, end="")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(columns, indent=1) if out.suffix.lower() == ".json" else table, encoding="utf-8")
        print(f"wrote {out}")
    return 0
