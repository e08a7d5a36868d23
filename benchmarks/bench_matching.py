"""Speed of the matching, estimation and refinement modules at 3DMatch-like sizes, each next to a baseline run in
the same process.

Rows (median of ``--repeats`` runs after one warm-up, wall ms):

- coarse dustbin Sinkhorn on 400 x 400 superpoints (100 iterations, the automatic method) against the log-domain
  iteration; the coarse selection (mutual nearest neighbours above tau_c);
- fine Sinkhorn on 256 patch pairs of 64 x 64 points against the log-domain iteration; the fine extraction;
- point-to-node grouping of 8000 points onto 400 superpoints (KD-tree) against a dense ``cdist`` + ``argmin``
  alone, and at LiDAR size (120 000 onto 3000, where the dense matrix would not fit);
- local-to-global registration on 16 000 correspondences (250 patch pairs, half of them outliers) against
  open3d's correspondence RANSAC, and the seeded (repeatable) RANSAC against open3d's on the same input;
- KISS-ICP refinement on a real indoor pair against open3d point-to-plane ICP (skipped without the real data).

Run: ``.venv/bin/python benchmarks/bench_matching.py [--threads 2] [--repeats 5]``
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flat_ros.config import load_config
from flat_ros.geometry.transforms import apply_transform, make_transform, random_rotation
from flat_ros.matching.coarse import CoarseMatcher
from flat_ros.matching.fine import FineMatcher
from flat_ros.matching.patches import group_points
from flat_ros.matching.sinkhorn import log_optimal_transport
from flat_ros.registration.lgr import local_to_global
from flat_ros.registration.ransac import ransac_correspondences, seeded_ransac_correspondences
from flat_ros.registration.refine import refine
from flat_ros.utils.timing import median_wall_ms

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
#: The real indoor pair the refinement is timed on.
REAL_PAIR = "3dm_rk_vox_6_5"
SINKHORN_ITERATIONS = 100


def row(name: str, ours: float, base: float, base_name: str) -> None:
    """Print one comparison line: our time, the baseline's, and ours / baseline."""
    print(f"{name:<44} {ours:9.1f} ms   {base_name:<22} {base:9.1f} ms   ratio {ours / base:5.2f}")


def bench_coarse(matcher: CoarseMatcher, generator: torch.Generator, repeats: int) -> None:
    """Coarse Sinkhorn (auto against log-domain) and the coarse selection on 400 x 400 superpoints."""
    n = 400
    feats_p, feats_q = torch.randn(n, 128, generator=generator), torch.randn(n, 128, generator=generator)
    eigen_p, eigen_q = torch.rand(n, 4, generator=generator), torch.rand(n, 4, generator=generator)
    scores = (-matcher.cost(feats_p, feats_q, eigen_p, eigen_q) / matcher.temperature)[None]
    dustbin = matcher.sinkhorn.dustbin
    row(f"coarse Sinkhorn {n}x{n}, {SINKHORN_ITERATIONS} it (auto)",
        median_wall_ms(lambda: log_optimal_transport(scores, dustbin, SINKHORN_ITERATIONS), repeats),
        median_wall_ms(lambda: log_optimal_transport(scores, dustbin, SINKHORN_ITERATIONS, method="log"), repeats),
        "log-domain")
    log_assignment = matcher(feats_p, feats_q, eigen_p, eigen_q)
    print(f"coarse select (MNN, tau_c): {median_wall_ms(lambda: matcher.select(log_assignment), repeats):.1f} ms")


def bench_fine(matcher: FineMatcher, generator: torch.Generator, repeats: int) -> None:
    """Fine Sinkhorn (auto against log-domain) and the extraction on 256 patch pairs of 64 x 64 points."""
    pairs, k = 256, 64
    feats_p, feats_q = torch.randn(pairs, k, 32, generator=generator), torch.randn(pairs, k, 32, generator=generator)
    mask = torch.rand(pairs, k, generator=generator) > 0.2
    scores = torch.einsum("bkc,blc->bkl", feats_p, feats_q) / 32 ** 0.5
    dustbin = matcher.sinkhorn.dustbin
    row(f"fine Sinkhorn {pairs}x{k}x{k}, {SINKHORN_ITERATIONS} it (auto)",
        median_wall_ms(lambda: log_optimal_transport(scores, dustbin, SINKHORN_ITERATIONS, mask, mask), repeats),
        median_wall_ms(lambda: log_optimal_transport(scores, dustbin, SINKHORN_ITERATIONS, mask, mask,
                                                     method="log"), repeats), "log-domain")
    log_assignment = matcher(feats_p, feats_q, mask, mask)
    points = torch.randn(pairs, k, 3, generator=generator)
    found = len(matcher.extract(log_assignment, points, points, mask, mask)[3])
    seconds = median_wall_ms(lambda: matcher.extract(log_assignment, points, points, mask, mask), repeats)
    print(f"fine extract -> {found} correspondences: {seconds:.1f} ms")


