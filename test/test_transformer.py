"""The full geometric transformer and its parts: the 1-D embedding lookup, the cross embedding r_ij, invariance of
the output features, gradients of every parameter, and the local geometric self-attention's padding."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from flat_ros.config import load_config
from flat_ros.geometry.transforms import random_rotation
from flat_ros.model.cross_geometry import compute_cross_geometry
from flat_ros.model.embedding import SinusoidLookup, sinusoidal_embedding
from flat_ros.model.local_attention import LocalGeometricSelfAttention
from flat_ros.model.self_attention import triplet_angles
from flat_ros.model.transformer import FullGeometricTransformer

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load_config("indoor")


def small_model(cfg: dict, input_dim: int = 16) -> FullGeometricTransformer:
    """The preset's transformer at a test-friendly width, in float64 (exact invariance checks)."""
    tcfg = dict(cfg["transformer"], hidden_dim=32, embedding_dim=16)
    torch.manual_seed(0)
    return FullGeometricTransformer(tcfg, cfg["cross_geometry"], input_dim).double()


def cloud(rng: np.random.Generator, n: int) -> torch.Tensor:
    """A superpoint-like float64 cloud: n points in a 3 x 2.5 x 1 m box."""
    return torch.from_numpy(rng.uniform(size=(n, 3)) * np.array([3.0, 2.5, 1.0]))


