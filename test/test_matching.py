"""Correspondence prediction: dustbin Sinkhorn, coarse matching and MNN selection, point-to-node grouping, fine
matching and its row/column union."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flat_ros.config import config_value, load_config
from flat_ros.matching.coarse import CoarseMatcher
from flat_ros.matching.fine import FineMatcher
from flat_ros.matching.patches import group_points, trim_patch_padding
from flat_ros.matching import sinkhorn
from flat_ros.matching.sinkhorn import LOG_ZERO, DustbinSinkhorn, log_optimal_transport
from flat_ros.model.local_attention import LocalGeometricSelfAttention

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load_config("indoor")


def _coarse_cfg(cfg: dict, **changes: float) -> dict:
    section = dict(cfg["coarse_matching"])
    section.update(changes)
    return section


# --- Sinkhorn ---------------------------------------------------------------------------------------------------

def test_sinkhorn_marginals_with_masks():
    torch.manual_seed(0)
    scores = torch.randn(3, 6, 9) * 3
    rows = torch.tensor([[True] * 6, [True] * 4 + [False] * 2, [True] * 6])
    cols = torch.tensor([[True] * 9, [True] * 5 + [False] * 4, [True] * 2 + [False] * 7])
    assignment = log_optimal_transport(scores, torch.tensor(0.3), 200, rows, cols).exp()
    for b in range(3):
        n, m = int(rows[b].sum()), int(cols[b].sum())
        row_sums = assignment[b].sum(dim=1)
        col_sums = assignment[b].sum(dim=0)
        assert torch.allclose(row_sums[:-1][rows[b]], torch.ones(n), atol=1e-4)
        assert torch.allclose(col_sums[:-1][cols[b]], torch.ones(m), atol=1e-5)
        assert row_sums[-1] == pytest.approx(m, abs=1e-3)   # dustbin row carries m
        assert col_sums[-1] == pytest.approx(n, abs=1e-3)   # dustbin column carries n


def test_sinkhorn_padded_entries_carry_nothing_and_do_not_leak():
    torch.manual_seed(1)
    small = torch.randn(1, 4, 5)
    padded = torch.full((1, 7, 8), 50.0)  # huge scores in the padding must not attract any mass
    padded[:, :4, :5] = small
    rows = torch.tensor([[True] * 4 + [False] * 3])
    cols = torch.tensor([[True] * 5 + [False] * 3])
    dustbin = torch.tensor(0.7)
    reference = log_optimal_transport(small, dustbin, 100)
    result = log_optimal_transport(padded, dustbin, 100, rows, cols)
    assert torch.allclose(result[:, :4, :5], reference[:, :4, :5], atol=1e-5)
    assert torch.allclose(result[:, :4, -1], reference[:, :4, -1], atol=1e-5)
    assert torch.allclose(result[:, -1, :5], reference[:, -1, :5], atol=1e-5)
    assert (result[:, 4:7, :] == LOG_ZERO).all()
    assert (result[:, :, 5:8] == LOG_ZERO).all()
    assert torch.isfinite(result).all()


def test_dustbin_absorbs_unmatched_rows():
    scores = torch.full((1, 4, 3), -8.0)
    scores[0, 0, 0] = scores[0, 1, 1] = scores[0, 2, 2] = 8.0   # row 3 resembles no column
    assignment = log_optimal_transport(scores, torch.tensor(0.0), 100).exp()[0]
    assert assignment[3, -1] > 0.95
    assert assignment[3, :3].sum() < 0.05
    for i in range(3):
        assert assignment[i, i] > 0.95


def test_sinkhorn_gradients_reach_scores_and_dustbin():
    sinkhorn = DustbinSinkhorn(num_iterations=20, dustbin_init=1.0)
    scores = torch.randn(2, 5, 4, requires_grad=True)
    sinkhorn(scores)[:, :-1, :-1].diagonal(dim1=1, dim2=2).sum().backward()
    assert torch.isfinite(scores.grad).all() and scores.grad.abs().sum() > 0
    assert sinkhorn.dustbin.grad is not None and sinkhorn.dustbin.grad.abs() > 0


def test_scaling_iterations_agree_with_the_log_domain_in_values_and_gradients():
    torch.manual_seed(7)
    rows = torch.rand(2, 12) > 0.2
    cols = torch.rand(2, 15) > 0.2
    results = {}
    for method in ("auto", "log"):
        scores = (torch.randn(2, 12, 15, generator=torch.Generator().manual_seed(8)) * 4).requires_grad_()
        dustbin = torch.tensor(0.5, requires_grad=True)
        out = log_optimal_transport(scores, dustbin, 100, rows, cols, method=method)
        (out.exp()[:, :-1, :-1] * torch.linspace(0, 1, 15)).sum().backward()
        results[method] = (out.detach(), scores.grad, dustbin.grad)
    for fast, exact in zip(results["auto"], results["log"]):
        assert torch.allclose(fast.exp() if fast.ndim == 3 else fast, exact.exp() if exact.ndim == 3 else exact,
                              atol=1e-4)


def test_an_empty_patch_keeps_the_scaling_iterations_and_matches_the_log_domain(monkeypatch):
    # fine matching pairs patches, and a superpoint can own no fine point: that batch element has no valid row,
    # so its dustbin column carries no mass; the fast iterations must still serve the whole batch
    torch.manual_seed(11)
    scores = torch.randn(3, 9, 8) * 4
    rows = torch.ones(3, 9, dtype=torch.bool)
    rows[1] = False
    cols = torch.rand(3, 8) > 0.2
    exact = log_optimal_transport(scores, torch.tensor(-1.0), 100, rows, cols, method="log")

    def no_fallback(*args, **kwargs):
        raise AssertionError("the scaling iterations fell back to the log domain")
    monkeypatch.setattr(sinkhorn, "_log_potentials", no_fallback)
    fast = log_optimal_transport(scores, torch.tensor(-1.0), 100, rows, cols)
    assert torch.allclose(fast.exp(), exact.exp(), atol=1e-4)
    assert fast.exp()[1, :-1, :].sum() == 0     # the empty patch matches nothing


def test_large_score_ranges_fall_back_to_the_log_domain():
    torch.manual_seed(9)
    scores = torch.randn(2, 8, 10) * 60     # range far beyond what the scaling iterations tolerate
    assignment = log_optimal_transport(scores, torch.tensor(0.0), 2000)  # sharp problems converge slowly
    assert torch.isfinite(assignment).all()
    assert torch.allclose(assignment.exp().sum(dim=1)[:, :-1], torch.ones(2, 10), atol=1e-4)
    assert torch.allclose(assignment.exp().sum(dim=2)[:, :-1], torch.ones(2, 8), atol=1e-3)


def test_sinkhorn_empty_problem_and_bad_input():
    none_valid = log_optimal_transport(torch.zeros(1, 3, 3), torch.tensor(0.0), 10,
                                       torch.zeros(1, 3, dtype=torch.bool), torch.zeros(1, 3, dtype=torch.bool))
    assert torch.isfinite(none_valid).all() and none_valid.exp()[:, :3, :3].sum() == 0
    with pytest.raises(ValueError, match="NaN"):
        log_optimal_transport(torch.tensor([[[float("nan")]]]), torch.tensor(0.0), 10)
    with pytest.raises(ValueError, match="row_mask"):
        log_optimal_transport(torch.zeros(1, 3, 3), torch.tensor(0.0), 10, torch.ones(1, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="num_iterations"):
        DustbinSinkhorn(0, 1.0)


# --- coarse matching ------------------------------------------------------------------------------------------

def test_coarse_cost_is_the_papers_formula(cfg):
    matcher = CoarseMatcher(cfg["coarse_matching"])
    rng = np.random.default_rng(2)
    f_p, f_q = rng.normal(size=(5, 16)), rng.normal(size=(6, 16))
    g_p, g_q = rng.random((5, 4)), rng.random((6, 4))
    cost = matcher.cost(*(torch.tensor(x) for x in (f_p, f_q, g_p, g_q))).numpy()
    eta = cfg["coarse_matching"]["eta"]
    for i in range(5):
        for j in range(6):
            feat = np.linalg.norm(f_p[i] / np.linalg.norm(f_p[i]) - f_q[j] / np.linalg.norm(f_q[j]))
            geo = np.linalg.norm(g_p[i] / np.linalg.norm(g_p[i]) - g_q[j] / np.linalg.norm(g_q[j]))
            assert cost[i, j] == pytest.approx((1 - eta) * feat + eta * geo, abs=1e-6)


def test_coarse_matcher_recovers_a_permutation_and_has_gradients(cfg):
    torch.manual_seed(3)
    matcher = CoarseMatcher(cfg["coarse_matching"])
    feats = torch.randn(40, 64, requires_grad=True)
    eigen = torch.rand(40, 4)
    perm = torch.randperm(40)
    log_assignment = matcher(feats, feats[perm], eigen, eigen[perm])
    assert log_assignment.shape == (41, 41)
    idx_p, idx_q, scores = matcher.select(log_assignment)
    assert len(idx_p) == 40
    assert torch.equal(perm[idx_q], idx_p)
    assert (scores >= cfg["coarse_matching"]["tau_c"]).all()
    assert (scores[:-1] >= scores[1:]).all()
    log_assignment[:-1, :-1].diagonal().sum().backward()
    assert feats.grad.abs().sum() > 0
    assert matcher.log_temperature.grad is not None and matcher.sinkhorn.dustbin.grad is not None


def _log_assignment(scores: list[list[float]]) -> torch.Tensor:
    """A (N+1, M+1) log assignment whose real block exponentiates to ``scores`` (dustbin entries unused)."""
    real = torch.tensor(scores)
    out = torch.full((real.shape[0] + 1, real.shape[1] + 1), math.log(0.01))
    out[:-1, :-1] = real.clamp(min=1e-9).log()
    return out


MNN_CASE = [[0.60, 0.10, 0.00, 0.00],
            [0.50, 0.20, 0.10, 0.00],   # best column 0, but column 0 prefers row 0: not mutual
            [0.00, 0.05, 0.30, 0.00],   # mutual (2, 2), passes tau_c
            [0.00, 0.00, 0.02, 0.10]]   # mutual (3, 3), below tau_c


def test_select_keeps_mutual_nearest_neighbours_above_tau(cfg):
    matcher = CoarseMatcher(_coarse_cfg(cfg, tau_c=0.15, min_correspondences=1, max_correspondences=10))
    idx_p, idx_q, scores = matcher.select(_log_assignment(MNN_CASE))
    assert idx_p.tolist() == [0, 2] and idx_q.tolist() == [0, 2]
    assert scores.tolist() == pytest.approx([0.6, 0.3])


def test_select_caps_and_falls_back(cfg):
    capped = CoarseMatcher(_coarse_cfg(cfg, tau_c=0.15, min_correspondences=1, max_correspondences=1))
    idx_p, idx_q, _ = capped.select(_log_assignment(MNN_CASE))
    assert idx_p.tolist() == [0] and idx_q.tolist() == [0]
    # Only 2 pairs pass: the fallback takes the 4 best candidates, all mutual pairs first, then the best other.
    fallback = CoarseMatcher(_coarse_cfg(cfg, tau_c=0.15, min_correspondences=4, max_correspondences=10))
    idx_p, idx_q, scores = fallback.select(_log_assignment(MNN_CASE))
    assert list(zip(idx_p.tolist(), idx_q.tolist())) == [(0, 0), (2, 2), (3, 3), (1, 0)]
    assert scores.tolist() == pytest.approx([0.6, 0.3, 0.1, 0.5])


def test_coarse_matcher_rejects_bad_config_and_input(cfg):
    section = dict(cfg["coarse_matching"])
    del section["temperature_init"]
    with pytest.raises(ValueError, match="temperature_init"):
        CoarseMatcher(section)
    with pytest.raises(ValueError, match="min_correspondences"):
        CoarseMatcher(_coarse_cfg(cfg, min_correspondences=10, max_correspondences=5))
    matcher = CoarseMatcher(cfg["coarse_matching"])
    with pytest.raises(ValueError, match="eigen"):
        matcher(torch.randn(5, 8), torch.randn(6, 8), torch.rand(4, 4), torch.rand(6, 4))
    with pytest.raises(ValueError, match="feats_q"):
        matcher(torch.randn(5, 8), torch.randn(6, 7), torch.rand(5, 4), torch.rand(6, 4))
    with pytest.raises(ValueError, match="section 'x'"):
        config_value({}, "x", "y")


# --- point-to-node grouping ------------------------------------------------------------------------------------

def _brute_force_groups(fine: np.ndarray, nodes: np.ndarray, k: int) -> list[list[int]]:
    distance = np.linalg.norm(fine[:, None] - nodes[None], axis=2)
    owner = distance.argmin(axis=1)
    groups = []
    for node in range(len(nodes)):
        members = np.flatnonzero(owner == node)
        groups.append(members[np.argsort(distance[members, node])][:k].tolist())
    return groups


def test_group_points_matches_brute_force_and_pads():
    rng = np.random.default_rng(4)
    fine = rng.uniform(0, 1, (300, 3))
    nodes = np.concatenate([rng.uniform(0, 1, (12, 3)), [[10.0, 10.0, 10.0]]])  # the last node gets nobody
    k = 16
    indices, mask = group_points(torch.tensor(fine), torch.tensor(nodes), k)
    assert indices.shape == (13, k) and mask.shape == (13, k) and indices.dtype == torch.int64
    expected = _brute_force_groups(fine, nodes, k)
    for node, members in enumerate(expected):
        assert indices[node, :len(members)].tolist() == members      # K nearest members, nearest first
        assert mask[node].sum() == len(members)
        assert (indices[node, len(members):] == len(fine)).all()    # padded with Nf
    assert not mask[-1].any()
    assert any(len(m) == k for m in expected) and any(len(m) < k for m in expected)


def test_group_points_covers_every_point_when_k_is_large():
    rng = np.random.default_rng(5)
    fine, nodes = rng.normal(size=(500, 3)), rng.normal(size=(20, 3))
    indices, mask = group_points(fine, nodes, 500)
    assert sorted(indices[mask].tolist()) == list(range(500))


def test_group_points_rejects_bad_input():
    with pytest.raises(ValueError, match="fine_points"):
        group_points(np.zeros((5, 2)), np.zeros((3, 3)), 4)
    with pytest.raises(ValueError, match="NaN"):
        group_points(np.full((5, 3), np.nan), np.zeros((3, 3)), 4)
    with pytest.raises(ValueError, match="empty"):
        group_points(np.zeros((5, 3)), np.zeros((0, 3)), 4)


def test_trimming_the_padding_columns_changes_no_attention_or_match(cfg):
    rng = np.random.default_rng(8)
    fine = torch.tensor(rng.uniform(0, 1, (400, 3)), dtype=torch.float32)
    nodes = torch.cat([fine[:30], torch.full((1, 3), 10.0)])       # the last patch is empty
    index, mask = group_points(fine, nodes, 64)
    trimmed_index, trimmed_mask = trim_patch_padding(index, mask)
    width = int(mask.sum(dim=1).max())
    assert 1 < width < 64 and trimmed_index.shape == (31, width)
    assert torch.equal(trimmed_index, index[:, :width]) and not mask[:, width:].any()
    torch.manual_seed(9)
    feats = torch.cat([torch.randn(400, 32), torch.zeros(1, 32)])
    points = torch.cat([fine, torch.zeros(1, 3)])
    attention = LocalGeometricSelfAttention(32, 4, 0.05)
    full = attention(points[index], feats[index], mask)
    short = attention(points[trimmed_index], feats[trimmed_index], trimmed_mask)
    assert torch.allclose(full[:, :width], short, atol=1e-6)
    matcher = FineMatcher(cfg["fine_matching"])
    pairs = torch.tensor([[0, 1], [2, 2], [5, 7], [30, 3]])
    found = []
    for table, valid, refined in ((index, mask, full), (trimmed_index, trimmed_mask, short)):
        p, q = table[pairs[:, 0]], table[pairs[:, 1]]
        log_assignment = matcher(refined[pairs[:, 0]], refined[pairs[:, 1]], valid[pairs[:, 0]], valid[pairs[:, 1]])
        found.append(matcher.extract(log_assignment, points[p], points[q], valid[pairs[:, 0]], valid[pairs[:, 1]]))
    assert len(found[0][0]) > 0
    for a, b in zip(*found):
        assert torch.allclose(a.float(), b.float(), atol=1e-5)
    assert trim_patch_padding(index[:0], mask[:0])[0].shape == (0, 1)


# --- fine matching ----------------------------------------------------------------------------------------------

def test_fine_extract_takes_the_union_of_row_and_column_maxima(cfg):
    matcher = FineMatcher(cfg["fine_matching"])
    # Patch pair 0: rows pick (0,0), (1,0), (2,2); columns pick (0,0), (2,1), (2,2) -> union of 4 pairs.
    # Patch pair 1: row 2 and column 2 are padding and must never be chosen, despite their high values.
    block0 = [[0.5, 0.1, 0.0], [0.3, 0.1, 0.0], [0.0, 0.2, 0.6]]
    block1 = [[0.7, 0.1, 0.9], [0.1, 0.4, 0.9], [0.9, 0.9, 0.9]]
    log_assignment = torch.stack([_log_assignment(block0), _log_assignment(block1)])
    points_p = torch.arange(2 * 3 * 3, dtype=torch.float32).reshape(2, 3, 3)
    points_q = -points_p
    mask_p = torch.tensor([[True, True, True], [True, True, False]])
    mask_q = torch.tensor([[True, True, True], [True, True, False]])
    src, tgt, scores, pair = matcher.extract(log_assignment, points_p, points_q, mask_p, mask_q)
    found = {(int(b), tuple(s.tolist()), tuple(t.tolist())) for b, s, t in zip(pair, src, tgt)}
    expected_index = [(0, 0, 0), (0, 1, 0), (0, 2, 1), (0, 2, 2), (1, 0, 0), (1, 1, 1)]
    expected = {(b, tuple(points_p[b, i].tolist()), tuple(points_q[b, j].tolist())) for b, i, j in expected_index}
    assert len(pair) == len(expected) and found == expected
    assert sorted(scores.tolist()) == pytest.approx(sorted([0.5, 0.3, 0.2, 0.6, 0.7, 0.4]))


def test_fine_extract_min_score_prunes(cfg):
    matcher = FineMatcher(dict(cfg["fine_matching"], min_score=0.45))
    log_assignment = _log_assignment([[0.5, 0.1, 0.0], [0.3, 0.1, 0.0], [0.0, 0.2, 0.6]])[None]
    points = torch.randn(1, 3, 3)
    mask = torch.ones(1, 3, dtype=torch.bool)
    _, _, scores, _ = matcher.extract(log_assignment, points, points, mask, mask)
    assert sorted(scores.tolist()) == pytest.approx([0.5, 0.6])


def test_fine_matcher_matches_identical_patches(cfg):
    torch.manual_seed(6)
    matcher = FineMatcher(cfg["fine_matching"])
    feats = torch.nn.functional.normalize(torch.randn(3, 10, 32), dim=-1) * 8.0
    perm = torch.randperm(10)
    mask = torch.ones(3, 10, dtype=torch.bool)
    mask[1, 7:] = False
    mask_q = mask[:, perm]
    log_assignment = matcher(feats, feats[:, perm], mask, mask_q)
    assert log_assignment.shape == (3, 11, 11)
    assert (log_assignment[1, 7:10] == LOG_ZERO).all()
    points = torch.randn(3, 10, 3)
    src, tgt, _, pair = matcher.extract(log_assignment, points, points[:, perm], mask, mask_q)
    assert len(pair) == int(mask.sum())
    assert torch.equal(src, tgt)
    with pytest.raises(ValueError, match="mask"):
        matcher(feats, feats, mask[:, :5], mask)


def test_fine_scores_unit_distance_ignores_norms_and_dot_is_geotransformers(cfg):
    torch.manual_seed(10)
    feats_p, feats_q = torch.randn(2, 6, 16), torch.randn(2, 7, 16)
    mask_p, mask_q = torch.ones(2, 6, dtype=torch.bool), torch.ones(2, 7, dtype=torch.bool)
    matcher = FineMatcher(cfg["fine_matching"])
    assert matcher.feature_score == "unit_distance"
    scaled = matcher(feats_p * torch.rand(2, 6, 1) * 10, feats_q * torch.rand(2, 7, 1) * 10, mask_p, mask_q)
    assert torch.allclose(matcher(feats_p, feats_q, mask_p, mask_q), scaled, atol=1e-4)
    dot = FineMatcher(dict(cfg["fine_matching"], feature_score="dot"))
    expected = log_optimal_transport(feats_p @ feats_q.transpose(1, 2) / 4.0, dot.sinkhorn.dustbin,
                                     dot.sinkhorn.num_iterations)
    assert torch.allclose(dot(feats_p, feats_q, mask_p, mask_q), expected, atol=1e-5)
    with pytest.raises(ValueError, match="feature_score"):
        FineMatcher(dict(cfg["fine_matching"], feature_score="cosine"))


def test_fine_matcher_without_coarse_pairs(cfg):
    matcher = FineMatcher(cfg["fine_matching"])
    feats, mask = torch.randn(0, 8, 32), torch.ones(0, 8, dtype=torch.bool)
    log_assignment = matcher(feats, feats, mask, mask)
    assert log_assignment.shape == (0, 9, 9)
    src, tgt, scores, pair = matcher.extract(log_assignment, torch.zeros(0, 8, 3), torch.zeros(0, 8, 3), mask, mask)
    assert src.shape == (0, 3) and tgt.shape == (0, 3) and scores.shape == (0,) and pair.shape == (0,)
