"""Coarse (superpoint) matching: feature + eigen-feature cost, dustbin Sinkhorn, mutual nearest neighbours.

The paper (Sec. 3.3, "Coarse Matching") defines the cost

    C_ij = (1 - eta) | f_pi/|f_pi| - f_qj/|f_qj| | + eta | fg_pi/|fg_pi| - fg_qj/|fg_qj| |

between transformer features f and 4-d eigen features fg, solves the assignment by Sinkhorn and keeps the mutual
nearest neighbours scoring at least tau_c. The paper states the problem as min <C, Gamma>; we turn the cost into
scores ``-C / temperature`` with a learnable temperature (the entropic regularisation of that problem) and add the
learnable dustbin of SuperGlue / GeoTransformer so that superpoints outside the overlap can stay unmatched.
"""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from flat_ros.config import config_value
from flat_ros.matching.sinkhorn import DustbinSinkhorn

#: Squared distances below this are clamped before the square root, whose gradient is infinite at 0.
_MIN_SQUARED_DISTANCE = 1e-12
SECTION = "coarse_matching"


def unit_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise Euclidean distances (..., N, M) between the L2-normalised rows of a (..., N, D) and b (..., M, D).

    A zero row normalises to the zero vector (distance 1 to every unit vector) instead of NaN.
    """
    a = F.normalize(a, dim=-1)
    b = F.normalize(b, dim=-1)
    squared = ((a * a).sum(-1)[..., :, None] + (b * b).sum(-1)[..., None, :]
               - 2.0 * a @ b.transpose(-1, -2))
    return squared.clamp(min=_MIN_SQUARED_DISTANCE).sqrt()


class CoarseMatcher(nn.Module):
    """Superpoint matcher built from the ``coarse_matching`` section of a preset.

    Keys: ``eta``, ``sinkhorn_iterations``, ``tau_c``, ``max_correspondences``, ``min_correspondences``,
    ``temperature_init`` (initial softmax temperature of the cost, learnable, > 0) and ``dustbin_init``
    (initial dustbin score, learnable).
    """

    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        self.eta = float(config_value(cfg, SECTION, "eta"))
        self.tau_c = float(config_value(cfg, SECTION, "tau_c"))
        self.max_correspondences = int(config_value(cfg, SECTION, "max_correspondences"))
        self.min_correspondences = int(config_value(cfg, SECTION, "min_correspondences"))
        temperature = float(config_value(cfg, SECTION, "temperature_init"))
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"coarse_matching.eta must lie in [0, 1], got {self.eta}")
        if not 1 <= self.min_correspondences <= self.max_correspondences:
            raise ValueError("coarse_matching needs 1 <= min_correspondences <= max_correspondences, got "
                             f"{self.min_correspondences} and {self.max_correspondences}")
        if not temperature > 0.0:
            raise ValueError(f"coarse_matching.temperature_init must be positive, got {temperature}")
        self.log_temperature = nn.Parameter(torch.tensor(math.log(temperature)))
        self.sinkhorn = DustbinSinkhorn(int(config_value(cfg, SECTION, "sinkhorn_iterations")),
                                        float(config_value(cfg, SECTION, "dustbin_init")))

    @property
    def temperature(self) -> torch.Tensor:
        """The current (positive) temperature."""
        return self.log_temperature.exp()

    def cost(self, feats_p: torch.Tensor, feats_q: torch.Tensor, eigen_p: torch.Tensor,
             eigen_q: torch.Tensor) -> torch.Tensor:
        """The paper's cost matrix C (N, M) from features (N, C), (M, C) and eigen features (N, 4), (M, 4)."""
        for name, tensor, width in (("feats_p", feats_p, None), ("feats_q", feats_q, feats_p.shape[-1]),
                                    ("eigen_p", eigen_p, None), ("eigen_q", eigen_q, eigen_p.shape[-1])):
            if tensor.ndim != 2 or (width is not None and tensor.shape[1] != width):
                raise ValueError(f"{name} must be a 2-d (points, channels) tensor matching its partner, "
                                 f"got shape {tuple(tensor.shape)}")
        if feats_p.shape[0] != eigen_p.shape[0] or feats_q.shape[0] != eigen_q.shape[0]:
            raise ValueError("features and eigen features must describe the same superpoints, got "
                             f"{feats_p.shape[0]}/{eigen_p.shape[0]} and {feats_q.shape[0]}/{eigen_q.shape[0]}")
        return ((1.0 - self.eta) * unit_distance(feats_p, feats_q)
                + self.eta * unit_distance(eigen_p, eigen_q))

    def forward(self, feats_p: torch.Tensor, feats_q: torch.Tensor, eigen_p: torch.Tensor,
                eigen_q: torch.Tensor) -> torch.Tensor:
        """Log assignment (N + 1, M + 1) between the N source and M target superpoints (last row/col: dustbin)."""
        scores = -self.cost(feats_p, feats_q, eigen_p, eigen_q) / self.temperature
        return self.sinkhorn(scores[None])[0]

    @torch.no_grad()
    def select(self, log_assignment: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Superpoint correspondences (idx_p, idx_q, scores) from a log assignment (N + 1, M + 1).

        Kept: mutual nearest neighbours of the real block (dustbin dropped) whose score exp(log assignment) is at
        least tau_c, the ``max_correspondences`` best of them when more pass. When fewer than
        ``min_correspondences`` pass (an untrained or unsure model), the ``min_correspondences`` best candidates
        are kept instead, mutual nearest neighbours first, then the best remaining entries, so that the
        estimators always get hypotheses. Ordered best first (by score; in the fallback, mutual pairs before the
        others); no gradient.
        """
        if log_assignment.ndim != 2 or min(log_assignment.shape) < 2:
            raise ValueError("log_assignment must be (N + 1, M + 1) with N, M >= 1, got "
                             f"{tuple(log_assignment.shape)}")
        scores = log_assignment[:-1, :-1].exp()
        n, m = scores.shape
        rows = torch.arange(n, device=scores.device)
        best_col = scores.argmax(dim=1)
        best_row = scores.argmax(dim=0)
        mutual = torch.zeros_like(scores, dtype=torch.bool)
        mutual[rows, best_col] = best_row[best_col] == rows
        passing = int((mutual & (scores >= self.tau_c)).sum())
        count = min(max(passing, self.min_correspondences), self.max_correspondences, n * m)
        # Scores lie in [0, 1]: adding 2 to the mutual pairs ranks all of them before any other entry.
        priority = scores + 2.0 * mutual.to(scores.dtype)
        order = priority.flatten().topk(count).indices
        idx_p, idx_q = order // m, order % m
        return idx_p, idx_q, scores[idx_p, idx_q]
