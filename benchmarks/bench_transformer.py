"""Full geometric transformer speed: FLAT's fully-geometric cross-attention against vanilla cross-attention.

Two indoor-like superpoint clouds (``--points`` each, default 300: floor and two walls of a 4 x 3 x 2.5 m room,
seeded) or, with ``--real``, the superpoints (coarsest pyramid stage of the preset) of the first indoor pair of
``../shared/data/real``; random coarse features of the preset's ``backbone.coarse_dim``. In the same process and
alternating run by run, under ``torch.inference_mode()`` with ``model.eval()``:

* ``full``: ``FullGeometricTransformer.forward`` (cross geometry with the GW plan, both embeddings, all blocks);
* ``vanilla``: ``FullGeometricTransformer.encode(..., geometry=None)``: the same blocks and self-attention
  embeddings, cross-attention without r_ij (the baseline);
* the parts of the difference: ``compute_cross_geometry`` (neighbourhoods, covariances, GW plan, eigen features,
  angles) and the cross embedding r_ij / r_ji.

Prints the median wall and process-CPU milliseconds of each, the overhead of the cross-geometric embedding over
vanilla (target <= 30 %), and the peak resident memory added by one full forward (Linux ``VmHWM`` after resetting
it through ``/proc/self/clear_refs``; falls back to the process peak elsewhere). The machine is shared: compare
the ratio, which both sides of the same run share, more than absolute times.

Run: ``.venv/bin/python benchmarks/bench_transformer.py [--preset indoor] [--points 300 | --real] [--repeats 10]
[--threads 2] [--angle-neighbors K] [--gw-iterations OUTER SINKHORN]``
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from flat_ros.config import load_config
from flat_ros.geometry.pyramid import stage_points
from flat_ros.model.cross_geometry import compute_cross_geometry
from flat_ros.model.transformer import FullGeometricTransformer

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def room_superpoints(rng: np.random.Generator, n: int) -> torch.Tensor:
    """n float32 superpoints on the floor and two walls of a 4 x 3 x 2.5 m room, 5 cm noise."""
    u = rng.uniform(size=(n, 2))
    face = rng.integers(0, 3, size=n)
    pts = np.where((face == 0)[:, None], np.c_[u[:, 0] * 4.0, u[:, 1] * 3.0, np.zeros(n)],
                   np.where((face == 1)[:, None], np.c_[u[:, 0] * 4.0, np.zeros(n), u[:, 1] * 2.5],
                            np.c_[np.zeros(n), u[:, 0] * 3.0, u[:, 1] * 2.5]))
    return torch.from_numpy(pts + rng.normal(scale=0.05, size=pts.shape)).float()


def real_superpoints(preprocessing: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Superpoints of the source and target of the first indoor pair of ``../shared/data/real``."""
    pair = next(p for p in json.loads((REAL / "pairs.json").read_text()) if p["category"].startswith("indoor"))
    clouds = []
    for key in ("source", "target"):
        stages = stage_points(np.load(REAL / pair[key]), float(preprocessing["voxel_size"]),
                              int(preprocessing["num_stages"]))
        clouds.append(torch.from_numpy(np.asarray(stages[-1], dtype=np.float32)))
    return clouds[0], clouds[1]


def read_status_kb(field: str) -> float | None:
    """A ``/proc/self/status`` memory field in kB, or None where it does not exist."""
    status = Path("/proc/self/status")
    if not status.exists():
        return None
    for line in status.read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1])
    return None


