"""Registration speed and memory on the real pairs: FLAT per stage against FPFH + RANSAC and KISS-Matcher, in the
same run.

For every pair of ``../shared/data/real/pairs.json`` (the 9 indoor 3DMatch pairs under the indoor preset, the LiDAR
pairs under the outdoor preset) and of the real LiDAR validation pairs ``../shared/data/real_lidar/val_pairs``
(58 Ouster and Velodyne pairs, outdoor preset; ``--sets`` chooses, a set that is absent is skipped), in one process
and alternating pair by pair:

* ``FlatRegistrar`` (``register``): its per-stage timings (preprocessing, encoder, transformer, decoder, matching,
  estimation, the preset's ICP refinement), total wall and process-CPU seconds, and the process's peak resident
  memory during the registration (Linux ``VmHWM`` after a reset through ``/proc/self/clear_refs``; it includes the
  process baseline, printed too);
* ``FpfhRansacRegistrar`` at the preset's ``baselines.fpfh_ransac.voxel_size`` (5 cm indoor, 0.5 m outdoor) on the
  same pair: features, RANSAC, totals, memory; the ratio FLAT / FPFH of the total times (target <= 1.0 on the indoor
  pairs, <= 1.5 on the real LiDAR pairs);
* ``KissMatcherRegistrar`` at the preset's ``baselines.kiss_matcher.voxel_size`` (0.3 m outdoor): total time and the
  ratio FLAT / KISS-Matcher;
* the transformer alone on the pair's own superpoints and encoder features: ``FullGeometricTransformer.forward``
  (fully-geometric cross-attention: GW plan, eigen features, angle and distance cross embeddings) against
  ``encode(..., geometry=None)`` (the same blocks with vanilla cross-attention); target overhead <= 30 %.

Each figure is the median of ``--repeats`` runs after one warm-up registration. RRE / RTE against the ground truth
are printed for context only: without trained weights (the default file of the preset is used when it exists, or
``--indoor-weights`` / ``--outdoor-weights``) FLAT's transforms are meaningless.

``--threads 1 2`` (default) runs one child process per thread count, with ``OMP_NUM_THREADS`` set before torch and
open3d load so that both methods get the same number of threads (FLAT uses two by processing the two clouds side by
side, ``parallel_clouds``, with one PyTorch intra-op thread; at one thread it runs them one after the other; open3d
does not keep to one thread: its CPU seconds exceed its wall seconds); ``OMP_WAIT_POLICY=PASSIVE`` keeps idle OpenMP
workers from spinning on the shared cores. The machine is shared: CPU seconds are printed next to wall seconds, and
the ratios (both sides of the same run) matter more than absolute times. Output: markdown tables.

FLAT runs end to end with the preset as shipped (heading search and ICP refinement included), so the medians per
set are the time a user waits for a pair. Run: ``.venv/bin/python benchmarks/bench_registration.py [--threads 1 2]
[--repeats 1] [--sets real real_lidar_val] [--pairs ID ...]``
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")      # before torch and open3d start their OpenMP runtimes

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from flat_ros.geometry.transforms import rotation_error_deg, translation_error  # noqa: E402
from flat_ros.registration.baseline import FpfhRansacRegistrar  # noqa: E402
from flat_ros.registration.factory import baseline_voxel_size  # noqa: E402
from flat_ros.registration.flat_registrar import FlatRegistrar  # noqa: E402
from flat_ros.registration.kiss_matcher import KissMatcherRegistrar  # noqa: E402
from flat_ros.registration.result import RegistrationResult  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
#: The pair sets (pairs-format directories of .npy clouds), by the name ``--sets`` takes.
PAIR_SETS = {"real": SHARED_DATA / "real", "real_lidar_val": SHARED_DATA / "real_lidar" / "val_pairs"}
FLAT_STAGES = ("preprocessing", "encoder", "transformer", "decoder", "matching", "estimation", "refinement")
#: The line prefix of a child's machine-readable summary (read by the parent for the final table).
SUMMARY = "SUMMARY "


@dataclass
class MethodFigures:
    """Median figures of one registrar on one pair."""

    stages: dict[str, float]
    wall: float
    cpu: float
    peak_rss: float
    status: str
    errors: tuple[float, float]

    @classmethod
    def from_runs(cls, runs: list[tuple[RegistrationResult, float, float, float]], stage_keys: tuple[str, ...],
                  truth: Any) -> "MethodFigures":
        """Medians over the ``timed`` runs of one registrar; status and errors of its last run."""
        last = runs[-1][0]
        return cls(stages=median_dict([r[0].timings for r in runs], stage_keys),
                   wall=statistics.median(r[1] for r in runs), cpu=statistics.median(r[2] for r in runs),
                   peak_rss=max(r[3] for r in runs),
                   status=last.status if last.success else f"failed: {last.reason}", errors=errors(last, truth))


@dataclass
class PairFigures:
    """Median figures of one pair."""

    pair: str
    pair_set: str
    preset: str
    points: tuple[int, int]
    superpoints: tuple[int, int]
    flat: MethodFigures
    fpfh: MethodFigures
    kiss: MethodFigures
    transformer_full: float
    transformer_vanilla: float
    trained: bool

    @property
    def ratio(self) -> float:
        """FLAT / FPFH total wall time."""
        return self.flat.wall / self.fpfh.wall

    @property
    def kiss_ratio(self) -> float:
        """FLAT / KISS-Matcher total wall time."""
        return self.flat.wall / self.kiss.wall

    @property
    def transformer_ratio(self) -> float:
        """Fully-geometric / vanilla cross-attention transformer wall time."""
        return self.transformer_full / self.transformer_vanilla


def rss_mb(field_name: str = "VmRSS") -> float:
    """A /proc/self/status memory field in MB (Linux), else the process's lifetime peak."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith(field_name + ":"):
                return float(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def peak_rss_mb(function: Callable[[], Any]) -> tuple[Any, float]:
    """``function()``'s result and the process's peak resident memory while it ran (MB).

    The peak (VmHWM) is reset to the current RSS through /proc/self/clear_refs first; where that is impossible the
    lifetime peak is reported, which can only be higher. The figure includes the process's baseline (libraries,
    model weights): it is what the machine must hold, the quantity the 3 GB target bounds.
    """
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass
    result = function()
    return result, rss_mb("VmHWM")


def timed(function: Callable[[], Any]) -> tuple[Any, float, float, float]:
    """Result, wall seconds, process-CPU seconds and peak RSS (MB) of one call."""
    wall, cpu = time.perf_counter(), time.process_time()
    result, peak = peak_rss_mb(function)
    return result, time.perf_counter() - wall, time.process_time() - cpu, peak


def errors(result: RegistrationResult, truth: Any) -> tuple[float, float]:
    """RRE (degrees) and RTE (m) of a result against the ground truth (NaN for a failed result)."""
    if not result.success:
        return float("nan"), float("nan")
    T, T_gt = np.asarray(result.T_target_source), np.asarray(truth)
    return rotation_error_deg(T[:3, :3], T_gt[:3, :3]), translation_error(T[:3, 3], T_gt[:3, 3])


def median_dict(runs: list[dict[str, float]], keys: tuple[str, ...]) -> dict[str, float]:
    """Per-key median over runs (a key a run lacks counts as 0 s)."""
    return {key: statistics.median(run.get(key, 0.0) for run in runs) for key in keys}


class PairBench:
    """The registrars and transformer of one preset, measured on pairs."""

    def __init__(self, preset: str, weights: str | None, repeats: int, threads: int) -> None:
        torch.manual_seed(0)
        self.preset = preset
        self.flat = FlatRegistrar(preset, weights=weights, device="cpu", parallel_clouds=threads >= 2)
        self.fpfh = FpfhRansacRegistrar(voxel_size=baseline_voxel_size("fpfh_ransac", preset))
        self.kiss = KissMatcherRegistrar(voxel_size=baseline_voxel_size("kiss_matcher", preset))
        self.repeats = repeats
        self.warmed = False

    def transformer_inputs(self, source: Any, target: Any) -> tuple[Any, ...]:
        """Superpoints and encoder features of both clouds, prepared as FlatRegistrar prepares them."""
        out = []
        for cloud, name in ((source, "source"), (target, "target")):
            _, pyramid = self.flat.cloud_pyramid(cloud, name, [])
            with torch.inference_mode():
                feats = self.flat.model.backbone.encode(
                    torch.ones(len(pyramid.points[0]), int(self.flat.cfg["backbone"]["input_dim"])), pyramid)[-1]
            out.append((pyramid.points[-1], feats))
        return out[0][0], out[1][0], out[0][1], out[1][1]

    def measure(self, name: str, pair_set: str, source: np.ndarray, target: np.ndarray, truth: Any) -> PairFigures:
        """Median figures of the three registrars and of the transformer ablation on one pair (after one warm-up
        run of each registrar on the first pair this preset sees)."""
        registrars = (self.flat, self.fpfh, self.kiss)
        if not self.warmed:
            for registrar in registrars:
                registrar.register(source, target)
            self.warmed = True
        flat_runs, fpfh_runs, kiss_runs = [], [], []
        for _ in range(self.repeats):
            for registrar, runs in zip(registrars, (flat_runs, fpfh_runs, kiss_runs)):
                runs.append(timed(lambda: registrar.register(source, target)))
        points_p, points_q, feats_p, feats_q = self.transformer_inputs(source, target)
        transformer = self.flat.model.transformer
        full, vanilla = [], []
        with torch.inference_mode():
            for _ in range(self.repeats):
                full.append(timed(lambda: transformer(points_p, points_q, feats_p, feats_q))[1])
                vanilla.append(timed(lambda: transformer.encode(points_p, points_q, feats_p, feats_q, None))[1])
        fpfh_keys = tuple(fpfh_runs[-1][0].timings) or ("features", "estimation")
        return PairFigures(
            pair=name, pair_set=pair_set, preset=self.preset, points=(len(source), len(target)),
            superpoints=(int(points_p.shape[0]), int(points_q.shape[0])),
            flat=MethodFigures.from_runs(flat_runs, FLAT_STAGES, truth),
            fpfh=MethodFigures.from_runs(fpfh_runs, fpfh_keys, truth),
            kiss=MethodFigures.from_runs(kiss_runs, ("kiss_matcher",), truth),
            transformer_full=statistics.median(full), transformer_vanilla=statistics.median(vanilla),
            trained=self.flat.trained)


def print_tables(figures: list[PairFigures], threads: int) -> None:
    """The per-stage table, the comparison table and the medians, as markdown."""
    print(f"\n### {threads} thread(s): FLAT per stage (wall ms, median)\n")
    print("| pair | preset | points src/tgt | superpoints | " + " | ".join(FLAT_STAGES) + " | total ms | CPU ms |"
          " peak RSS MB | status | RRE deg / RTE m |")
    print("|" + "---|" * (len(FLAT_STAGES) + 9))
    for f in figures:
        stages = " | ".join(f"{1e3 * f.flat.stages[s]:.0f}" for s in FLAT_STAGES)
        print(f"| {f.pair} | {f.preset} | {f.points[0]}/{f.points[1]} | {f.superpoints[0]}/{f.superpoints[1]} | "
              f"{stages} | {1e3 * f.flat.wall:.0f} | {1e3 * f.flat.cpu:.0f} | {f.flat.peak_rss:.0f} | "
              f"{f.flat.status} | {f.flat.errors[0]:.1f} / {f.flat.errors[1]:.2f} |")
    print(f"\n### {threads} thread(s): FLAT against FPFH + RANSAC and KISS-Matcher, and the transformer ablation "
          f"(wall ms, median)\n")
    print("| pair | FLAT ms | FPFH features ms | FPFH RANSAC ms | FPFH total ms | FPFH CPU ms | FPFH peak RSS MB | "
          "FPFH status | FPFH RRE deg / RTE m | FLAT / FPFH | KISS ms | KISS status | KISS RRE deg / RTE m | "
          "FLAT / KISS | transformer full ms | vanilla ms | full / vanilla |")
    print("|" + "---|" * 17)
    for f in figures:
        print(f"| {f.pair} | {1e3 * f.flat.wall:.0f} | {1e3 * f.fpfh.stages.get('features', 0.0):.0f} | "
              f"{1e3 * f.fpfh.stages.get('estimation', 0.0):.0f} | {1e3 * f.fpfh.wall:.0f} | {1e3 * f.fpfh.cpu:.0f} | "
              f"{f.fpfh.peak_rss:.0f} | {f.fpfh.status} | {f.fpfh.errors[0]:.1f} / {f.fpfh.errors[1]:.2f} | "
              f"{f.ratio:.2f} | {1e3 * f.kiss.wall:.0f} | {f.kiss.status} | "
              f"{f.kiss.errors[0]:.1f} / {f.kiss.errors[1]:.2f} | {f.kiss_ratio:.2f} | "
              f"{1e3 * f.transformer_full:.0f} | {1e3 * f.transformer_vanilla:.0f} | {f.transformer_ratio:.2f} |")


def summarise(figures: list[PairFigures], threads: int, baseline_rss: float) -> dict[str, Any]:
    """Medians per pair set and preset (``real/indoor``, ``real/outdoor``, ``real_lidar_val/outdoor``) and the
    process's RSS before any model existed.

    (No lifetime peak: resetting VmHWM per call also resets the kernel's ru_maxrss, so the per-call peaks are it.)
    """
    out: dict[str, Any] = {"threads": threads, "trained": all(f.trained for f in figures),
                           "baseline_rss": baseline_rss}
    for key in dict.fromkeys(f"{f.pair_set}/{f.preset}" for f in figures):
        group = [f for f in figures if f"{f.pair_set}/{f.preset}" == key]
        out[key] = {"pairs": len(group),
                    "flat_s": statistics.median(f.flat.wall for f in group),
                    "flat_cpu_s": statistics.median(f.flat.cpu for f in group),
                    "fpfh_s": statistics.median(f.fpfh.wall for f in group),
                    "fpfh_cpu_s": statistics.median(f.fpfh.cpu for f in group),
                    "ratio": statistics.median(f.ratio for f in group),
                    "worst_ratio": max(f.ratio for f in group),
                    "kiss_s": statistics.median(f.kiss.wall for f in group),
                    "kiss_cpu_s": statistics.median(f.kiss.cpu for f in group),
                    "kiss_ratio": statistics.median(f.kiss_ratio for f in group),
                    "flat_peak_rss": max(f.flat.peak_rss for f in group),
                    "fpfh_peak_rss": max(f.fpfh.peak_rss for f in group),
                    "transformer_ratio": statistics.median(f.transformer_ratio for f in group),
                    "stages_ms": {s: 1e3 * statistics.median(f.flat.stages[s] for f in group) for s in FLAT_STAGES}}
    return out


def run_child(args: argparse.Namespace) -> int:
    """Measure every selected pair with ``args.child`` threads and print the tables and a summary line."""
    torch.set_num_threads(args.child)
    baseline_rss = rss_mb()
    benches: dict[str, PairBench] = {}
    figures = []
    for pair_set, directory, pair in selected_pairs(args):
        indoor = pair["category"].startswith("indoor")
        preset = args.indoor_preset if indoor else args.outdoor_preset
        if preset not in benches:
            benches[preset] = PairBench(preset, args.indoor_weights if indoor else args.outdoor_weights,
                                        args.repeats, args.child)
        source = np.load(directory / pair["source"])
        target = np.load(directory / pair["target"])
        figures.append(benches[preset].measure(pair["id"], pair_set, source, target, pair["T_target_source"]))
        print(f"  {pair['id']}: FLAT {figures[-1].flat.wall:.2f} s, FPFH {figures[-1].fpfh.wall:.2f} s, "
              f"KISS-Matcher {figures[-1].kiss.wall:.2f} s", file=sys.stderr, flush=True)
    print_tables(figures, args.child)
    print(SUMMARY + json.dumps(summarise(figures, args.child, baseline_rss)), flush=True)
    return 0


def selected_pairs(args: argparse.Namespace) -> list[tuple[str, Path, dict[str, Any]]]:
    """(set name, directory, pairs.json entry) of every pair of the chosen sets that are present, ``--pairs``
    applied; a set whose directory is absent is skipped with a note."""
    chosen = []
    for pair_set in args.sets:
        directory = PAIR_SETS[pair_set]
        if not (directory / "pairs.json").is_file():
            print(f"skipping {pair_set}: no pairs at {directory}", file=sys.stderr)
            continue
        entries = json.loads((directory / "pairs.json").read_text())
        chosen += [(pair_set, directory, entry) for entry in entries if not args.pairs or entry["id"] in args.pairs]
    return chosen


def print_summary(summaries: list[dict[str, Any]]) -> None:
    """One row per thread count, pair set and preset: medians over the pairs and the ratios to the baselines."""
    print("\n### Summary (medians over the pairs; peak RSS = the highest process RSS during any registration)\n")
    print("| threads | set/preset | pairs | " + " | ".join(f"{s} ms" for s in FLAT_STAGES) + " | FLAT s | "
          "FLAT CPU s | FPFH s | FPFH CPU s | FLAT / FPFH (median, worst) | KISS s | KISS CPU s | "
          "FLAT / KISS (median) | FLAT peak RSS MB | FPFH peak RSS MB | transformer full / vanilla |")
    print("|" + "---|" * (len(FLAT_STAGES) + 14))
    for summary in summaries:
        for key, g in summary.items():
            if not isinstance(g, dict):
                continue
            stages = " | ".join(f"{g['stages_ms'][s]:.0f}" for s in FLAT_STAGES)
            print(f"| {summary['threads']} | {key} | {g['pairs']} | {stages} | {g['flat_s']:.2f} | "
                  f"{g['flat_cpu_s']:.2f} | {g['fpfh_s']:.2f} | {g['fpfh_cpu_s']:.2f} | {g['ratio']:.2f}, "
                  f"{g['worst_ratio']:.2f} | {g['kiss_s']:.2f} | {g['kiss_cpu_s']:.2f} | {g['kiss_ratio']:.2f} | "
                  f"{g['flat_peak_rss']:.0f} | {g['fpfh_peak_rss']:.0f} | {g['transformer_ratio']:.2f} |")
    trained = all(s["trained"] for s in summaries)
    baselines = ", ".join(f"{s['baseline_rss']:.0f} MB ({s['threads']} thread(s))" for s in summaries)
    print(f"\nFLAT weights: {'trained' if trained else 'UNTRAINED (timings only; accuracy meaningless)'}; "
          f"process RSS before any model (included in every peak): {baselines}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--sets", nargs="+", choices=sorted(PAIR_SETS), default=list(PAIR_SETS),
                        help="pair sets to measure (default: all; an absent set is skipped)")
    parser.add_argument("--pairs", nargs="+", help="pair ids of the sets' pairs.json (default: all)")
    parser.add_argument("--indoor-preset", default="indoor")
    parser.add_argument("--outdoor-preset", default="outdoor")
    parser.add_argument("--indoor-weights")
    parser.add_argument("--outdoor-weights")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not any((PAIR_SETS[name] / "pairs.json").is_file() for name in args.sets):
        print(f"no pairs at {', '.join(str(PAIR_SETS[name]) for name in args.sets)}", file=sys.stderr)
        return 1
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.child:
        return run_child(args)
    summaries = []
    for threads in args.threads:
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        command = [sys.executable, __file__, *sys.argv[1:], "--child", str(threads)]
        child = subprocess.run(command, env=env, stdout=subprocess.PIPE, text=True, check=False)
        for line in child.stdout.splitlines():
            if line.startswith(SUMMARY):
                summaries.append(json.loads(line[len(SUMMARY):]))
            else:
                print(line)
        if child.returncode != 0:
            print(f"child with {threads} thread(s) failed (exit {child.returncode})", file=sys.stderr)
            return child.returncode
    print_summary(summaries)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