def bench_grouping(rng: np.random.Generator, repeats: int) -> None:
    """Point-to-node grouping against a dense distance matrix, then at LiDAR size."""
    fine, nodes = rng.uniform(0, 5, (8000, 3)), rng.uniform(0, 5, (400, 3))
    fine_t, nodes_t = torch.tensor(fine), torch.tensor(nodes)
    row("group_points 8000 -> 400 (KD-tree)", median_wall_ms(lambda: group_points(fine, nodes, 64), repeats),
        median_wall_ms(lambda: torch.cdist(fine_t, nodes_t).argmin(dim=1), repeats), "dense cdist+argmin only")
    fine, nodes = rng.uniform(0, 80, (120000, 3)), rng.uniform(0, 80, (3000, 3))
    seconds = median_wall_ms(lambda: group_points(fine, nodes, 128), min(repeats, 3))
    print(f"group_points 120000 -> 3000 (LiDAR size): {seconds:.0f} ms "
          f"(a dense distance matrix would be {120000 * 3000 * 4 / 2**30:.2f} GiB)")


def bench_estimation(rng: np.random.Generator, repeats: int) -> None:
    """Local-to-global registration against correspondence RANSAC, half of the patch pairs outliers."""
    T = make_transform(random_rotation(rng), rng.normal(size=3))
    count, per_pair = 16000, 64
    source = rng.uniform(-2, 2, (count, 3))
    target = apply_transform(T, source) + rng.normal(scale=0.01, size=(count, 3))
    target[(np.arange(count) // per_pair) % 2 == 1] = rng.uniform(-3, 3, (count // 2, 3))
    pair_index, scores = np.arange(count) // per_pair, rng.uniform(0.1, 1, count)
    row(f"LGR {count} corr, {count // per_pair} pairs, 50% out",
        median_wall_ms(lambda: local_to_global(source, target, scores, pair_index, 0.1, 5, 3), repeats),
        median_wall_ms(lambda: ransac_correspondences(source, target, 0.05, 50000, 0.999), repeats),
        "open3d corr. RANSAC")
    row(f"seeded RANSAC {count} corr, 50% out",
        median_wall_ms(lambda: seeded_ransac_correspondences(source, target, 0.05, 50000, 0.999), repeats),
        median_wall_ms(lambda: ransac_correspondences(source, target, 0.05, 50000, 0.999), repeats),
        "open3d corr. RANSAC")


def bench_refinement(cfg: dict[str, Any], repeats: int) -> None:
    """KISS-ICP refinement against open3d point-to-plane on a real indoor pair (skipped without the data)."""
    if not (REAL / "pairs.json").is_file():
        print(f"refine: skipped, {REAL} is not present")
        return
    pairs = json.loads((REAL / "pairs.json").read_text(encoding="utf-8"))
    pair = next(p for p in pairs if p["id"] == REAL_PAIR)
    source, target = np.load(REAL / pair["source"]), np.load(REAL / pair["target"])
    T_gt = np.array(pair["T_target_source"])
    settings = cfg["refinement"]
    row(f"refine kiss_icp, real pair ({len(source)}/{len(target)} pts)",
        median_wall_ms(lambda: refine(source, target, T_gt, "kiss_icp", settings), repeats),
        median_wall_ms(lambda: refine(source, target, T_gt, "open3d", settings), repeats), "refine open3d p2plane")


def main() -> None:
    """Parse the options and print every row."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per figure (default 5)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config("indoor")
    generator = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        bench_coarse(CoarseMatcher(cfg["coarse_matching"]), generator, args.repeats)
        bench_fine(FineMatcher(cfg["fine_matching"]), generator, args.repeats)
    rng = np.random.default_rng(0)
    bench_grouping(rng, args.repeats)
    bench_estimation(rng, args.repeats)
    bench_refinement(cfg, args.repeats)


if __name__ == "__main__":
    main()