def added_peak_mb(function: Callable[[], object]) -> float:
    """Peak resident memory added while ``function`` runs (MB)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        before = read_status_kb("VmRSS")
        function()
        peak = read_status_kb("VmHWM")
        if before is not None and peak is not None:
            return (peak - before) / 1024.0
    except OSError:
        pass
    function()
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="indoor")
    parser.add_argument("--points", type=int, default=300, help="synthetic superpoints per cloud (N = M)")
    parser.add_argument("--real", action="store_true", help="superpoints of the first real indoor pair instead")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--angle-neighbors", type=int, default=None,
                        help="override cross_geometry.angle_neighbors (k_a) of the preset")
    parser.add_argument("--gw-iterations", type=int, nargs=2, default=None, metavar=("OUTER", "SINKHORN"),
                        help="override cross_geometry.gw_outer_iterations and gw_sinkhorn_iterations")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    geometry_overrides = {}
    if args.angle_neighbors is not None:
        geometry_overrides["angle_neighbors"] = args.angle_neighbors
    if args.gw_iterations is not None:
        geometry_overrides["gw_outer_iterations"], geometry_overrides["gw_sinkhorn_iterations"] = args.gw_iterations
    overrides = {"cross_geometry": geometry_overrides} if geometry_overrides else {}
    cfg = load_config(args.preset, overrides)
    input_dim = int(cfg["backbone"]["coarse_dim"])
    model = FullGeometricTransformer(cfg["transformer"], cfg["cross_geometry"], input_dim).eval()
    rng = np.random.default_rng(0)
    if args.real:
        points_p, points_q = real_superpoints(cfg["preprocessing"])
    else:
        points_p, points_q = room_superpoints(rng, args.points), room_superpoints(rng, args.points)
    n, m = points_p.shape[0], points_q.shape[0]
    feats_p, feats_q = torch.randn(n, input_dim), torch.randn(m, input_dim)

    def full() -> object:
        return model(points_p, points_q, feats_p, feats_q)

    def vanilla() -> object:
        return model.encode(points_p, points_q, feats_p, feats_q, None)

    def geometry() -> object:
        return compute_cross_geometry(points_p, points_q, model.alpha, cfg["cross_geometry"])

    cached = geometry()

    def embedding() -> object:
        return model.cross_embedding(cached)

    cases = {"full": full, "vanilla": vanilla, "cross geometry (GW, angles)": geometry,
             "cross embedding r_ij, r_ji": embedding}
    walls: dict[str, list[float]] = {name: [] for name in cases}
    cpus: dict[str, list[float]] = {name: [] for name in cases}
    with torch.inference_mode():
        for function in cases.values():
            function()                                   # warm-up
        for _ in range(args.repeats):
            for name, function in cases.items():
                wall, cpu = time.perf_counter(), time.process_time()
                function()
                walls[name].append(time.perf_counter() - wall)
                cpus[name].append(time.process_time() - cpu)
        peak_full = added_peak_mb(full)
        peak_vanilla = added_peak_mb(vanilla)

    geo, hidden = cfg["cross_geometry"], int(cfg["transformer"]["hidden_dim"])
    source = "real indoor pair" if args.real else "synthetic room"
    print(f"preset {args.preset}, {source}: N = {n}, M = {m} superpoints, hidden {hidden}, embedding "
          f"{cfg['transformer']['embedding_dim']}, cross-angle neighbours k_a = {geo['angle_neighbors']}, GW "
          f"{geo['gw_outer_iterations']} x {geo['gw_sinkhorn_iterations']}, blocks {cfg['transformer']['blocks']}, "
          f"{args.threads} threads, {args.repeats} repeats")
    print(f"{'stage':32s} {'wall ms':>9s} {'cpu ms':>9s}")
    for name in cases:
        print(f"{name:32s} {1e3 * statistics.median(walls[name]):9.1f} {1e3 * statistics.median(cpus[name]):9.1f}")
    wall_ratio = statistics.median(walls["full"]) / statistics.median(walls["vanilla"])
    cpu_ratio = statistics.median(cpus["full"]) / statistics.median(cpus["vanilla"])
    print(f"ratio full / vanilla: wall {wall_ratio:.2f}, cpu {cpu_ratio:.2f} "
          f"(cross-geometric overhead {100 * (wall_ratio - 1):.0f} % wall, {100 * (cpu_ratio - 1):.0f} % cpu; "
          f"target <= 30 %)")
    literal_mb = n * m * int(geo["angle_neighbors"]) * hidden * 4 / 2**20
    print(f"peak memory added by one forward: full {peak_full:.0f} MB, vanilla {peak_vanilla:.0f} MB "
          f"(a literal N x M x k x hidden float32 angle tensor alone would be {literal_mb:.0f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