def moved(points: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    rot = torch.from_numpy(random_rotation(rng))
    return points @ rot.T + torch.from_numpy(rng.uniform(-5, 5, size=3))


def test_sinusoidal_embedding_is_vaswanis():
    x = torch.tensor([0.0, 1.5, -2.0], dtype=torch.float64)
    emb = sinusoidal_embedding(x, 8)
    freqs = 10000.0 ** (-torch.arange(0, 8, 2, dtype=torch.float64) / 8)
    torch.testing.assert_close(emb[:, 0::2], torch.sin(x[:, None] * freqs))
    torch.testing.assert_close(emb[:, 1::2], torch.cos(x[:, None] * freqs))
    with pytest.raises(ValueError, match="even"):
        sinusoidal_embedding(x, 7)


def test_triplet_angles_are_the_angles_at_p_i_between_its_neighbours_and_every_point():
    rng = np.random.default_rng(7)
    points = cloud(rng, 40).float()
    angles = triplet_angles(points, 3, torch.cdist(points, points)).double().numpy()
    pts = points.double().numpy()
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    near = np.argsort(dist, axis=1)[:, :3]
    for slot in range(3):
        for i in range(0, 40, 7):
            to_x = pts[near[i, slot]] - pts[i]
            to_j = pts - pts[i]
            cos = to_j @ to_x / np.maximum(np.linalg.norm(to_j, axis=1) * np.linalg.norm(to_x), 1e-300)
            expected = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            expected[i] = 0.0                                   # p_j - p_i vanishes
            np.testing.assert_allclose(angles[slot, i], expected, atol=1e-3)
    # fewer other points than k: the nearest is repeated; a single other point gives angle 0 to it
    few = triplet_angles(points[:2], 3, torch.cdist(points[:2], points[:2]))
    assert few.shape == (3, 2, 2) and torch.equal(few, torch.zeros_like(few))


def test_lookup_matches_direct_linear_of_sinusoid():
    torch.manual_seed(1)
    lookup = SinusoidLookup(64, 16, table_size=512).double()
    u = torch.rand(5, 40, 30, dtype=torch.float64) * 50.0
    direct = lookup.direct(u)
    scale = direct.abs().max()
    assert (lookup(u) - direct).abs().max() < 2e-3 * scale
    assert (lookup.max_over(u) - direct.amax(dim=0)).abs().max() < 2e-3 * scale
    assert lookup.max_over(u).shape == (40, 30, 16)


def test_lookup_without_autograd_stays_within_its_bound_of_the_differentiable_path():
    # inference reads the interpolant at the nearest node of an 8x finer table; training needs the interpolation
    torch.manual_seed(3)
    lookup = SinusoidLookup(64, 16, table_size=512)
    u = torch.rand(6, 70, 500) * 20.0            # 35 000 entries: more than one chunk of the running maximum
    with torch.no_grad():
        fast = lookup.max_over(u)
        rows = lookup.direct(torch.linspace(float(u.min()), float(u.max()), 512))
    sigma = torch.tensor(1.0, requires_grad=True)
    slow = lookup.max_over(u / sigma)
    assert slow.requires_grad and not fast.requires_grad
    bound = (rows[1:] - rows[:-1]).abs().max() / 16
    error = (fast - slow.detach()).abs().max()
    assert 0 < error <= bound + 1e-6
    assert error < 1e-3 * slow.detach().abs().max()


def test_lookup_backward_equals_autograd_through_every_slot():
    # the hand-written backward of the running maximum against autograd over the stacked interpolated slots,
    # including a repeated slot (masked neighbours repeat the nearest one: exact ties)
    torch.manual_seed(4)
    lookup = SinusoidLookup(32, 8, table_size=64).double()
    base = torch.rand(3, 300, dtype=torch.float64) * 5.0
    base = torch.cat([base, base[:1]], dim=0)
    upstream = torch.randn(300, 8, dtype=torch.float64)

    def stacked(u: torch.Tensor) -> torch.Tensor:
        packed, lo, step = lookup._table(u)
        pos = (u - lo) / step
        node = pos.detach().floor().clamp(0, lookup.table_size - 2).long()
        weight = pos - node.to(pos.dtype)
        width = packed.shape[1] // 2
        return torch.stack([packed[node[k], :width] + weight[k, :, None] * packed[node[k], width:]
                            for k in range(u.shape[0])]).amax(dim=0)

    results = []
    for evaluate in (stacked, lookup.max_over):
        lookup.zero_grad()
        sigma = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
        value = evaluate(base / sigma)
        (value * upstream).sum().backward()
        results.append((value.detach(), sigma.grad, lookup.linear.weight.grad.clone(), lookup.linear.bias.grad.clone()))
    for reference, ours in zip(*results):
        torch.testing.assert_close(ours, reference, rtol=1e-10, atol=1e-12)


def test_lookup_passes_gradient_to_sigma_and_weights():
    torch.manual_seed(2)
    lookup = SinusoidLookup(32, 8, table_size=512).double()
    x = torch.rand(4, 50, dtype=torch.float64) * 3.0
    weights = torch.randn(4, 50, 8, dtype=torch.float64)
    grads = []
    for evaluate in (lookup, lookup.direct):
        sigma = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
        lookup.zero_grad()
        (evaluate(x / sigma) * weights).sum().backward()
        grads.append((sigma.grad.clone(), lookup.linear.weight.grad.clone()))
    (sigma_lookup, w_lookup), (sigma_direct, w_direct) = grads
    assert sigma_lookup.abs() > 0
    # the slope of a piecewise-linear interpolant is first-order accurate: a few percent at 512 nodes
    assert abs(sigma_lookup - sigma_direct) < 0.05 * abs(sigma_direct)
    assert (w_lookup - w_direct).abs().max() < 0.01 * w_direct.abs().max()
    sigma = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    lookup.max_over(x / sigma).sum().backward()
    assert torch.isfinite(sigma.grad) and sigma.grad.abs() > 0


def test_cross_embedding_is_invariant_to_independent_rigid_motions(cfg):
    rng = np.random.default_rng(3)
    model = small_model(cfg)
    points_p, points_q = cloud(rng, 45), cloud(rng, 38)
    outs = []
    with torch.no_grad():
        for p, q in ((points_p, points_q), (moved(points_p, rng), moved(points_q, rng))):
            outs.append(model.cross_embedding(compute_cross_geometry(p, q, model.alpha, cfg["cross_geometry"])))
    (r_pq, r_qp), (r_pq_moved, r_qp_moved) = outs
    torch.testing.assert_close(r_pq_moved, r_pq, atol=1e-4, rtol=0)
    torch.testing.assert_close(r_qp_moved, r_qp, atol=1e-4, rtol=0)
    assert r_pq.shape == (45, 38, 16) and r_qp.shape == (38, 45, 16)
    assert not torch.allclose(r_qp, r_pq.transpose(0, 1), atol=1e-3), "r_ji has its own angle term"


def test_transformer_features_are_invariant_to_independent_rigid_motions(cfg):
    rng = np.random.default_rng(4)
    model = small_model(cfg).eval()
    points_p, points_q = cloud(rng, 50), cloud(rng, 40)
    feats_p, feats_q = torch.randn(50, 16, dtype=torch.float64), torch.randn(40, 16, dtype=torch.float64)
    with torch.inference_mode():
        out_p, out_q, geometry = model(points_p, points_q, feats_p, feats_q)
        moved_p, moved_q, _ = model(moved(points_p, rng), moved(points_q, rng), feats_p, feats_q)
        vanilla_p, _ = model.encode(points_p, points_q, feats_p, feats_q, None)
    torch.testing.assert_close(moved_p, out_p, atol=1e-4, rtol=0)
    torch.testing.assert_close(moved_q, out_q, atol=1e-4, rtol=0)
    assert out_p.shape == (50, 32) and out_q.shape == (40, 32)
    assert geometry.eigen_features_p.shape == (50, 4)
    assert (vanilla_p - out_p).abs().max() > 1e-3, "the cross-geometric embedding must change the features"


def test_every_learnable_parameter_receives_gradient(cfg):
    rng = np.random.default_rng(5)
    model = small_model(cfg)
    points_p, points_q = cloud(rng, 40), cloud(rng, 30)
    feats_p, feats_q = torch.randn(40, 16, dtype=torch.float64), torch.randn(30, 16, dtype=torch.float64)
    out_p, out_q, _ = model(points_p, points_q, feats_p, feats_q)
    target_p, target_q = torch.randn_like(out_p), torch.randn_like(out_q)
    ((out_p - target_p).square().sum() + (out_q - target_q).square().sum()).backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not (p.grad != 0).any()]
    assert not missing, f"parameters without gradient: {missing}"
    for name in ("log_alpha", "cross_embedding.log_sigma_rho", "cross_embedding.log_sigma_theta"):
        assert torch.isfinite(dict(model.named_parameters())[name].grad).all()


