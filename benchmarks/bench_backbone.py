"""KPConv-FPN backbone speed on real indoor clouds, against open3d FPFH features on the same clouds in the same run.

For each distinct indoor cloud of ``../shared/data/real`` (3DMatch fragments, 2.5 cm): first the baseline's FPFH at
5 cm (voxel down-sampling, normals, FPFH), exactly as ``FpfhRansacRegistrar`` computes it; then, for each preset
(default: the compact ``indoor`` and the paper-sized ``indoor_paper`` at 2.5 cm), preprocessing, the neighbour
pyramid, the encoder and the decoder (random, seeded weights: the time does not depend on their values; the decoder
input stands in for the transformer output), each the median of ``--repeats`` runs under ``torch.inference_mode()``.
Prints a table (wall ms per step; backbone and FPFH also as process CPU ms), the medians, the ratio backbone / FPFH
and the process's peak resident memory (``resource.getrusage``).

Peak memory is cumulative over the run (``ru_maxrss`` only grows): the figure after the first preset is its own.

Run: ``.venv/bin/python benchmarks/bench_backbone.py [--presets indoor indoor_paper] [--repeats 3] [--threads 2]``
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from flat_ros.config import load_config
from flat_ros.geometry.preprocess import preprocess_cloud
from flat_ros.geometry.pyramid import build_pyramid
from flat_ros.model.backbone import KPConvFPN
from flat_ros.registration.baseline import FpfhRansacRegistrar

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def median_seconds(function: Callable[[], Any], repeats: int) -> tuple[float, float, Any]:
    """Median wall time and median process CPU time (all threads) of ``repeats`` calls, and the last result.

    CPU time is reported next to wall time because the benchmark machine is shared: when other jobs take the cores,
    wall time grows while CPU time stays close to the work actually done.
    """
    walls, cpus, result = [], [], None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        result = function()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus), result


def indoor_clouds(real: Path) -> list[tuple[str, np.ndarray]]:
    """The distinct indoor clouds named by pairs.json, in file order."""
    pairs = json.loads((real / "pairs.json").read_text())
    names = dict.fromkeys(p[key] for p in pairs if p["category"].startswith("indoor") for key in ("source", "target"))
    return [(Path(name).stem, np.load(real / name)) for name in names]


def peak_memory_mb() -> float:
    """Peak resident set size of this process so far (Linux reports kilobytes)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def time_backbone(cfg: dict[str, Any], model: KPConvFPN, raw: np.ndarray,
                  repeats: int) -> tuple[list[float], int, int]:
    """Wall and CPU medians of preprocessing, pyramid, encoder and decoder on one raw cloud, and the point counts
    of the input and superpoint stages."""
    pre = cfg["preprocessing"]
    t_pre, c_pre, cloud = median_seconds(lambda: preprocess_cloud(raw, pre["voxel_size"], pre["max_points"],
                                                                  pre["range_crop"]), repeats)
    t_pyr, c_pyr, pyramid = median_seconds(lambda: build_pyramid(cloud, pre["voxel_size"], pre["num_stages"],
                                                                 pre["radius_factor"], pre["neighbor_limits"]),
                                           repeats)
    ones = torch.ones(len(cloud), int(cfg["backbone"]["input_dim"]))
    coarse = torch.randn(len(pyramid.points[-1]), model.decoder_input_dim)
    with torch.inference_mode():
        t_enc, c_enc, encoded = median_seconds(lambda: model.encode(ones, pyramid), repeats)
        t_dec, c_dec, _ = median_seconds(lambda: model.decode(coarse, encoded, pyramid), repeats)
    times = [t_pre, t_pyr, t_enc, t_dec, t_pre + t_pyr + t_enc + t_dec, c_pre + c_pyr + c_enc + c_dec]
    return times, len(cloud), len(pyramid.points[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["indoor", "indoor_paper"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    if not (REAL / "pairs.json").is_file():
        print(f"skipped: {REAL} is not present (the benchmark needs the real indoor clouds)")
        return 0
    torch.set_num_threads(args.threads)
    clouds = indoor_clouds(REAL)
    fpfh = FpfhRansacRegistrar(voxel_size=0.05)
    baseline = {name: median_seconds(lambda: fpfh.features(raw.astype(np.float64)), args.repeats)[:2]
                for name, raw in clouds}
    print(f"{len(clouds)} indoor clouds, {args.threads} torch threads, median of {args.repeats} runs, times in ms; "
          f"peak RSS after FPFH: {peak_memory_mb():.0f} MB")
    header = ("cloud", "points", "superpts", "preproc", "pyramid", "encode", "decode", "backbone", "bb_cpu",
              "fpfh5cm", "fpfh_cpu", "ratio")
    for preset in args.presets:
        cfg = load_config(preset)
        torch.manual_seed(0)
        model = KPConvFPN(cfg["backbone"], cfg["preprocessing"], int(cfg["transformer"]["hidden_dim"]) + 1).eval()
        print(f"\npreset {preset}: voxel {cfg['preprocessing']['voxel_size']} m, "
              f"{cfg['preprocessing']['num_stages']} stages, {sum(p.numel() for p in model.parameters())} "
              f"backbone parameters")
        print(" ".join(f"{h:>10}" for h in header))
        rows = []
        for name, raw in clouds:
            times, points, superpoints = time_backbone(cfg, model, raw, args.repeats)
            rows.append(times + list(baseline[name]))
            cells = [name, points, superpoints] + [f"{1000 * t:.1f}" for t in rows[-1]]
            print(" ".join(f"{c:>10}" for c in cells) + f" {rows[-1][4] / rows[-1][6]:>10.2f}")
        medians = [statistics.median(column) for column in zip(*rows)]
        print(" ".join(f"{c:>10}" for c in ["median", "", ""] + [f"{1000 * t:.1f}" for t in medians])
              + f" {medians[4] / medians[6]:>10.2f}")
        print(f"{preset}: backbone per cloud (median) {1000 * medians[4]:.0f} ms wall, {1000 * medians[5]:.0f} ms "
              f"CPU; FPFH at 5 cm {1000 * medians[6]:.0f} ms wall, {1000 * medians[7]:.0f} ms CPU; ratio backbone / "
              f"FPFH = {medians[4] / medians[6]:.2f} (wall), {medians[5] / medians[7]:.2f} (CPU); peak RSS so far "
              f"{peak_memory_mb():.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
