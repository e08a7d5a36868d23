"""The paper's losses on hand-made cases whose right value is known, and against direct loop implementations."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flat_ros.config import load_config
from flat_ros.geometry.transforms import apply_transform, make_transform, random_rotation
from flat_ros.training.losses import (CircleScale, FlatLoss, LossWeights, coarse_matching_loss, fine_circle_loss,
                                      overlap_loss, total_loss)

R_P, R_N = 0.05, 0.15


# ---------------------------------------------------------------------------------------------- coarse loss
def test_coarse_loss_is_the_overlap_weighted_cross_entropy():
    targets = torch.tensor([[1.0, 0.0], [0.0, 0.5]])
    gamma = torch.tensor([[0.9, 0.05, 0.05], [0.1, 0.6, 0.3], [0.0, 0.35, 0.0]])
    loss = coarse_matching_loss(gamma.log(), targets)
    expected = -(1.0 * math.log(0.9) + 0.5 * math.log(0.6)) / 1.5
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_coarse_loss_of_a_perfect_assignment_is_zero_and_ignores_dustbins():
    targets = torch.tensor([[0.8, 0.0, 0.0], [0.0, 0.3, 0.0]])
    gamma = torch.zeros(3, 4)
    gamma[0, 0] = gamma[1, 1] = 1.0       # all mass on the true pairs; zero elsewhere (log = -inf)
    assert coarse_matching_loss(gamma.log(), targets).item() == pytest.approx(0.0, abs=1e-7)
    log_a = torch.randn(3, 4, requires_grad=True)
    loss = coarse_matching_loss(log_a, targets)
    loss.backward()
    expected_grad = torch.zeros(3, 4)
    expected_grad[:2, :3] = -targets / targets.sum()
    assert torch.allclose(log_a.grad, expected_grad)          # W = 0 on the dustbin row and column
    changed = log_a.detach().clone()
    changed[-1, :] = -50.0
    changed[:, -1] = 3.0
    assert coarse_matching_loss(changed, targets).item() == pytest.approx(loss.item())


def test_coarse_loss_rejects_bad_input():
    with pytest.raises(ValueError, match="N\\+1, M\\+1"):
        coarse_matching_loss(torch.zeros(3, 3), torch.ones(3, 3))
    with pytest.raises(ValueError, match="all zero"):
        coarse_matching_loss(torch.zeros(3, 4), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="\\[0, 1\\]"):
        coarse_matching_loss(torch.zeros(3, 4), torch.full((2, 3), 2.0))


# ---------------------------------------------------------------------------------------------- circle loss
def _embed(points: np.ndarray, frequencies: np.ndarray) -> torch.Tensor:
    """Random Fourier features of positions: nearby points get similar features."""
    return torch.as_tensor(np.concatenate([np.sin(points @ frequencies), np.cos(points @ frequencies)], axis=-1),
                           dtype=torch.float64)


def _patch_pairs(seed: int, batch: int = 3, k: int = 7):
    """Patch pairs whose Q points are noisy ground-truth copies of P's, with a few far points in each patch."""
    rng = np.random.default_rng(seed)
    T = make_transform(random_rotation(rng), rng.normal(size=3))
    p = rng.uniform(0, 0.4, size=(batch, k, 3))
    q = apply_transform(T, p.reshape(-1, 3)).reshape(batch, k, 3) + rng.normal(scale=0.01, size=(batch, k, 3))
    q = q[:, rng.permutation(k)]
    mask_p = torch.ones(batch, k, dtype=torch.bool)
    mask_q = torch.ones(batch, k, dtype=torch.bool)
    mask_p[0, -2:] = False
    mask_q[1, -1] = False
    frequencies = rng.normal(scale=6.0, size=(3, 8))
    world_p = apply_transform(T, p.reshape(-1, 3)).reshape(batch, k, 3)
    feats_p = _embed(world_p, frequencies) + 0.05 * torch.as_tensor(rng.normal(size=(batch, k, 16)))
    feats_q = _embed(q, frequencies) + 0.05 * torch.as_tensor(rng.normal(size=(batch, k, 16)))
    return (feats_p, feats_q, torch.as_tensor(p), torch.as_tensor(q), mask_p, mask_q, torch.as_tensor(T))