def test_transformer_rejects_bad_inputs(cfg):
    model = small_model(cfg)
    points = torch.rand(10, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="feats_p"):
        model(points, points, torch.rand(10, 15, dtype=torch.float64), torch.rand(10, 16, dtype=torch.float64))
    with pytest.raises(ValueError, match="points_q"):
        model(points, torch.rand(10, 2), torch.rand(10, 16), torch.rand(10, 16))
    bad = cfg["transformer"] | {"blocks": ["self", "crosss"]}
    with pytest.raises(ValueError, match="blocks"):
        FullGeometricTransformer(bad, cfg["cross_geometry"], 16)


def test_local_attention_ignores_padded_members(cfg):
    torch.manual_seed(6)
    attention = LocalGeometricSelfAttention(32, 4, float(cfg["patches"]["local_attention_tau"])).double()
    points = torch.rand(3, 12, 3, dtype=torch.float64) * 0.3
    feats = torch.randn(3, 12, 32, dtype=torch.float64)
    mask = torch.ones(3, 12, dtype=torch.bool)
    mask[0, 7:] = False          # a partial patch
    mask[2] = False              # an empty patch
    out = attention(points, feats, mask)
    garbage_points, garbage_feats = points.clone(), feats.clone()
    garbage_points[~mask] = 1e3 * torch.randn(int((~mask).sum()), 3, dtype=torch.float64)
    garbage_feats[~mask] = 1e3 * torch.randn(int((~mask).sum()), 32, dtype=torch.float64)
    out_garbage = attention(garbage_points, garbage_feats, mask)
    assert torch.isfinite(out).all() and torch.isfinite(out_garbage).all()
    torch.testing.assert_close(out_garbage[mask], out[mask])
    # the partial patch alone, unpadded, gives the same features as inside the padded batch
    alone = attention(points[:1, :7], feats[:1, :7], torch.ones(1, 7, dtype=torch.bool))
    torch.testing.assert_close(alone[0], out[0, :7])
    torch.testing.assert_close(out_garbage[~mask], garbage_feats[~mask])   # padded rows pass through
    assert (out[1] - feats[1]).abs().max() > 1e-3


def test_local_attention_weights_nearer_members_more(cfg):
    attention = LocalGeometricSelfAttention(8, 2, 0.05).double()
    points = torch.tensor([[[0.0, 0, 0], [0.05, 0, 0], [0.5, 0, 0]]], dtype=torch.float64)
    weights = attention.distance_weights(points, torch.ones(1, 3, dtype=torch.bool))[0]
    assert weights[0, 1] > weights[0, 2] and weights[2, 1] > weights[2, 0]
    torch.testing.assert_close(weights, weights.T)


def test_model_copy_with_float32_runs_on_indoor_sized_input(cfg):
    rng = np.random.default_rng(7)
    model = copy.deepcopy(small_model(cfg)).float().eval()
    points_p, points_q = cloud(rng, 150).float(), cloud(rng, 120).float()
    with torch.inference_mode():
        out_p, out_q, geometry = model(points_p, points_q, torch.randn(150, 16), torch.randn(120, 16))
    assert out_p.dtype == torch.float32 and torch.isfinite(out_p).all() and torch.isfinite(out_q).all()
    assert torch.isfinite(geometry.plan).all()
