"""Ground-truth overlap targets against brute force on small random data."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from flat_ros.geometry.transforms import apply_transform, invert_transform, make_transform, random_rotation
from flat_ros.training.targets import (coarse_overlap_targets, gt_patch_pairs, overlap_targets,
                                       point_overlap_targets)

RADIUS = 0.06


def _random_patches(rng: np.random.Generator, num_points: int, num_patches: int, k: int):
    """A padded (Ns, K) patch table of random members (with some empty slots and one empty patch)."""
    index = np.full((num_patches, k), num_points, dtype=np.int64)
    mask = np.zeros((num_patches, k), dtype=bool)
    for i in range(num_patches - 1):
        size = rng.integers(1, k + 1)
        index[i, :size] = rng.choice(num_points, size=size, replace=False)
        mask[i, :size] = True
    return torch.as_tensor(index), torch.as_tensor(mask)


def _pair(seed: int):
    """Q = a noisy, partly cropped copy of P moved by a random rigid T, so that patches overlap partly."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 0.6, size=(150, 3))
    T = make_transform(random_rotation(rng), rng.normal(size=3))
    q = apply_transform(T, p[30:]) + rng.normal(scale=0.02, size=(120, 3))
    q = np.concatenate([q, rng.uniform(-1, 1, size=(20, 3))])
    return rng, torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(q, dtype=torch.float32), T


def _brute_force_ratio(p, q, idx_p, mask_p, idx_q, mask_q, T, radius):
    moved = apply_transform(T, p.numpy().astype(np.float64))
    q = q.numpy().astype(np.float64)
    out = np.zeros((idx_p.shape[0], idx_q.shape[0]))
    for i in range(idx_p.shape[0]):
        members = idx_p[i][mask_p[i]].numpy()
        if len(members) == 0:
            continue
        for j in range(idx_q.shape[0]):
            partners = idx_q[j][mask_q[j]].numpy()
            if len(partners) == 0:
                continue
            dist = np.linalg.norm(moved[members][:, None] - q[partners][None], axis=-1)
            out[i, j] = np.mean(dist.min(axis=1) < radius)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_coarse_overlap_matches_brute_force(seed):
    rng, p, q, T = _pair(seed)
    idx_p, mask_p = _random_patches(rng, len(p), 12, 20)
    idx_q, mask_q = _random_patches(rng, len(q), 10, 20)
    r = coarse_overlap_targets(p, q, idx_p, mask_p, idx_q, mask_q, torch.as_tensor(T), RADIUS)
    expected = _brute_force_ratio(p, q, idx_p, mask_p, idx_q, mask_q, T, RADIUS)
    assert r.shape == (12, 10) and r.dtype == torch.float32
    assert (expected > 0).sum() > 5, "the test pair must have overlapping patches"
    np.testing.assert_allclose(r.numpy(), expected, atol=1e-6)
    assert (r[-1] == 0).all()   # the empty patch


def test_overlap_is_symmetric_in_support_and_superpoint_targets_follow():
    rng, p, q, T = _pair(3)
    idx_p, mask_p = _random_patches(rng, len(p), 12, 20)
    idx_q, mask_q = _random_patches(rng, len(q), 10, 20)
    targets = overlap_targets(p, q, idx_p, mask_p, idx_q, mask_q, T, RADIUS)
    reverse = coarse_overlap_targets(q, p, idx_q, mask_q, idx_p, mask_p, invert_transform(T), RADIUS)
    assert torch.equal(targets.coarse > 0, (reverse > 0).T)
    assert torch.equal(targets.superpoint_p, (targets.coarse > 0).any(dim=1))
    assert torch.equal(targets.superpoint_q, (reverse > 0).any(dim=1))


def test_point_overlap_matches_brute_force():
    _, p, q, T = _pair(4)
    overlap_p, overlap_q = point_overlap_targets(p, q, T, RADIUS)
    dist = np.linalg.norm(apply_transform(T, p.numpy().astype(np.float64))[:, None] - q.numpy()[None], axis=-1)
    assert np.array_equal(overlap_p.numpy(), dist.min(axis=1) < RADIUS)
    assert np.array_equal(overlap_q.numpy(), dist.min(axis=0) < RADIUS)
    assert 0 < overlap_p.sum() < len(p) and 0 < overlap_q.sum() < len(q)


def test_gt_patch_pairs_are_positive_capped_and_reproducible():
    rng, p, q, T = _pair(5)
    idx_p, mask_p = _random_patches(rng, len(p), 12, 20)
    idx_q, mask_q = _random_patches(rng, len(q), 10, 20)
    r = coarse_overlap_targets(p, q, idx_p, mask_p, idx_q, mask_q, T, RADIUS)
    every = gt_patch_pairs(r, max_pairs=10_000)
    assert len(every) == int((r > 0).sum())
    few = gt_patch_pairs(r, max_pairs=4, generator=torch.Generator().manual_seed(0))
    again = gt_patch_pairs(r, max_pairs=4, generator=torch.Generator().manual_seed(0))
    assert few.shape == (4, 2) and torch.equal(few, again)
    assert (r[few[:, 0], few[:, 1]] > 0).all()
    with pytest.raises(ValueError, match="no patch pair overlaps"):
        gt_patch_pairs(torch.zeros(3, 4), max_pairs=4)


def test_bad_inputs_give_clear_errors():
    rng, p, q, T = _pair(6)
    idx_p, mask_p = _random_patches(rng, len(p), 4, 8)
    idx_q, mask_q = _random_patches(rng, len(q), 4, 8)
    bad_index = idx_p.clone()
    bad_index[0, 0] = len(p) + 5
    with pytest.raises(ValueError, match="masked-in entries"):
        coarse_overlap_targets(p, q, bad_index, mask_p, idx_q, mask_q, T, RADIUS)
    with pytest.raises(ValueError, match="rigid"):
        coarse_overlap_targets(p, q, idx_p, mask_p, idx_q, mask_q, 2 * np.eye(4), RADIUS)
    with pytest.raises(ValueError, match="positive_radius"):
        point_overlap_targets(p, q, T, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        point_overlap_targets(torch.full((3, 3), float("nan")), q, T, RADIUS)
    with pytest.raises(ValueError, match="boolean"):
        coarse_overlap_targets(p, q, idx_p, mask_p.int(), idx_q, mask_q, T, RADIUS)