def _loop_direction(fa, fb, pa, pb, ma, mb, T, omega, flip):
    """The paper's L_F^P written out with Python loops, in float64 (``flip``: anchors in the second cloud)."""
    per_patch = []
    for b in range(fa.shape[0]):
        losses = []
        for s in range(fa.shape[1]):
            if not ma[b, s]:
                continue
            pos, neg = [], []
            for k in range(fb.shape[1]):
                if not mb[b, k]:
                    continue
                x, y = (pb[b, k], pa[b, s]) if flip else (pa[b, s], pb[b, k])
                spatial = np.linalg.norm(T[:3, :3] @ x + T[:3, 3] - y)
                u, v = fa[b, s] / np.linalg.norm(fa[b, s]), fb[b, k] / np.linalg.norm(fb[b, k])
                d = np.linalg.norm(u - v)
                if spatial < R_P:
                    pos.append(math.exp(omega * d * (d - 0.1)))
                elif spatial > R_N:
                    neg.append(math.exp(omega * (2.0 - d) * (1.4 - d)))
            if pos:
                losses.append(math.log(1.0 + sum(pos) * sum(neg)))
        if losses:
            per_patch.append(sum(losses) / len(losses))
    return sum(per_patch) / len(per_patch)


def test_circle_loss_equals_a_direct_loop_implementation():
    feats_p, feats_q, p, q, mask_p, mask_q, T = _patch_pairs(0)
    omega = 3.0       # a small scale keeps the exponentials of the loop version finite and the terms non-trivial
    loss = fine_circle_loss(feats_p, feats_q, p, q, mask_p, mask_q, T, R_P, R_N, log_scale=omega)
    fp, fq, pn, qn, Tn = feats_p.numpy(), feats_q.numpy(), p.numpy(), q.numpy(), T.numpy()
    loss_p = _loop_direction(fp, fq, pn, qn, mask_p.numpy(), mask_q.numpy(), Tn, omega, flip=False)
    loss_q = _loop_direction(fq, fp, qn, pn, mask_q.numpy(), mask_p.numpy(), Tn, omega, flip=True)
    assert loss.item() == pytest.approx(0.5 * (loss_p + loss_q), rel=1e-9)
    assert loss.item() > 1e-3


def test_circle_loss_is_lower_for_matched_features_than_for_shuffled_ones():
    feats_p, feats_q, p, q, mask_p, mask_q, T = _patch_pairs(1)
    matched = fine_circle_loss(feats_p, feats_q, p, q, mask_p, mask_q, T, R_P, R_N, log_scale=24.0)
    shuffled_q = feats_q[:, torch.randperm(feats_q.shape[1], generator=torch.Generator().manual_seed(0))]
    shuffled = fine_circle_loss(feats_p, shuffled_q, p, q, mask_p, mask_q, T, R_P, R_N, log_scale=24.0)
    assert matched.item() < 0.5 * shuffled.item()


def test_gradient_flows_to_omega_and_features():
    feats_p, feats_q, p, q, mask_p, mask_q, T = _patch_pairs(2)
    feats_p = feats_p.float().requires_grad_(True)
    feats_q = feats_q.float().requires_grad_(True)
    scale = CircleScale(4.0)
    loss = fine_circle_loss(feats_p, feats_q, p.float(), q.float(), mask_p, mask_q, T, R_P, R_N,
                            log_scale=scale())
    loss.backward()
    assert scale.rho.grad is not None and torch.isfinite(scale.rho.grad) and scale.rho.grad.abs() > 0
    for grad in (feats_p.grad, feats_q.grad):
        assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert (feats_p.grad[0, -2:] == 0).all()      # masked-out slots get no gradient


