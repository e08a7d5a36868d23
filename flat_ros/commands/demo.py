"""``flat-ros demo`` (``make demo``): the main job end to end, on a simulated LiDAR drive, in a few minutes on a CPU.

1. Builds a small drive bag around a street loop with ground truth (or reuses it from ``--out``);
2. starts two ``flat_registration_node`` processes from the console entry point with the shipped parameters, on a
   private ROS_DOMAIN_ID, both in ``pair`` mode: one for the odometry (each scan against the previous one), one
   for the loop-closure checks. (``sequential`` mode keeps its keyframe after a rejected scan, as a robot should,
   so its pairs depend on the verdicts: a replay that scores fixed pairs needs ``pair`` mode.)
3. replays the bag through them over DDS with bag-play: every scan to the odometry node, the loop candidates (scans
   that revisit an earlier place) to the pair node; prints one line per result;
4. prints the summary against the ground truth and leaves, under ``--out``/latest, the node output bags, the
   bag-eval / loop-check tables and plots, and demo.png (trajectory, the node's odometry and the loop closures).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from flat_ros.cli_options import REFINEMENTS
from flat_ros.commands.bag_eval import format_summary
from flat_ros.commands.bag_play import format_loop_summary
from flat_ros.config import load_config, resolve_weights
from flat_ros.registration.factory import METHODS

# The bag, plotting, simulator and ROS modules are imported by run(), so that the parser starts without them.

NAME = "demo"
HELP = ("the main job end to end: a simulated LiDAR drive replayed through the registration node over DDS "
        "(odometry and loop closures), summarised against ground truth")
PRESET = "outdoor"
NAMESPACE = "/flat_demo"
#: Marks a results directory as the demo's own, so that a rerun may replace it.
MARKER = "flat_ros_demo.json"
#: LiDAR overlap radius of bag-eval (m).
OVERLAP_RADIUS = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("--method", default="flat", choices=METHODS,
                        help="registration method of the node (default flat; fpfh_ransac: the classical baseline)")
    parser.add_argument("--refine", default=None, choices=REFINEMENTS,
                        help="ICP refinement of FLAT's estimate (default kiss_icp; fpfh_ransac takes none)")
    parser.add_argument("--weights", default=None, help="FLAT weights file (default: the outdoor preset's)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--out", default="out/demo", help="bag cache and results directory (default out/demo)")
    parser.add_argument("--scans", type=int, default=36, help="scans in the drive (default 36)")
    parser.add_argument("--spacing", type=float, default=2.5, help="metres between scans (default 2.5)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    parser.add_argument("--beams", type=int, default=32, help="LiDAR beams (default 32)")
    parser.add_argument("--azimuth-steps", type=int, default=1024, help="LiDAR azimuth steps (default 1024)")
    parser.add_argument("--loop-radius", type=float, default=6.0,
                        help="loop candidates: metres between revisiting scans (default 6)")
    parser.add_argument("--loop-min-gap", type=float, default=5.0,
                        help="loop candidates: seconds between revisiting scans (default 5)")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID of the demo (default: a private one from 101-200)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for each result")


def _refinement(args: argparse.Namespace) -> str:
    """The refinement to run, after checking that the method can be used: FLAT needs trained weights."""
    if args.method != "flat":
        if args.refine not in (None, "none"):
            raise ValueError(f"--refine {args.refine} applies to FLAT; the {args.method} baseline runs unrefined")
        return "none"
    if args.weights is not None and not Path(args.weights).is_file():
        raise FileNotFoundError(f"weights file '{args.weights}' does not exist")
    if resolve_weights(load_config(PRESET), args.weights) is None:
        expected = load_config(PRESET).get("weights") or "(none named by the preset)"
        raise ValueError(f"FLAT has no trained weights for the '{PRESET}' preset (looked for {expected} in "
                         "flat_ros/weights/): train them (flat-ros train) or pass --weights FILE. The same demo runs "
                         "with the classical baseline: flat-ros demo --method fpfh_ransac")
    return args.refine or "kiss_icp"


def _results_dir(out: Path) -> Path:
    """``out/latest``, emptied if an earlier demo made it; anything else there is an error, never deleted."""
    results = out / "latest"
    if results.exists():
        if not (results / MARKER).is_file():
            raise ValueError(f"'{results}' exists but was not written by the demo; choose another --out")
        shutil.rmtree(results)
    results.mkdir(parents=True)
    return results


def _node_parameters(args: argparse.Namespace, refinement: str, name: str) -> dict[str, Any]:
    """Parameters of one demo node on top of config/flat_node.yaml: pair mode, method, preset, sim time, reliable
    inputs."""
    parameters: dict[str, Any] = {"mode": "pair", "method": args.method, "preset": PRESET, "refinement": refinement,
                                  "device": args.device, "use_sim_time": True,
                                  **{f"qos_overrides.{NAMESPACE}/{name}/{role}.subscription.reliability": "reliable"
                                     for role in ("target", "source")}}
    if args.weights:
        parameters["weights"] = str(Path(args.weights).resolve())
    return parameters


def run(args: argparse.Namespace) -> int:
    """Build or reuse the bag, start the nodes, replay, print the results and the summary."""
    from flat_ros.bags.ground_truth import GroundTruthSpec
    from flat_ros.evaluation.bag_eval import evaluate_bag, load_inputs, make_pairs, protocol_for_preset
    from flat_ros.evaluation.bag_play import NodeAddress, NodeRegistrar, PlayOptions, play
    from flat_ros.evaluation.demo import DemoDrive, NodeProcess, ResultPrinter, ensure_drive_bag, plot_demo
    from flat_ros.evaluation.loop_closure import AcceptancePolicy, check_loops
    started = time.perf_counter()
    refinement = _refinement(args)
    drive = DemoDrive(args.scans, args.spacing, args.seed, args.beams, args.azimuth_steps)
    out = Path(args.out)
    results = _results_dir(out)
    (results / MARKER).write_text(json.dumps({"drive": drive.key, "method": args.method, "refine": refinement},
                                             indent=2), encoding="utf-8")
    bag, reused = ensure_drive_bag(out, drive)
    print(f"drive bag {bag} ({'reused' if reused else 'simulated'}): {drive.scans} LiDAR scans {drive.spacing_m:g} m "
          "apart around a street loop, ground truth on /ground_truth")
    inputs = load_inputs(bag, ground_truth=GroundTruthSpec(topic="/ground_truth"))
    odometry_pairs = make_pairs(inputs, "consecutive")
    loop_pairs = make_pairs(inputs, "loops", loop_radius=args.loop_radius, loop_min_gap_s=args.loop_min_gap)
    if not loop_pairs:
        raise ValueError("the drive has no loop candidates; use more --scans or a larger --loop-radius")
    protocol = protocol_for_preset(PRESET)
    domain = args.domain_id if args.domain_id is not None else 101 + os.getpid() % 100
    odometry_dir, loops_dir = results / "odometry", results / "loops"
    nodes = {name: NodeProcess(NodeAddress(NAMESPACE, name), _node_parameters(args, refinement, name), domain,
                               results / f"{name}_node.log")
             for name in ("odometry", "loops")}
    try:
        for node in nodes.values():
            print(f"started (ROS_DOMAIN_ID={domain}): {node.command_line}")

        def options(name: str) -> PlayOptions:
            return PlayOptions(nodes[name].address, domain, args.timeout, discovery_timeout_s=180.0)

        def odometry(registrar: NodeRegistrar) -> dict[str, Any]:
            return evaluate_bag(inputs, odometry_pairs, registrar, protocol, odometry_dir, OVERLAP_RADIUS,
                                progress=False)

        def loops(registrar: NodeRegistrar) -> dict[str, Any]:
            return check_loops(inputs, loop_pairs, registrar, protocol, AcceptancePolicy(), loops_dir,
                               OVERLAP_RADIUS, progress=False)

        odometry_summary, _ = play(inputs, odometry_pairs, options("odometry"), odometry_dir, odometry,
                                   nodes["odometry"].check_alive,
                                   ResultPrinter("odometry", inputs, len(odometry_pairs)))
        loop_summary, _ = play(inputs, loop_pairs, options("loops"), loops_dir, loops, nodes["loops"].check_alive,
                               ResultPrinter("loop", inputs, len(loop_pairs)))
    finally:
        for node in nodes.values():
            node.stop()
    plot_demo(inputs, json.loads((odometry_dir / "pairs.json").read_text(encoding="utf-8")),
              json.loads((loops_dir / "decisions.json").read_text(encoding="utf-8")),
              f"{args.method} through flat_registration_node: odometry and loop closures", results / "demo.png")
    print("\n== odometry (consecutive scans through the node) against ground truth ==")
    print(format_summary(odometry_summary))
    print("== loop closures (through the node) against ground truth ==")
    print(format_loop_summary(loop_summary))
    print(f"node output bags: {odometry_dir / 'node_bag'}, {loops_dir / 'node_bag'}")
    print(f"plot: {results / 'demo.png'}; done in {time.perf_counter() - started:.0f} s")
    return 0
