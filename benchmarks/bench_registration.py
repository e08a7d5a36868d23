"""Registration speed and memory on the real pairs: FLAT per stage against FPFH + RANSAC, in the same run.

For every pair of ``../shared/data/real/pairs.json`` (the 9 indoor 3DMatch pairs under the indoor preset, the LiDAR
pairs under the outdoor preset), in one process and alternating pair by pair:

* ``FlatRegistrar`` (``register``): its per-stage timings (preprocessing, encoder, transformer, decoder, matching,
  estimation, the preset's ICP refinement), total wall and process-CPU seconds, and the process's peak resident
  memory during the registration (Linux ``VmHWM`` after a reset through ``/proc/self/clear_refs``; it includes the
  process baseline, printed too);
* ``FpfhRansacRegistrar`` at 5 cm (indoor) / 0.5 m (outdoor) on the same pair: features, RANSAC, totals, memory;
  the ratio FLAT / FPFH of the total times (target <= 1.0 on the indoor pairs);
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

Run: ``.venv/bin/python benchmarks/bench_registration.py [--threads 1 2] [--repeats 1] [--pairs ID ...]``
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
from flat_ros.registration.flat_registrar import FlatRegistrar  # noqa: E402
from flat_ros.registration.result import RegistrationResult  # noqa: E402

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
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
    preset: str
    points: tuple[int, int]
    superpoints: tuple[int, int]
    flat: MethodFigures
    fpfh: MethodFigures
    transformer_full: float
    transformer_vanilla: float
    trained: bool

    @property
    def ratio(self) -> float:
        """FLAT / FPFH total wall time."""
        return self.flat.wall / self.fpfh.wall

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

    def __init__(self, preset: str, weights: str | None, fpfh_voxel: float, repeats: int, threads: int) -> None:
        torch.manual_seed(0)
        self.preset = preset
        self.flat = FlatRegistrar(preset, weights=weights, device="cpu", parallel_clouds=threads >= 2)
        self.fpfh = FpfhRansacRegistrar(voxel_size=fpfh_voxel)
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

    def measure(self, name: str, source: np.ndarray, target: np.ndarray, truth: Any) -> PairFigures:
        """Median figures of both registrars and of the transformer ablation on one pair (after one warm-up run
        of each registrar on the first pair this preset sees)."""
        if not self.warmed:
            self.flat.register(source, target)
            self.fpfh.register(source, target)
            self.warmed = True
        flat_runs, fpfh_runs = [], []
        for _ in range(self.repeats):
            flat_runs.append(timed(lambda: self.flat.register(source, target)))
            fpfh_runs.append(timed(lambda: self.fpfh.register(source, target)))
        points_p, points_q, feats_p, feats_q = self.transformer_inputs(source, target)
        transformer = self.flat.model.transformer
        full, vanilla = [], []
        with torch.inference_mode():
            for _ in range(self.repeats):
                full.append(timed(lambda: transformer(points_p, points_q, feats_p, feats_q))[1])
                vanilla.append(timed(lambda: transformer.encode(points_p, points_q, feats_p, feats_q, None))[1])
        fpfh_keys = tuple(fpfh_runs[-1][0].timings) or ("features", "estimation")
        return PairFigures(
            pair=name, preset=self.preset, points=(len(source), len(target)),
            superpoints=(int(points_p.shape[0]), int(points_q.shape[0])),
            flat=MethodFigures.from_runs(flat_runs, FLAT_STAGES, truth),
            fpfh=MethodFigures.from_runs(fpfh_runs, fpfh_keys, truth),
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
    print(f"\n### {threads} thread(s): FLAT against FPFH + RANSAC, and the transformer ablation (wall ms, median)\n")
    print("| pair | FLAT ms | FPFH features ms | FPFH RANSAC ms | FPFH total ms | FPFH CPU ms | FPFH peak RSS MB | "
          "FPFH status | FPFH RRE deg / RTE m | FLAT / FPFH | transformer full ms | vanilla ms | full / vanilla |")
    print("|" + "---|" * 13)
    for f in figures:
        print(f"| {f.pair} | {1e3 * f.flat.wall:.0f} | {1e3 * f.fpfh.stages.get('features', 0.0):.0f} | "
              f"{1e3 * f.fpfh.stages.get('estimation', 0.0):.0f} | {1e3 * f.fpfh.wall:.0f} | {1e3 * f.fpfh.cpu:.0f} | "
              f"{f.fpfh.peak_rss:.0f} | {f.fpfh.status} | {f.fpfh.errors[0]:.1f} / {f.fpfh.errors[1]:.2f} | "
              f"{f.ratio:.2f} | {1e3 * f.transformer_full:.0f} | {1e3 * f.transformer_vanilla:.0f} | "
              f"{f.transformer_ratio:.2f} |")


def summarise(figures: list[PairFigures], threads: int, baseline_rss: float) -> dict[str, Any]:
    """Medians per preset group (indoor, outdoor) and the process's RSS before any model existed.

    (No lifetime peak: resetting VmHWM per call also resets the kernel's ru_maxrss, so the per-call peaks are it.)
    """
    out: dict[str, Any] = {"threads": threads, "trained": all(f.trained for f in figures),
                           "baseline_rss": baseline_rss}
    for preset in dict.fromkeys(f.preset for f in figures):
        group = [f for f in figures if f.preset == preset]
        out[preset] = {"pairs": len(group),
                       "flat_s": statistics.median(f.flat.wall for f in group),
                       "flat_cpu_s": statistics.median(f.flat.cpu for f in group),
                       "fpfh_s": statistics.median(f.fpfh.wall for f in group),
                       "fpfh_cpu_s": statistics.median(f.fpfh.cpu for f in group),
                       "ratio": statistics.median(f.ratio for f in group),
                       "worst_ratio": max(f.ratio for f in group),
                       "flat_peak_rss": max(f.flat.peak_rss for f in group),
                       "fpfh_peak_rss": max(f.fpfh.peak_rss for f in group),
                       "transformer_ratio": statistics.median(f.transformer_ratio for f in group),
                       "stages_ms": {s: 1e3 * statistics.median(f.flat.stages[s] for f in group)
                                     for s in FLAT_STAGES}}
    return out


def run_child(args: argparse.Namespace) -> int:
    """Measure every selected pair with ``args.child`` threads and print the tables and a summary line."""
    torch.set_num_threads(args.child)
    baseline_rss = rss_mb()
    pairs = json.loads((REAL / "pairs.json").read_text())
    if args.pairs:
        pairs = [p for p in pairs if p["id"] in args.pairs]
    benches: dict[str, PairBench] = {}
    figures = []
    for pair in pairs:
        indoor = pair["category"].startswith("indoor")
        preset = args.indoor_preset if indoor else args.outdoor_preset
        if preset not in benches:
            benches[preset] = PairBench(preset, args.indoor_weights if indoor else args.outdoor_weights,
                                        0.05 if indoor else 0.5, args.repeats, args.child)
        source = np.load(REAL / pair["source"])
        target = np.load(REAL / pair["target"])
        figures.append(benches[preset].measure(pair["id"], source, target, pair["T_target_source"]))
        print(f"  {pair['id']}: FLAT {figures[-1].flat.wall:.2f} s, FPFH {figures[-1].fpfh.wall:.2f} s",
              file=sys.stderr, flush=True)
    print_tables(figures, args.child)
    print(SUMMARY + json.dumps(summarise(figures, args.child, baseline_rss)), flush=True)
    return 0


def print_summary(summaries: list[dict[str, Any]]) -> None:
    """One row per thread count and preset: medians over the pairs and the FLAT / FPFH ratio."""
    print("\n### Summary (medians over the pairs; peak RSS = the highest process RSS during any registration)\n")
    print("| threads | preset | pairs | " + " | ".join(f"{s} ms" for s in FLAT_STAGES) + " | FLAT s | FLAT CPU s | "
          "FPFH s | FPFH CPU s | FLAT / FPFH (median, worst) | FLAT peak RSS MB | FPFH peak RSS MB | transformer "
          "full / vanilla |")
    print("|" + "---|" * (len(FLAT_STAGES) + 11))
    for summary in summaries:
        for preset, g in summary.items():
            if not isinstance(g, dict):
                continue
            stages = " | ".join(f"{g['stages_ms'][s]:.0f}" for s in FLAT_STAGES)
            print(f"| {summary['threads']} | {preset} | {g['pairs']} | {stages} | {g['flat_s']:.2f} | "
                  f"{g['flat_cpu_s']:.2f} | {g['fpfh_s']:.2f} | {g['fpfh_cpu_s']:.2f} | {g['ratio']:.2f}, "
                  f"{g['worst_ratio']:.2f} | {g['flat_peak_rss']:.0f} | {g['fpfh_peak_rss']:.0f} | "
                  f"{g['transformer_ratio']:.2f} |")
    trained = all(s["trained"] for s in summaries)
    baselines = ", ".join(f"{s['baseline_rss']:.0f} MB ({s['threads']} thread(s))" for s in summaries)
    print(f"\nFLAT weights: {'trained' if trained else 'UNTRAINED (timings only; accuracy meaningless)'}; "
          f"process RSS before any model (included in every peak): {baselines}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--pairs", nargs="+", help="pair ids of pairs.json (default: all)")
    parser.add_argument("--indoor-preset", default="indoor")
    parser.add_argument("--outdoor-preset", default="outdoor")
    parser.add_argument("--indoor-weights")
    parser.add_argument("--outdoor-weights")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not (REAL / "pairs.json").is_file():
        print(f"no real pairs at {REAL}", file=sys.stderr)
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
