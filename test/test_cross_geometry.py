"""Cross-geometric quantities of FLAT (flat_ros.model.cross_geometry): invariance, GW against POT, permutation
recovery, normal sign rule and degenerate neighbourhoods."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flat_ros.config import load_config
from flat_ros.geometry.transforms import random_rotation
from flat_ros.model.cross_geometry import compute_cross_geometry, entropic_gromov_wasserstein, plan_similarity

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load_config("indoor")["cross_geometry"]


def room_like(rng: np.random.Generator, n: int) -> torch.Tensor:
    """Superpoint-like cloud (float64): points on the floor and two walls of a 3 x 2.5 x 2 m room, 0.2 m jitter."""
    u = rng.uniform(size=(n, 2))
    face = rng.integers(0, 3, size=n)
    pts = np.zeros((n, 3))
    pts[face == 0] = np.c_[u[face == 0, 0] * 3.0, u[face == 0, 1] * 2.5, np.zeros((face == 0).sum())]
    pts[face == 1] = np.c_[u[face == 1, 0] * 3.0, np.zeros((face == 1).sum()), u[face == 1, 1] * 2.0]
    pts[face == 2] = np.c_[np.zeros((face == 2).sum()), u[face == 2, 0] * 2.5, u[face == 2, 1] * 2.0]
    return torch.from_numpy(pts + rng.normal(scale=0.05, size=pts.shape))


def moved(points: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """``points`` under a random rigid motion (any rotation, translation up to 5 m)."""
    rot = torch.from_numpy(random_rotation(rng))
    return points @ rot.T + torch.from_numpy(rng.uniform(-5, 5, size=3))


def test_every_cross_quantity_is_invariant_to_independent_rigid_motions(cfg):
    rng = np.random.default_rng(0)
    points_p, points_q = room_like(rng, 70), room_like(rng, 55)
    alpha = torch.tensor(1.0, dtype=torch.float64)
    ref = compute_cross_geometry(points_p, points_q, alpha, cfg)
    out = compute_cross_geometry(moved(points_p, rng), moved(points_q, rng), alpha, cfg)
    for name in ("cost_p", "cost_q", "eigenvalues_p", "eigenvalues_q", "eigen_features_p", "eigen_features_q",
                 "angles_pq", "angles_qp", "similarity"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), atol=1e-4, rtol=0, msg=name)
    torch.testing.assert_close(out.plan * out.plan.numel(), ref.plan * ref.plan.numel(), atol=1e-4, rtol=0)
    # the costs are |p_s - p_k|^2 + alpha |v_s - v_k|^2 up to the common normalisation
    formula = torch.cdist(points_p, points_p).square() + torch.cdist(ref.normals_p, ref.normals_p).square()
    torch.testing.assert_close(ref.cost_p, formula / formula.max() * ref.cost_p.max())
    assert torch.equal(out.neighbors_p, ref.neighbors_p) and torch.equal(out.neighbors_mask_q, ref.neighbors_mask_q)
    # the quantities are not trivially constant: the plan and angles do vary over the pair
    assert ref.similarity.std() > 1e-3 and ref.angles_pq.std() > 0.1


@pytest.mark.parametrize("seed,epsilon", [(1, 0.05), (3, 0.01)])
def test_gromov_wasserstein_agrees_with_pot(seed, epsilon):
    ot = pytest.importorskip("ot")
    rng = np.random.default_rng(seed)
    pts_p = torch.from_numpy(rng.uniform(size=(14, 3)))
    pts_q = torch.from_numpy(rng.uniform(size=(11, 3)) * 1.2)
    cost_p, cost_q = torch.cdist(pts_p, pts_p).square(), torch.cdist(pts_q, pts_q).square()
    scale = max(cost_p.max(), cost_q.max())
    ours = entropic_gromov_wasserstein(pts_p / scale.sqrt(), pts_q / scale.sqrt(), epsilon, outer_iterations=200,
                                       sinkhorn_iterations=100)
    theirs = ot.gromov.entropic_gromov_wasserstein((cost_p / scale).numpy(), (cost_q / scale).numpy(),
                                                   loss_fun="square_loss", epsilon=epsilon, max_iter=200, tol=1e-11)
    np.testing.assert_allclose(ours.numpy() * ours.numel(), theirs * theirs.size, atol=1e-5)
    np.testing.assert_allclose(ours.sum(1).numpy(), np.full(14, 1 / 14), atol=1e-9)
    np.testing.assert_allclose(ours.sum(0).numpy(), np.full(11, 1 / 11), atol=1e-9)


def test_gromov_wasserstein_recovers_a_hidden_permutation(cfg):
    rng = np.random.default_rng(4)
    points_p = room_like(rng, 120)
    perm = torch.from_numpy(rng.permutation(120))
    points_q = moved(points_p[perm], rng) + torch.from_numpy(rng.normal(scale=0.01, size=(120, 3)))
    geometry = compute_cross_geometry(points_p, points_q, torch.tensor(1.0, dtype=torch.float64), cfg)
    # q_j = p_perm[j]  =>  p_i's partner is j with perm[j] = i
    partner = torch.empty_like(perm)
    partner[perm] = torch.arange(120)
    recovered = (geometry.plan.argmax(dim=1) == partner).double().mean().item()
    assert recovered >= 0.9, f"GW recovered only {recovered:.0%} of the permutation"
    assert 0.0 <= geometry.similarity.min() and geometry.similarity.max() <= 1.0


def test_similarity_is_plan_times_max_size_and_bounded():
    plan = torch.full((4, 6), 1 / 24.0)
    plan[0] = torch.tensor([1 / 6, 0, 0, 0, 0, 0]) * 0.5
    torch.testing.assert_close(plan_similarity(plan), (plan * 6).clamp(0, 1))
    assert plan_similarity(plan).max() <= 1.0


def test_normals_point_away_from_the_centroid_on_a_sphere(cfg):
    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(400, 3))
    points = torch.from_numpy(1.5 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    geometry = compute_cross_geometry(points, points.flip(0).clone(), torch.tensor(1.0, dtype=torch.float64), cfg)
    radial = points / points.norm(dim=1, keepdim=True)
    cos = (geometry.normals_p * radial).sum(dim=1)
    defined = geometry.normals_p.norm(dim=1) > 0.5
    assert defined.double().mean() > 0.9, "most sphere points have >= 3 neighbours and a unique normal"
    assert (cos[defined] > 0.9).all(), "the smallest eigenvector must point outwards on a sphere"


@pytest.mark.parametrize("case", ["line", "plane_through_centroid", "coincident", "isolated", "two_points"])
def test_degenerate_neighbourhoods_give_finite_defined_values(cfg, case):
    rng = np.random.default_rng(6)
    if case == "line":
        points = torch.from_numpy(np.c_[np.linspace(0, 3, 30), np.zeros(30), np.zeros(30)])
    elif case == "plane_through_centroid":
        points = torch.from_numpy(np.c_[rng.uniform(size=(40, 2)) * 2.0, np.zeros(40)])
    elif case == "coincident":
        points = torch.from_numpy(np.repeat(rng.uniform(size=(3, 3)), 10, axis=0))
    elif case == "isolated":
        points = torch.from_numpy(rng.uniform(size=(12, 3)) * 100.0)   # balls of 0.6 m are empty
    else:
        points = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]], dtype=torch.float64)
    other = room_like(rng, 30)
    geometry = compute_cross_geometry(points, other, torch.tensor(1.0, dtype=torch.float64), cfg)
    for name, value in vars(geometry).items():
        if value.is_floating_point():
            assert torch.isfinite(value).all(), f"{case}: {name} is not finite"
    if case in ("line", "plane_through_centroid", "isolated", "two_points"):
        # no unique normal (collinear / empty ball / one neighbour) or no sign reference: v is defined as 0
        assert geometry.normals_p.abs().max() < 1e-6, case


def test_cross_angles_match_their_definition(cfg):
    rng = np.random.default_rng(7)
    points_p, points_q = room_like(rng, 40), room_like(rng, 35)
    g = compute_cross_geometry(points_p, points_q, torch.tensor(1.0, dtype=torch.float64), cfg)
    angle_k = int(cfg["angle_neighbors"])
    assert g.angles_pq.shape == (angle_k, 40, 35) and g.angles_qp.shape == (angle_k, 35, 40)
    for _ in range(50):
        # slot x of the angles is the x-th NEAREST ball neighbour (the k_a nearest of the k)
        i, j, slot = rng.integers(40), rng.integers(35), rng.integers(angle_k)
        x = g.neighbors_p[i, slot] if g.neighbors_mask_p[i, slot] else g.neighbors_p[i, 0]
        a = g.eigen_features_p[i] - g.eigen_features_q[j]
        b = g.eigen_features_p[x] - g.eigen_features_q[j]
        expected = math.acos(max(-1.0, min(1.0, float((a @ b) / (a.norm() * b.norm())))))
        assert abs(g.angles_pq[slot, i, j].item() - expected) < 1e-6
    # the Q -> P direction runs over the neighbours of q_j: its own quantity, not a transpose
    assert not torch.allclose(g.angles_qp, g.angles_pq.transpose(1, 2))


def test_eigen_features_follow_the_paper(cfg):
    rng = np.random.default_rng(8)
    points_p, points_q = room_like(rng, 40), room_like(rng, 30) * 1.5
    g = compute_cross_geometry(points_p, points_q, torch.tensor(1.0, dtype=torch.float64), cfg)
    centre = torch.cat([g.eigenvalues_p, g.eigenvalues_q]).mean(0)           # over BOTH clouds
    extent = (points_p - points_p.mean(0)).norm(dim=1).max()
    torch.testing.assert_close(g.eigen_features_p[:, 1:], g.eigenvalues_p)
    torch.testing.assert_close(g.eigen_features_p[:, 0], (g.eigenvalues_p - centre).norm(dim=1) / extent)
    assert (g.eigenvalues_p[:, :-1] <= g.eigenvalues_p[:, 1:] + 1e-15).all()


def test_angle_neighbors_choose_how_many_neighbours_enter_the_angles(cfg):
    rng = np.random.default_rng(9)
    points_p, points_q = room_like(rng, 30), room_like(rng, 25)
    alpha = torch.tensor(1.0, dtype=torch.float64)
    full = compute_cross_geometry(points_p, points_q, alpha, {**cfg, "angle_neighbors": cfg["num_neighbors"]})
    few = compute_cross_geometry(points_p, points_q, alpha, {**cfg, "angle_neighbors": 2})
    assert full.angles_pq.shape[0] == cfg["num_neighbors"] and few.angles_pq.shape[0] == 2
    torch.testing.assert_close(few.angles_pq, full.angles_pq[:2])       # the nearest two slots, unchanged
    torch.testing.assert_close(few.plan, full.plan)                       # nothing else depends on it
    for bad in (0, int(cfg["num_neighbors"]) + 1):
        with pytest.raises(ValueError, match="angle_neighbors"):
            compute_cross_geometry(points_p, points_q, alpha, {**cfg, "angle_neighbors": bad})


@pytest.mark.parametrize("bad,match", [(torch.zeros(5, 2), r"\(N, 3\)"), (torch.zeros(1, 3), "at least 2"),
                                       (torch.tensor([[0.0, 0, 0], [math.nan, 0, 0]]), "NaN")])
def test_bad_points_raise_clear_errors(cfg, bad, match):
    with pytest.raises(ValueError, match=match):
        compute_cross_geometry(bad, torch.rand(5, 3), torch.tensor(1.0), cfg)
