"""``flat-ros adapt SOURCE... --out DIR``: fine-tune a preset on the user's own recordings, self-supervised.

Mines training pairs from each recording's poses (refined and checked by ICP), holds back the end of each
recording as validation, fine-tunes from the preset's weights on the mined pairs mixed with simulator pairs, and
writes ``DIR/weights.safetensors``, ``DIR/report.json`` and ``DIR/report.md`` (before / after, as the preset
runs and as the network alone, and FPFH + RANSAC on the held-back pairs). The work is done by
``flat_ros.training.adaptation``.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from typing import Sequence

from flat_ros.data.mining import FitChecks
from flat_ros.data.sequences import parse_index_ranges
from flat_ros.training.adaptation import RECIPES, SUMMARIES, AdaptSettings, SourceSpec, adapt

NAME = "adapt"
HELP = ("fine-tune FLAT on your own recordings (bags or scan directories): mined pairs, before/after report, "
        "new weights")
#: Written in place of a per-source value to keep that source's default (every scan, its own poses / times).
DEFAULT_MARK = "-"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    defaults = AdaptSettings()
    parser.add_argument("sources", nargs="+", metavar="SOURCE",
                        help="rosbag2 bags (sqlite3 / mcap) or scan directories (.npy .pcd .ply .bin, sorted by "
                             "name, or scans/ with poses.txt and times.txt beside it)")
    parser.add_argument("--out", required=True, help="output directory (weights, report, mined pairs, training run)")
    parser.add_argument("--preset", default=defaults.preset, help="outdoor | indoor | a preset YAML")
    parser.add_argument("--steps", type=int, default=defaults.steps, help="fine-tuning steps (one pair each)")
    parser.add_argument("--init-weights", default=None, help="start from these weights (default: the preset's)")
    parser.add_argument("--indices", nargs="+", default=None, metavar="RANGES",
                        help="one per source, in order: scans to use, e.g. 0-33,35-109 ('-': all)")
    parser.add_argument("--poses", nargs="+", default=None, metavar="FILE",
                        help="one per source: a KITTI (12 numbers a line) or TUM poses file ('-': the source's own "
                             "poses: --pose-topic, poses.txt, else KISS-ICP)")
    parser.add_argument("--times", nargs="+", default=None, metavar="FILE",
                        help="one per scan-directory source: times in seconds, one a line ('-': times.txt or 10 Hz)")
    parser.add_argument("--topic", default=None, help="bags: the PointCloud2 topic (default: the only one)")
    parser.add_argument("--pose-topic", default=None,
                        help="bags: a PoseStamped / Odometry / TF topic with the sensor's poses")
    parser.add_argument("--kiss-icp", action="store_true", help="pose every source by KISS-ICP odometry")
    parser.add_argument("--separation", type=float, nargs=2, default=list(defaults.separation_m),
                        metavar=("LO", "HI"), help="distance between the scans of a mined pair (m)")
    parser.add_argument("--revisit-gap", type=float, default=defaults.revisit_min_gap_s,
                        help="seconds between two scans that make a revisit pair (closer than HI in space)")
    parser.add_argument("--max-pairs", type=int, default=defaults.max_pairs,
                        help="training pairs refined at most, per source")
    parser.add_argument("--max-holdout-pairs", type=int, default=defaults.max_holdout_pairs,
                        help="held-back pairs refined at most, per source")
    parser.add_argument("--holdout", type=float, default=defaults.holdout,
                        help="share of each recording, by time at its end, held back for validation")
    parser.add_argument("--holdout-radius", type=float, default=defaults.holdout_radius_m,
                        help="held-back scans closer than this to a training scan are left out (m)")
    parser.add_argument("--min-fitness", type=float, default=FitChecks.min_fitness,
                        help="a mined pair's ICP fitness (share of source points within 0.5 m) must reach this")
    parser.add_argument("--sim-ratio", type=float, default=defaults.sim_ratio,
                        help="share of simulator pairs in the training stream, so the model does not forget")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default: the recipe's)")
    parser.add_argument("--train-config", default=None,
                        help="training recipe (default, by the preset's kind: "
                             + ", ".join(f"{kind} config/{name}.yaml" for kind, name in RECIPES.items()) + ")")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--num-workers", type=int, default=defaults.num_workers, help="data loader workers")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of pair drawing and training")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")


def _per_source(values: Sequence[str] | None, count: int, option: str) -> list[str | None]:
    """One value per source (None where the default applies)."""
    if values is None:
        return [None] * count
    if len(values) != count:
        raise ValueError(f"{option} takes one value per source ({count}), got {len(values)}; write "
                         f"'{DEFAULT_MARK}' for a source that keeps its default")
    return [None if value == DEFAULT_MARK else value for value in values]


def sources_from(args: argparse.Namespace) -> list[SourceSpec]:
    """The recordings named on the command line, each with its per-source options."""
    count = len(args.sources)
    indices = _per_source(args.indices, count, "--indices")
    poses = _per_source(args.poses, count, "--poses")
    times = _per_source(args.times, count, "--times")
    return [SourceSpec(path, args.topic, args.pose_topic, poses[k], times[k], args.kiss_icp,
                       parse_index_ranges(indices[k]) if indices[k] else None)
            for k, path in enumerate(args.sources)]


def run(args: argparse.Namespace) -> int:
    """Adapt, then print the before / after recall on the last line as JSON."""
    settings = AdaptSettings(preset=args.preset, steps=args.steps, init_weights=args.init_weights,
                             train_config=args.train_config, sim_ratio=args.sim_ratio, lr=args.lr,
                             separation_m=(args.separation[0], args.separation[1]),
                             revisit_min_gap_s=args.revisit_gap, max_pairs=args.max_pairs,
                             max_holdout_pairs=args.max_holdout_pairs, holdout=args.holdout,
                             holdout_radius_m=args.holdout_radius, seed=args.seed, device=args.device,
                             num_workers=args.num_workers, checks=replace(FitChecks(), min_fitness=args.min_fitness))
    report = adapt(sources_from(args), args.out, settings, resume=args.resume)
    if report:
        print(json.dumps({key: report[key] for key in SUMMARIES}))
    return 0
