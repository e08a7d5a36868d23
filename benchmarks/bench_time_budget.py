"""Time per pair with the heading search on (the preset as shipped, time budget included) and off, and what the
calibrated p_correct gate accepts, on the real pairs.

For every pair of ``../shared/data/real/pairs.json`` (indoor 3DMatch pairs under the indoor preset, the LiDAR pairs
under the outdoor preset) and of ``../shared/data/real_lidar/val_pairs`` (outdoor preset), in one process and
alternating pair by pair, FLAT registers the pair

* ``shipped``: the preset as shipped (heading search where the preset has it, within ``time_budget_s``);
* ``off``: the heading search off (``heading_search.below_confidence`` 0), the plain pair;
* ``unbounded`` (``--unbounded``): the search without a time budget.

Printed per set and mode: pairs, median, 95th percentile and largest seconds per pair (wall), the ratio of the
shipped median to the plain one, how many pairs the search ran on and the budget stopped, the right answers
(the pair's protocol: RMSE < 0.2 m indoors, RRE < 5 deg and RTE < 2 m for LiDAR), and the default gate's verdicts:
accepted wrong / accepted right / right, with the ECE of p_correct. These pairs only measure: nothing is chosen on
them. The machine is shared, so the ratio against the plain pair (same run) matters more than absolute times.

Run: ``.venv/bin/python benchmarks/bench_time_budget.py [--sets real real_lidar_val] [--unbounded] [--limit N]``
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flat_ros.evaluation.metrics import protocol_for_category, registration_rmse, rre_deg, rte
from flat_ros.registration.calibration import expected_calibration_error
from flat_ros.registration.flat_registrar import FlatRegistrar

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SETS = {"real": SHARED / "real", "real_lidar_val": SHARED / "real_lidar" / "val_pairs"}
SEARCH_OFF = {"heading_search": {"below_confidence": 0.0}}


def _registrars(preset: str, unbounded: bool) -> dict[str, FlatRegistrar]:
    modes = {"shipped": FlatRegistrar(preset), "off": FlatRegistrar(preset, overrides=SEARCH_OFF)}
    if unbounded:
        modes["unbounded"] = FlatRegistrar(preset, time_budget_s=None)
    return modes


def _row(pair: dict, directory: Path, registrar: FlatRegistrar) -> dict:
    source, target = np.load(directory / pair["source"]), np.load(directory / pair["target"])
    start = time.perf_counter()
    result = registrar.register(source, target)
    seconds = time.perf_counter() - start
    T, truth = result.T_target_source, np.asarray(pair["T_target_source"], dtype=float)
    right = result.success and protocol_for_category(pair["category"]).success(
        rre_deg(T, truth), rte(T, truth), registration_rmse(T, truth, source))
    search = result.heading_search or {}
    return {"seconds": seconds, "right": bool(right), "p_correct": result.p_correct, "accepted": result.accepted,
            "searched": bool(search), "stopped": bool(search.get("stopped_by_budget"))}


def _summary(name: str, mode: str, rows: list[dict], plain_median: float) -> str:
    seconds = np.array([r["seconds"] for r in rows])
    right = np.array([r["right"] for r in rows])
    accepted = np.array([r["accepted"] for r in rows])
    calibrated = [r for r in rows if r["p_correct"] is not None]
    ece = expected_calibration_error([r["p_correct"] for r in calibrated], [r["right"] for r in calibrated])
    median = float(np.median(seconds))
    return (f"| {name} | {mode} | {len(rows)} | {median:.2f} | {np.percentile(seconds, 95):.2f} | "
            f"{seconds.max():.2f} | {median / plain_median:.2f} | {sum(r['searched'] for r in rows)} | "
            f"{sum(r['stopped'] for r in rows)} | {int(right.sum())} | {int(np.sum(accepted & ~right))} / "
            f"{int(np.sum(accepted & right))} / {int(right.sum())} | {ece:.3f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    parser.add_argument("--unbounded", action="store_true", help="also run the search without a time budget")
    parser.add_argument("--limit", type=int, default=None, help="first N pairs of each set")
    parser.add_argument("--rows", default=None, help="write every pair's figures to this JSON file")
    args = parser.parse_args()
    lines = ["| set | mode | pairs | median (s) | p95 (s) | max (s) | median / off | searched | stopped by budget | "
             "right | accepted wrong / accepted right / right | ECE |", "|---" * 12 + "|"]
    everything = {}
    registrars: dict[str, dict[str, FlatRegistrar]] = {}
    for name in args.sets:
        directory = SETS[name]
        if not (directory / "pairs.json").is_file():
            print(f"{name}: {directory} absent, skipped")
            continue
        pairs = json.loads((directory / "pairs.json").read_text(encoding="utf-8"))[:args.limit]
        by_preset: dict[str, dict[str, list[dict]]] = {}
        for pair in pairs:
            preset = "indoor" if pair["category"].lower().startswith("indoor") else "outdoor"
            if preset not in registrars:
                registrars[preset] = _registrars(preset, args.unbounded)
            for mode, registrar in registrars[preset].items():
                row = _row(pair, directory, registrar)
                by_preset.setdefault(preset, {}).setdefault(mode, []).append({"id": pair["id"], **row})
                print(f"{name} {pair['id']} {mode}: {row}", flush=True)
        for preset, modes in by_preset.items():
            plain = float(np.median([r["seconds"] for r in modes["off"]]))
            lines += [_summary(f"{name} ({preset})", mode, rows, plain) for mode, rows in modes.items()]
            everything[f"{name}/{preset}"] = modes
    print("\n".join(lines))
    if args.rows:
        Path(args.rows).write_text(json.dumps(everything, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