def test_circle_loss_rejects_pairs_without_anchors_and_bad_scales():
    feats_p, feats_q, p, q, mask_p, mask_q, T = _patch_pairs(3)
    with pytest.raises(ValueError, match="no anchor"):
        fine_circle_loss(feats_p, feats_q, p, q + 10.0, mask_p, mask_q, T, R_P, R_N)
    with pytest.raises(ValueError, match="omega"):
        fine_circle_loss(feats_p, feats_q, p, q, mask_p, mask_q, T, R_P, R_N, log_scale=0.5)
    with pytest.raises(ValueError, match="radii"):
        fine_circle_loss(feats_p, feats_q, p, q, mask_p, mask_q, T, R_N, R_P)


def test_circle_scale_is_at_least_one_and_starts_at_its_initial_value():
    scale = CircleScale(24.0)
    assert scale().item() == pytest.approx(24.0, rel=1e-6)
    with torch.no_grad():
        scale.rho.fill_(-80.0)
    assert scale().item() >= 1.0
    with pytest.raises(ValueError):
        CircleScale(1.0)


# ---------------------------------------------------------------------------------------------- overlap loss
def test_overlap_loss_values():
    pred = torch.tensor([0.9, 0.2, 0.3])
    target = torch.tensor([1.0, 0.0, 0.0])
    balanced = 0.5 * -math.log(0.9) + 0.5 * (-math.log(0.8) - math.log(0.7)) / 2
    plain = (-math.log(0.9) - math.log(0.8) - math.log(0.7)) / 3
    assert overlap_loss(pred, target).item() == pytest.approx(balanced, rel=1e-6)
    assert overlap_loss(pred, target, balanced=False).item() == pytest.approx(plain, rel=1e-6)
    assert overlap_loss(pred[1:], target[1:]).item() == pytest.approx((-math.log(0.8) - math.log(0.7)) / 2,
                                                                      rel=1e-6)
    with pytest.raises(ValueError, match="\\[0, 1\\]"):
        overlap_loss(torch.tensor([1.5]), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="0 or 1"):
        overlap_loss(torch.tensor([0.5]), torch.tensor([0.5]))


# ---------------------------------------------------------------------------------------------- total
def test_total_loss_and_flat_loss_from_the_preset():
    terms = {"coarse": torch.tensor(1.0), "fine": torch.tensor(2.0), "overlap": torch.tensor(4.0)}
    assert total_loss(terms, LossWeights(overlap=0.5))["total"].item() == pytest.approx(5.0)
    cfg = load_config("indoor")
    criterion = FlatLoss.from_config(cfg)
    assert criterion.settings.positive_radius == cfg["loss"]["positive_radius"]
    feats_p, feats_q, _, _, mask_p, mask_q, T = _patch_pairs(4)
    rng = np.random.default_rng(4)
    p = torch.as_tensor(rng.uniform(0, 0.1, size=(3, 7, 3)))      # indoor radii: 3.75 cm / 10 cm
    q = torch.as_tensor(apply_transform(T.numpy(), p.reshape(-1, 3).numpy()).reshape(3, 7, 3))
    log_a = torch.randn(4, 5).log_softmax(dim=1)
    coarse_targets = torch.zeros(3, 4)
    coarse_targets[0, 1] = 0.7
    pred, target = torch.tensor([0.7, 0.1]), torch.tensor([1.0, 0.0])
    out = criterion(log_a, coarse_targets, feats_p.float(), feats_q.float(), p.float(), q.float(), mask_p, mask_q,
                    T, overlaps=[(pred, target)])
    assert set(out) == {"coarse", "fine", "overlap", "total", "omega"}
    expected = out["coarse"] + out["fine"] + cfg["loss"]["overlap_weight"] * out["overlap"]
    assert out["total"].item() == pytest.approx(expected.item())
    out["total"].backward()
    assert criterion.circle_scale.rho.grad is not None
