"""``flat-ros calibrate --preset P``: fit the calibration of p_correct for a preset's weights and store it next to
them (the fitting itself: :mod:`flat_ros.registration.calibration_fit`)."""
from __future__ import annotations

import argparse
import json
import logging
import time
from itertools import chain
from pathlib import Path

from flat_ros.cli_options import add_time_budget_argument

NAME = "calibrate"
HELP = ("fit p_correct (the calibrated probability that an answer is right) for a preset's weights on simulator "
        "pairs (and, outdoors, pairs mined from the train ranges of posed sequences) and store it next to them")
#: Indoor pairs are all simulated: 200 pairs give about 400 answers, enough for the gate's rule (at most 1 wrong
#: answer in 200 accepted) to mean more than "none" and to rest on more than the single best-scored wrong answer.
DEFAULT_SIM_PAIRS = {"indoor": 200, "outdoor": 36}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("--preset", default="indoor", help="indoor | outdoor | path to a preset YAML")
    parser.add_argument("--weights", default=None, help="weights file (default: the preset's shipped weights)")
    parser.add_argument("--out", default=None,
                        help="calibration file to write (default: <weights>.calibration.json next to the weights)")
    parser.add_argument("--sim-pairs", type=int, default=None,
                        help="simulator pairs from seed 700000 on (default: indoor 200, outdoor 36)")
    parser.add_argument("--sequences", default=None,
                        help="directory of posed sequences (<name>/meta.json with roles.train, poses.txt, scans/): "
                             "pairs are mined from their train ranges only")
    parser.add_argument("--mined-per-sequence", type=int, default=40,
                        help="most mined pairs per sequence (default 40)")
    parser.add_argument("--rows", default=None, help="also write every fitting pair's evidence and label (JSON)")
    parser.add_argument("--device", default="cpu", help="auto | cpu | cuda (default cpu)")
    add_time_budget_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Collect the fitting answers, fit, choose min_p_correct, write the file and print its summary."""
    from flat_ros.config import load_config
    from flat_ros.registration.calibration import calibration_path, success_protocol
    from flat_ros.registration.calibration_fit import (SIM_SEED, collect, fit_rows, mined_sequence_pairs,
                                                       simulator_pairs)
    from flat_ros.registration.flat_registrar import FlatRegistrar
    from flat_ros.registration.heading_search import HeadingSearch

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    # in use the gate starts the search, so every fitting pair is searched
    searched = HeadingSearch.from_config(load_config(args.preset)).enabled
    registrar = FlatRegistrar(args.preset, weights=args.weights, device=args.device, time_budget_s=args.time_budget,
                              overrides={"heading_search": {"below_confidence": 1.0}} if searched else None,
                              use_calibration=False)
    if registrar.weights_path is None:
        raise ValueError("calibrate needs trained weights: the preset names none and --weights is not given")
    protocol = success_protocol(registrar.cfg)
    kind = "outdoor" if protocol == "kitti" else "indoor"
    count = DEFAULT_SIM_PAIRS[kind] if args.sim_pairs is None else args.sim_pairs
    if count < 0 or args.mined_per_sequence < 1:
        raise ValueError("--sim-pairs must be >= 0 and --mined-per-sequence >= 1")
    start = time.perf_counter()
    mined, mining = ([], None)
    if args.sequences:
        mined, mining = mined_sequence_pairs(args.sequences, args.mined_per_sequence)
    description = (f"{count} {kind} simulator pairs from seed {SIM_SEED} (flat_ros.registration.calibration_fit)"
                   + (f" and {len(mined)} pairs mined from the train ranges of {args.sequences}" if mined else "")
                   + f"; preset {registrar.cfg['preset']}, time budget {registrar.time_budget_s} s")
    rows = collect(registrar, chain(simulator_pairs(kind, count), mined), protocol)
    model = fit_rows(rows, registrar, protocol, description, mining)
    out = Path(args.out) if args.out else calibration_path(registrar.weights_path)
    model.save(out)
    if args.rows:
        Path(args.rows).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    data = model.data
    print(f"calibration written to {out}: {data['pairs']} pairs, {data['answers']} answers ({data['right']} right), "
          f"min_p_correct {model.min_p_correct:.4f} accepts {data['right_accepted']} right and "
          f"{data['accepted_wrong']} wrong; "
          f"ECE on the fitting pairs {data['ece_fitting']:.3f}; {time.perf_counter() - start:.0f} s")
    return 0
