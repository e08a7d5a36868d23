"""Log-domain Sinkhorn optimal transport with a learnable dustbin (SuperGlue / GeoTransformer style).

Both the coarse (superpoint) and the fine (patch) matching solve the same partial assignment problem: a score
matrix (B, N, M) is padded with one dustbin row and one dustbin column holding a single learnable score, and
Sinkhorn iterations in the log domain turn it into a log assignment (B, N + 1, M + 1).

Marginals, for a batch element with n valid rows and m valid columns (masks below):

* every valid real row carries mass 1 and the dustbin row carries mass m;
* every valid real column carries mass 1 and the dustbin column carries mass n.

Both sides therefore carry n + m in total. The iterations run on marginals divided by n + m (a probability
problem), and the returned log assignment is shifted back by log(n + m), so that in ``exp(output)`` every valid
real row sums to 1 over all M + 1 columns and every valid real column sums to 1 over all N + 1 rows. Each
iteration ends with the column update, so the column sums are exact and the row sums converge with the number of
iterations. A row that resembles no column sends its mass to the dustbin column.

Padded (invalid) rows and columns carry no mass: their scores never enter a valid row or column and their entries
in the output are ``LOG_ZERO``. ``LOG_ZERO`` is a large negative *finite* number, so that ``exp`` gives exactly 0
and ``0 * log`` in a loss gives 0 instead of NaN.
"""
from __future__ import annotations

import math

import torch
from torch import nn

#: Log of "no mass": exp(LOG_ZERO) is exactly 0 in float32/float64, but it stays finite (no inf - inf = NaN).
LOG_ZERO = -1e4


def _full_mask(mask: torch.Tensor | None, shape: tuple[int, int], device: torch.device, name: str) -> torch.Tensor:
    """Return a (B, L) bool mask, all True when ``mask`` is None; raise ValueError on a wrong shape."""
    if mask is None:
        return torch.ones(shape, dtype=torch.bool, device=device)
    if tuple(mask.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(mask.shape)}")
    return mask.to(device=device, dtype=torch.bool)


def log_optimal_transport(scores: torch.Tensor, dustbin: torch.Tensor, num_iterations: int,
                          row_mask: torch.Tensor | None = None,
                          col_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Log assignment (B, N + 1, M + 1) of the dustbin-padded problem for ``scores`` (B, N, M).

    ``dustbin`` is a scalar tensor (the score of every dustbin entry); ``row_mask`` (B, N) and ``col_mask`` (B, M)
    flag the valid rows and columns (None = all valid). Differentiable with respect to ``scores`` and ``dustbin``.
    The marginals are described in the module docstring.
    """
    if scores.ndim != 3:
        raise ValueError(f"scores must have shape (B, N, M), got {tuple(scores.shape)}")
    if num_iterations < 1:
        raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
    if not torch.isfinite(scores).all():
        raise ValueError("scores contain NaN or infinite values")
    batch, n, m = scores.shape
    device, dtype = scores.device, scores.dtype
    rows = _full_mask(row_mask, (batch, n), device, "row_mask")
    cols = _full_mask(col_mask, (batch, m), device, "col_mask")

    bin_col = dustbin.to(dtype).expand(batch, n, 1)
    bin_row = dustbin.to(dtype).expand(batch, 1, m + 1)
    couplings = torch.cat([torch.cat([scores, bin_col], dim=2), bin_row], dim=1)
    valid_rows = torch.cat([rows, torch.ones(batch, 1, dtype=torch.bool, device=device)], dim=1)
    valid_cols = torch.cat([cols, torch.ones(batch, 1, dtype=torch.bool, device=device)], dim=1)
    valid = valid_rows[:, :, None] & valid_cols[:, None, :]
    couplings = couplings.masked_fill(~valid, LOG_ZERO)

    n_valid = rows.sum(dim=1).to(dtype)
    m_valid = cols.sum(dim=1).to(dtype)
    log_total = torch.log((n_valid + m_valid).clamp(min=1.0))
    log_mu = _log_marginal(rows, m_valid, log_total)
    log_nu = _log_marginal(cols, n_valid, log_total)

    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(num_iterations):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    log_assignment = couplings + u[:, :, None] + v[:, None, :] + log_total[:, None, None]
    return log_assignment.masked_fill(~valid, LOG_ZERO)


def _log_marginal(mask: torch.Tensor, dustbin_mass: torch.Tensor, log_total: torch.Tensor) -> torch.Tensor:
    """Log of the normalised marginal: 1 per valid entry, ``dustbin_mass`` for the dustbin, 0 for padding."""
    real = torch.where(mask, torch.zeros_like(mask, dtype=log_total.dtype),
                       torch.full_like(mask, LOG_ZERO, dtype=log_total.dtype))
    bin_mass = torch.where(dustbin_mass > 0, torch.log(dustbin_mass.clamp(min=1.0)),
                           torch.full_like(dustbin_mass, LOG_ZERO))
    return torch.cat([real, bin_mass[:, None]], dim=1) - log_total[:, None]


class DustbinSinkhorn(nn.Module):
    """Log-domain Sinkhorn with one learnable dustbin score (see the module docstring for the marginals)."""

    def __init__(self, num_iterations: int, dustbin_init: float) -> None:
        super().__init__()
        if num_iterations < 1:
            raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
        if not math.isfinite(dustbin_init):
            raise ValueError(f"dustbin_init must be finite, got {dustbin_init}")
        self.num_iterations = int(num_iterations)
        self.dustbin = nn.Parameter(torch.tensor(float(dustbin_init)))

    def forward(self, scores: torch.Tensor, row_mask: torch.Tensor | None = None,
                col_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Log assignment (B, N + 1, M + 1) for scores (B, N, M) with optional (B, N) / (B, M) validity masks."""
        return log_optimal_transport(scores, self.dustbin, self.num_iterations, row_mask, col_mask)
