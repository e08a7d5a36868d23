"""Timing of the matching / estimation / refinement modules at 3DMatch-like sizes, each next to a baseline run in
the same process (2-core CPU). Usage: .venv/bin/python /tmp/bench_matching.py"""
import json, time, numpy as np, torch
from flat_ros.config import load_config
from flat_ros.matching.coarse import CoarseMatcher
from flat_ros.matching.fine import FineMatcher
from flat_ros.matching.patches import group_points
from flat_ros.matching.sinkhorn import log_optimal_transport
from flat_ros.registration.lgr import local_to_global
from flat_ros.registration.ransac import ransac_correspondences
from flat_ros.registration.refine import refine
from flat_ros.geometry.transforms import random_rotation, make_transform, apply_transform
import sys; torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
cfg = load_config('indoor')

def timed(f, reps=5):
    f(); samples = []
    for _ in range(reps):
        t = time.perf_counter(); f(); samples.append(time.perf_counter() - t)
    return float(np.median(samples)) * 1000

def row(name, ours, base, base_name):
    print(f"{name:<44} {ours:9.1f} ms   {base_name:<22} {base:9.1f} ms   ratio {ours / base:5.2f}")

g = torch.Generator().manual_seed(0)
cm, fm = CoarseMatcher(cfg['coarse_matching']), FineMatcher(cfg['fine_matching'])
with torch.inference_mode():
    N = 400
    fp, fq = torch.randn(N, 128, generator=g), torch.randn(N, 128, generator=g)
    ep, eq = torch.rand(N, 4, generator=g), torch.rand(N, 4, generator=g)
    s = (-cm.cost(fp, fq, ep, eq) / cm.temperature)[None]
    row(f"coarse Sinkhorn {N}x{N}, 100 it (auto)", timed(lambda: log_optimal_transport(s, cm.sinkhorn.dustbin, 100)),
        timed(lambda: log_optimal_transport(s, cm.sinkhorn.dustbin, 100, method='log')), "log-domain")
    la = cm(fp, fq, ep, eq)
    print(f"coarse select (MNN, tau_c): {timed(lambda: cm.select(la)):.1f} ms")
    B, K = 256, 64
    pf, qf = torch.randn(B, K, 32, generator=g), torch.randn(B, K, 32, generator=g)
    mask = torch.rand(B, K, generator=g) > 0.2
    s = torch.einsum('bkc,blc->bkl', pf, qf) / 32 ** 0.5
    row(f"fine Sinkhorn {B}x{K}x{K}, 100 it (auto)",
        timed(lambda: log_optimal_transport(s, fm.sinkhorn.dustbin, 100, mask, mask)),
        timed(lambda: log_optimal_transport(s, fm.sinkhorn.dustbin, 100, mask, mask, method='log')), "log-domain")
    fl = fm(pf, qf, mask, mask); pts = torch.randn(B, K, 3, generator=g)
    n_fine = len(fm.extract(fl, pts, pts, mask, mask)[3])
    print(f"fine extract -> {n_fine} correspondences: {timed(lambda: fm.extract(fl, pts, pts, mask, mask)):.1f} ms")
rng = np.random.default_rng(0)
f, n = rng.uniform(0, 5, (8000, 3)), rng.uniform(0, 5, (400, 3))
ft, nt = torch.tensor(f), torch.tensor(n)
row("group_points 8000 -> 400 (KD-tree)", timed(lambda: group_points(f, n, 64)),
    timed(lambda: torch.cdist(ft, nt).argmin(dim=1)), "dense cdist+argmin only")
f, n = rng.uniform(0, 80, (120000, 3)), rng.uniform(0, 80, (3000, 3))
print(f"group_points 120000 -> 3000 (LiDAR size): {timed(lambda: group_points(f, n, 128), reps=3):.0f} ms "
      f"(a dense distance matrix would be {120000 * 3000 * 4 / 2**30:.2f} GiB)")
T = make_transform(random_rotation(rng), rng.normal(size=3))
n_corr, per = 16000, 64
src = rng.uniform(-2, 2, (n_corr, 3)); tgt = apply_transform(T, src) + rng.normal(scale=0.01, size=(n_corr, 3))
tgt[(np.arange(n_corr) // per) % 2 == 1] = rng.uniform(-3, 3, (n_corr // 2, 3))
pair, sc = np.arange(n_corr) // per, rng.uniform(0.1, 1, n_corr)
row(f"LGR {n_corr} corr, {n_corr // per} pairs, 50% out", timed(lambda: local_to_global(src, tgt, sc, pair, 0.1, 5, 3)),
    timed(lambda: ransac_correspondences(src, tgt, 0.05, 50000, 0.999)), "open3d corr. RANSAC")
root = '/work/shared/data/real/'
p = next(p for p in json.load(open(root + 'pairs.json')) if p['id'] == '3dm_rk_vox_6_5')
S, Tg, Tgt = np.load(root + p['source']), np.load(root + p['target']), np.array(p['T_target_source'])
rc = cfg['refinement']
row(f"refine kiss_icp, real pair ({len(S)}/{len(Tg)} pts)", timed(lambda: refine(S, Tg, Tgt, 'kiss_icp', rc)),
    timed(lambda: refine(S, Tg, Tgt, 'open3d', rc)), "refine open3d p2plane")
