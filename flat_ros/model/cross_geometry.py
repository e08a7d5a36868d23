"""Cross-geometric structure of a pair of superpoint clouds (FLAT, Sec. 3.3): pure functions, no parameters.

For each superpoint of P (and of Q) we take its k nearest same-cloud superpoints inside a ball of radius r, build
the distance-weighted local covariance, and read its eigenvalues and its smallest eigenvector v (a normal). From
these come (1) the intra-cloud costs ``C_sk = |p_s - p_k|^2 + alpha |v_s - v_k|^2``, (2) the entropic
Gromov-Wasserstein plan S between P and Q, (3) the eigen features ``f^g`` and (4) the cross angles ``theta^x_ij``.
Each of them depends on P and Q only through distances, eigenvalues and normals that move with their own cloud,
so all are invariant to two independent rigid motions of P and of Q (test/test_cross_geometry.py checks it).

Conventions fixed here (the paper is silent on them):

* Neighbours: the k nearest other superpoints of the same cloud; those farther than r are masked out of the
  covariance. For the angles a masked slot repeats the nearest neighbour, which leaves the maximum over x
  unchanged; a point whose ball is empty therefore uses its nearest neighbour, wherever it is.
* Covariance weights ``(phi - d) / sum(phi - d)`` (phi = the largest neighbour distance) give the farthest
  neighbour weight 0 and vanish altogether when all neighbours are equidistant (e.g. a single neighbour); the
  weights are then uniform. A point with no neighbour in its ball has a zero covariance.
* Normal sign and degeneracy: v is multiplied by ``clamp(cos / 0.05, -1, 1)``, cos = the cosine between v and
  ``p - centroid``: it points from the centroid towards the point, and it fades continuously to the zero vector
  where that dot product is ~0 (within ~3 degrees of perpendicular, e.g. a plane through the centroid) instead of
  flipping at random. It is also multiplied by ``clamp((lambda2 - lambda1) / (0.05 lambda3), 0, 1)``, which is 0
  when the smallest eigenvector is not unique: fewer than 3 neighbours, collinear or coincident neighbours, an
  empty ball. So v is always finite, and zero exactly where no normal is defined.
* Cost normalisation: both cost matrices are divided by one common scale, the largest entry of either (detached),
  so that ``gw_epsilon`` is relative to the cost range and the two metrics stay comparable.
* Gromov-Wasserstein: the square-loss entropic GW of Peyre et al. 2016 (as POT's ``entropic_gromov_wasserstein``):
  each outer iteration linearises the GW energy at the current plan S (POT's ``gwggrad``:
  ``2 (rowmean((C^P)^2) + colmean((C^Q)^2) - 2 C^P S C^Q)``, evaluated through the rank-8 factors of the
  squared-distance costs) and projects it on the uniform marginals with log-stabilised Sinkhorn, the potentials
  warm-started from the previous outer iteration. The iterations run without gradient; then one more
  linearisation and one Sinkhorn projection pair are taken WITH gradient from the converged (detached) plan and
  potentials. That final step is a one-step approximation of the implicit gradient and is how the learnable alpha
  receives a gradient.
* Similarity: ``s = S * max(N, M)``. With uniform marginals every plan entry is at most ``min(1/N, 1/M)``, so
  s lies in [0, 1] by construction (a clamp only absorbs round-off) and ``1 - s`` in [0, 1].
* Cross angles: ``theta^x_ij`` in radians in [0, pi]; where either vector is ~0 (two eigen features coincide) the
  product of norms is floored at 1e-12, so the angle tends to 90 degrees (finite, never NaN). x runs over the
  ``angle_neighbors`` (k_a) nearest of the k ball neighbours. The paper uses all k = 10; a smaller k_a (3 is the
  triplet count of GeoTransformer's self-attention angles) is the CPU budget's knob, because the maximum over x
  costs k_a lookups per (i, j) and direction and is the largest part of FLAT's cost over vanilla cross-attention
  (BENCHMARKS.md, transformer section). Weights are bound to it (it is an architecture key).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from flat_ros.utils.concurrency import SEQUENTIAL, PairRunner

_SIGN_COS_TOL = 0.05   # |cos(v, p - centroid)| below which the normal fades to zero
_EIGEN_GAP_TOL = 0.05  # (lambda2 - lambda1) / lambda3 below which the smallest eigenvector is not unique
_TINY = 1e-12
_LOG_FLOOR = -80.0     # exponents below this are treated as this (e^-80 ~ 2e-35)
_LOG2_E = 1.0 / math.log(2.0)


@dataclass
class CrossGeometry:
    """Everything the cross-attention and the coarse matching need about a pair (P: N points, Q: M points).

    Computed once per pair by :func:`compute_cross_geometry` and shared by every cross-attention block.
    """

    neighbors_p: torch.Tensor          # (N, k) int64: k nearest other superpoints of P
    neighbors_mask_p: torch.Tensor     # (N, k) bool: neighbour inside the ball of radius r
    neighbors_q: torch.Tensor          # (M, k)
    neighbors_mask_q: torch.Tensor     # (M, k)
    eigenvalues_p: torch.Tensor        # (N, 3) ascending
    eigenvalues_q: torch.Tensor        # (M, 3)
    normals_p: torch.Tensor            # (N, 3) signed smallest eigenvectors (zero where undefined)
    normals_q: torch.Tensor            # (M, 3)
    cost_p: torch.Tensor               # (N, N) normalised intra-cloud cost (carries the gradient of alpha)
    cost_q: torch.Tensor               # (M, M)
    plan: torch.Tensor                 # (N, M) entropic GW plan, rows sum to 1/N, columns to 1/M
    similarity: torch.Tensor           # (N, M) s = plan * max(N, M), in [0, 1]
    eigen_features_p: torch.Tensor     # (N, 4) f^g
    eigen_features_q: torch.Tensor     # (M, 4)
    angles_pq: torch.Tensor            # (k_a, N, M) theta^x_ij, x over the k_a nearest neighbours of p_i (radians)
    angles_qp: torch.Tensor            # (k_a, M, N) theta^y_ji, y over the k_a nearest neighbours of q_j (radians)


def check_points(points: torch.Tensor, name: str) -> None:
    """Raise ValueError unless ``points`` is a finite floating (N, 3) tensor with N >= 2."""
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] != 3:
        shape = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ValueError(f"{name} must be a (N, 3) tensor, got {shape}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {points.dtype}")
    if points.shape[0] < 2:
        raise ValueError(f"{name} needs at least 2 superpoints for neighbourhoods, got {points.shape[0]}")
    if not torch.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or infinite coordinates")


def ball_neighbors(points: torch.Tensor, k: int, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest other points of every point, nearest first, and a mask of those within ``radius``.

    With fewer than k other points the missing slots repeat the nearest neighbour and are masked out.
    """
    if k < 1 or radius <= 0:
        raise ValueError(f"need k >= 1 and radius > 0, got k={k}, radius={radius}")
    n = points.shape[0]
    dist = torch.cdist(points, points)
    dist.fill_diagonal_(math.inf)
    k_avail = min(k, n - 1)
    near_dist, near_idx = dist.topk(k_avail, dim=1, largest=False)
    mask = near_dist <= radius
    if k_avail < k:
        pad = k - k_avail
        near_idx = torch.cat([near_idx, near_idx[:, :1].expand(n, pad)], dim=1)
        mask = torch.cat([mask, mask.new_zeros((n, pad))], dim=1)
    return near_idx, mask


def local_covariances(points: torch.Tensor, neighbors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(N, 3, 3) covariances of the masked neighbours about each point, weights ``(phi - d) / sum(phi - d)``."""
    offsets = points[neighbors] - points[:, None, :]                       # (N, k, 3)
    dist = offsets.norm(dim=-1)
    valid = mask.to(points.dtype)
    phi = (dist * valid).amax(dim=1, keepdim=True)
    raw = (phi - dist).clamp_min(0) * valid
    total = raw.sum(dim=1, keepdim=True)
    count = valid.sum(dim=1, keepdim=True)
    uniform = valid / count.clamp_min(1)
    degenerate = total <= _TINY * phi.clamp_min(_TINY)
    weights = torch.where(degenerate, uniform, raw / total.clamp_min(_TINY))
    return torch.einsum("nk,nki,nkj->nij", weights, offsets, offsets)


def signed_normals(points: torch.Tensor, covariances: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ascending eigenvalues (N, 3) and the smallest eigenvectors signed and faded as the module docstring says."""
    evals, evecs = torch.linalg.eigh(covariances.double())
    evals = evals.clamp_min(0)
    v = evecs[:, :, 0]
    gap = ((evals[:, 1] - evals[:, 0]) / (_EIGEN_GAP_TOL * evals[:, 2]).clamp_min(_TINY)).clamp(0, 1)
    gap = torch.where(evals[:, 2] > _TINY, gap, torch.zeros_like(gap))
    outward = points.double() - points.double().mean(dim=0)
    reach = outward.norm(dim=1)
    cos = (v * outward).sum(dim=1) / reach.clamp_min(_TINY)
    sign = torch.where(reach > _TINY, (cos / _SIGN_COS_TOL).clamp(-1, 1), torch.zeros_like(cos))
    normals = v * (gap * sign)[:, None]
    return evals.to(points.dtype), normals.to(points.dtype)


def cost_embedding(points: torch.Tensor, normals: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """z = [p, sqrt(alpha) v] (N, 6): the intra-cloud cost ``C_sk = |p_s - p_k|^2 + alpha |v_s - v_k|^2`` is the
    squared distance between the rows of z (differentiable in alpha)."""
    return torch.cat([points, alpha.to(points.dtype).sqrt() * normals], dim=1)


def _exp(x: torch.Tensor) -> torch.Tensor:
    """``exp(x)`` with x floored at ``_LOG_FLOOR``, computed as ``2^(x log2 e)``.

    Entries below e^-80 (relative to the largest) are irrelevant to a transport plan, and the floor keeps float32
    off its ~10x slower underflow path. ``exp2`` is used because on CPU torch's vectorised ``exp2`` runs 3-7x
    faster than its ``exp`` (benchmarks/bench_transformer.py, GW row) at the same float32 accuracy, and the
    exponentials are most of the Gromov-Wasserstein time.
    """
    return torch.exp2(x.clamp_min(_LOG_FLOOR).mul_(_LOG2_E))


def _logsumexp(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``torch.logsumexp`` over ``dim`` of a finite tensor, through :func:`_exp`."""
    peak = x.amax(dim=dim, keepdim=True)
    return (peak + _exp(x - peak).sum(dim=dim, keepdim=True).log()).squeeze(dim)


def _sinkhorn(cost: torch.Tensor, epsilon: float, f: torch.Tensor, g: torch.Tensor, iterations: int
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sinkhorn on uniform marginals from potentials (f, g): new potentials and the plan
    ``exp((f_i + g_j - C_ij) / eps)``.

    Log-stabilised with absorption (Schmitzer 2019): one log-domain projection pair brings the potentials to the
    scale of ``cost``, the remaining ``iterations - 1`` pairs are cheap matrix-vector scalings of the resulting
    kernel, and the scalings are absorbed back into the potentials at the end.
    """
    n, m = cost.shape
    scaled = cost / -epsilon
    f = epsilon * (-math.log(n) - _logsumexp(scaled + g[None, :] / epsilon, dim=1))
    g = epsilon * (-math.log(m) - _logsumexp(scaled + f[:, None] / epsilon, dim=0))
    kernel = _exp(scaled + (f[:, None] + g[None, :]) / epsilon)
    if iterations == 1:
        return f, g, kernel
    u, v = kernel.new_ones(n), kernel.new_ones(m)
    for _ in range(iterations - 1):
        u = (1.0 / n) / (kernel @ v)
        v = (1.0 / m) / (kernel.T @ u)
    return f + epsilon * u.log(), g + epsilon * v.log(), kernel * u[:, None] * v[None, :]


def squared_distances(embedding: torch.Tensor) -> torch.Tensor:
    """Dense (N, N) squared Euclidean distances between the rows of ``embedding``."""
    return torch.cdist(embedding, embedding).square()


def _factors(embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(L, R) of width d + 2 with ``L @ R.T`` = the squared distances of the (centred) rows of ``embedding``."""
    z = embedding - embedding.mean(dim=0)
    sq = z.square().sum(dim=1, keepdim=True)
    ones = torch.ones_like(sq)
    return torch.cat([sq, ones, -2.0 * z], dim=1), torch.cat([ones, sq, z], dim=1)


def _gw_terms(embedding_p: torch.Tensor, embedding_q: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """What the GW linearisation needs: ``rowmean((C^P)^2) + colmean((C^Q)^2)`` (N, M) and the factors of both
    costs (uniform marginals)."""
    const = (squared_distances(embedding_p).square().mean(dim=1, keepdim=True)
             + squared_distances(embedding_q).square().mean(dim=1)[None, :])
    return (const, *_factors(embedding_p), *_factors(embedding_q))


def _gw_linearisation(terms: tuple[torch.Tensor, ...], plan: torch.Tensor) -> torch.Tensor:
    """Gradient of the GW energy at ``plan`` (POT's ``gwggrad``): ``2 (const - 2 C^P plan C^Q)`` (N, M)."""
    const, left_p, right_p, left_q, right_q = terms
    core = (right_p.T @ plan) @ right_q                                           # (d + 2, d' + 2)
    return 2.0 * (const - 2.0 * (left_p @ core) @ left_q.T)


def entropic_gromov_wasserstein(embedding_p: torch.Tensor, embedding_q: torch.Tensor, epsilon: float,
                                outer_iterations: int, sinkhorn_iterations: int) -> torch.Tensor:
    """Entropic square-loss GW plan (N, M), uniform marginals, between the metric spaces whose costs are the
    squared Euclidean distances between the rows of ``embedding_p`` (N, d) and of ``embedding_q`` (M, d').

    A squared-distance matrix has rank <= d + 2, so the linearisation ``C^P S C^Q`` costs O((d + 2) N M) instead of
    two dense N^3 products. Iterations without gradient, then one differentiable linearisation + Sinkhorn
    projection pair (see the module docstring): the result's gradient reaches both embeddings.
    """
    if epsilon <= 0 or outer_iterations < 1 or sinkhorn_iterations < 1:
        raise ValueError(f"GW needs epsilon > 0 and >= 1 iterations, got epsilon={epsilon}, "
                         f"outer={outer_iterations}, sinkhorn={sinkhorn_iterations}")
    n, m = embedding_p.shape[0], embedding_q.shape[0]
    with torch.no_grad():
        fixed = _gw_terms(embedding_p.detach(), embedding_q.detach())
        plan = embedding_p.new_full((n, m), 1.0 / (n * m))
        f, g = embedding_p.new_zeros(n), embedding_p.new_zeros(m)
        for _ in range(outer_iterations):
            f, g, plan = _sinkhorn(_gw_linearisation(fixed, plan), epsilon, f, g, sinkhorn_iterations)
    lin = _gw_linearisation(_gw_terms(embedding_p, embedding_q), plan)
    return _sinkhorn(lin, epsilon, f, g, 1)[2]


def plan_similarity(plan: torch.Tensor) -> torch.Tensor:
    """``s = plan * max(N, M)`` clamped to [0, 1] (exact bound for uniform marginals, see module docstring)."""
    return (plan * max(plan.shape)).clamp(0.0, 1.0)


def eigen_features(points: torch.Tensor, eigenvalues: torch.Tensor, center_eigenvalues: torch.Tensor
                   ) -> torch.Tensor:
    """``f^g = [|lambda - lambda_c| / max_j |p_j - p_c|, lambda]`` (N, 4); p_c = this cloud's centroid."""
    extent = (points - points.mean(dim=0)).norm(dim=1).max().clamp_min(_TINY)
    spread = (eigenvalues - center_eigenvalues).norm(dim=1, keepdim=True) / extent
    return torch.cat([spread, eigenvalues], dim=1)


def cross_angles(features_a: torch.Tensor, features_b: torch.Tensor, neighbors_a: torch.Tensor,
                 mask_a: torch.Tensor) -> torch.Tensor:
    """``theta^x_ij`` as a (k, Na, Nb) tensor: slot x holds the angle between ``f_ai - f_bj`` and ``f_x - f_bj``
    for the x-th neighbour of a_i (masked slots use the nearest neighbour: harmless for the maximum over x).

    Computed from Gram matrices of the features (centred on their joint mean to limit cancellation), one cache-sized
    (Na, Nb) slot at a time. Where either vector vanishes the product of norms is floored at 1e-12, so the angle
    tends to 90 degrees there instead of being undefined.
    """
    centre = torch.cat([features_a, features_b], dim=0).mean(dim=0)
    fa, fb = features_a - centre, features_b - centre
    slots = torch.where(mask_a, neighbors_a, neighbors_a[:, :1]).T.contiguous()   # (k, Na)
    cross = fa @ fb.T                                                             # <f_ai, f_bj>
    sq_b = fb.square().sum(dim=1)
    norm_to_i = (fa.square().sum(dim=1)[:, None] - 2.0 * cross + sq_b[None, :]).clamp_min(0).sqrt()
    angles = cross.new_empty((slots.shape[0], *cross.shape))
    for slot, x in enumerate(slots):
        # <f_ai - f_bj, f_x - f_bj> = <f_ai, f_x> - <f_ai, f_bj> - <f_x, f_bj> + |f_bj|^2
        cos = torch.index_select(cross, 0, x).add_(cross).neg_().add_(sq_b[None, :])
        cos.add_((fa * fa[x]).sum(dim=1)[:, None])
        cos.div_(torch.index_select(norm_to_i, 0, x).mul_(norm_to_i).clamp_min_(_TINY)).clamp_(-1.0, 1.0)
        torch.arccos(cos, out=angles[slot])
    return angles


def _local_shape(points: torch.Tensor, k: int, radius: float
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One cloud's ball neighbours, their mask, and the eigenvalues and signed normals of its local covariances."""
    neighbors, mask = ball_neighbors(points, k, radius)
    eigenvalues, normals = signed_normals(points, local_covariances(points, neighbors, mask))
    return neighbors, mask, eigenvalues, normals


def compute_cross_geometry(points_p: torch.Tensor, points_q: torch.Tensor, alpha: torch.Tensor,
                           cfg: dict[str, Any], runner: PairRunner = SEQUENTIAL) -> CrossGeometry:
    """All cross-geometric quantities of the pair (P, Q) for the ``cross_geometry`` config section; ``runner``
    may compute each cloud's (and each direction's) share concurrently.

    Everything is computed in the dtype of ``points_p`` (pass float64 for exact invariance checks); only the
    costs, the plan and the similarity depend on ``alpha`` and carry its gradient.
    """
    check_points(points_p, "points_p")
    check_points(points_q, "points_q")
    if points_p.dtype != points_q.dtype or points_p.device != points_q.device:
        raise ValueError("points_p and points_q must share dtype and device")
    k, radius = int(cfg["num_neighbors"]), float(cfg["neighbor_radius"])
    angle_k = int(cfg["angle_neighbors"])
    if not 1 <= angle_k <= k:
        raise ValueError(f"cross_geometry.angle_neighbors must be in [1, num_neighbors = {k}], got {angle_k}")
    points_p, points_q = points_p.detach(), points_q.detach()
    with torch.no_grad():
        (nbr_p, mask_p, evals_p, normals_p), (nbr_q, mask_q, evals_q, normals_q) = runner.both(
            _local_shape, (points_p, k, radius), (points_q, k, radius))
        center = torch.cat([evals_p, evals_q], dim=0).mean(dim=0)
        fg_p = eigen_features(points_p, evals_p, center)
        fg_q = eigen_features(points_q, evals_q, center)
        angles_pq, angles_qp = runner.both(cross_angles, (fg_p, fg_q, nbr_p[:, :angle_k], mask_p[:, :angle_k]),
                                           (fg_q, fg_p, nbr_q[:, :angle_k], mask_q[:, :angle_k]))
    embed_p, embed_q = cost_embedding(points_p, normals_p, alpha), cost_embedding(points_q, normals_q, alpha)
    raw_p, raw_q = squared_distances(embed_p), squared_distances(embed_q)
    scale = torch.maximum(raw_p.detach().max(), raw_q.detach().max()).clamp_min(_TINY)
    cost_p, cost_q = raw_p / scale, raw_q / scale
    plan = entropic_gromov_wasserstein(embed_p / scale.sqrt(), embed_q / scale.sqrt(), float(cfg["gw_epsilon"]),
                                       int(cfg["gw_outer_iterations"]), int(cfg["gw_sinkhorn_iterations"]))
    return CrossGeometry(nbr_p, mask_p, nbr_q, mask_q, evals_p, evals_q, normals_p, normals_q, cost_p, cost_q,
                         plan, plan_similarity(plan), fg_p, fg_q, angles_pq, angles_qp)
