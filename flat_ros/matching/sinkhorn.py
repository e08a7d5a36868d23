"""Sinkhorn optimal transport with a learnable dustbin (SuperGlue / GeoTransformer style), in log space.

Both the coarse (superpoint) and the fine (patch) matching solve the same partial assignment problem: a score
matrix (B, N, M) is padded with one dustbin row and one dustbin column holding a single learnable score, and
Sinkhorn iterations turn it into a log assignment (B, N + 1, M + 1).

Marginals, for a batch element with n valid rows and m valid columns (masks below):

* every valid real row carries mass 1 and the dustbin row carries mass m;
* every valid real column carries mass 1 and the dustbin column carries mass n.

Both sides therefore carry n + m in total. The iterations run on marginals divided by n + m (a probability
problem), and the returned log assignment is shifted back by log(n + m), so that in ``exp(output)`` every valid
real row sums to 1 over all M + 1 columns and every valid real column sums to 1 over all N + 1 rows. Each
iteration ends with the column update, so the column sums are exact and the row sums converge with the number of
iterations. A row that resembles no column sends its mass to the dustbin column.

Two equivalent iteration schemes compute the potentials: the log domain (logsumexp, stable for any scores) and
the scaling domain (the kernel exp(scores) is formed once and every iteration is a product and a sum, three to
five times faster on a CPU); the scaling scheme is used when the dynamic range of the scores cannot overflow it, with
the log domain as the fallback.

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
#: Scaling iterations are used when the valid scores span at most this range: the potentials then stay within
#: about exp(+-(range + log(N + M))), far inside float32.
SCALING_MAX_RANGE = 30.0


def _full_mask(mask: torch.Tensor | None, shape: tuple[int, int], device: torch.device, name: str) -> torch.Tensor:
    """Return a (B, L) bool mask, all True when ``mask`` is None; raise ValueError on a wrong shape."""
    if mask is None:
        return torch.ones(shape, dtype=torch.bool, device=device)
    if tuple(mask.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(mask.shape)}")
    return mask.to(device=device, dtype=torch.bool)


def log_optimal_transport(scores: torch.Tensor, dustbin: torch.Tensor, num_iterations: int,
                          row_mask: torch.Tensor | None = None, col_mask: torch.Tensor | None = None,
                          method: str = "auto") -> torch.Tensor:
    """Log assignment (B, N + 1, M + 1) of the dustbin-padded problem for ``scores`` (B, N, M).

    ``dustbin`` is a scalar tensor (the score of every dustbin entry); ``row_mask`` (B, N) and ``col_mask`` (B, M)
    flag the valid rows and columns (None = all valid). Differentiable with respect to ``scores`` and ``dustbin``.
    The marginals are described in the module docstring. ``method`` 'log' forces the log-domain iterations;
    'auto' uses the equivalent, several times faster scaling iterations whenever the scores' dynamic range
    keeps them free of overflow (see ``SCALING_MAX_RANGE``), and the log domain otherwise.
    """
    if scores.ndim != 3:
        raise ValueError(f"scores must have shape (B, N, M), got {tuple(scores.shape)}")
    if num_iterations < 1:
        raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
    if method not in ("auto", "log"):
        raise ValueError(f"method must be 'auto' or 'log', got '{method}'")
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
    if batch == 0:
        return couplings

    n_valid = rows.sum(dim=1).to(dtype)
    m_valid = cols.sum(dim=1).to(dtype)
    log_total = torch.log((n_valid + m_valid).clamp(min=1.0))
    log_mu = _log_marginal(rows, m_valid, log_total)
    log_nu = _log_marginal(cols, n_valid, log_total)

    potentials = None
    if method == "auto" and _dynamic_range(couplings, valid) <= SCALING_MAX_RANGE:
        potentials = _scaling_potentials(couplings, valid, valid_rows, valid_cols, log_mu, log_nu, num_iterations)
    if potentials is None:
        potentials = _log_potentials(couplings, log_mu, log_nu, num_iterations)
    log_u, log_v = potentials
    log_assignment = couplings + log_u[:, :, None] + log_v[:, None, :] + log_total[:, None, None]
    return log_assignment.masked_fill(~valid, LOG_ZERO)


def _dynamic_range(couplings: torch.Tensor, valid: torch.Tensor) -> float:
    """Largest (max - min) of the valid couplings over the batch elements."""
    detached = couplings.detach()
    highest = detached.masked_fill(~valid, float("-inf")).amax(dim=(1, 2))
    lowest = detached.masked_fill(~valid, float("inf")).amin(dim=(1, 2))
    return float((highest - lowest).max())


def _log_potentials(couplings: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                    num_iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-domain Sinkhorn: row and column log potentials (B, N + 1), (B, M + 1); stable for any scores."""
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(num_iterations):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return u, v


def _scaling_potentials(couplings: torch.Tensor, valid: torch.Tensor, valid_rows: torch.Tensor,
                        valid_cols: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                        num_iterations: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The same iterations in the scaling (exp) domain: one exp, then only products and sums.

    Returns the log potentials, or None when a potential of a row or column with mass under- or overflowed (the
    caller then falls back to the log domain). Padded rows and columns, and a dustbin without mass, get potential
    0 through guarded divisions, so no NaN reaches the gradient.
    """
    offset = couplings.masked_fill(~valid, float("-inf")).amax(dim=(1, 2), keepdim=True)
    kernel = (couplings - offset).exp()
    mu, nu = log_mu.exp(), log_nu.exp()
    # a dustbin whose marginal is 0 (the other side of that batch element has no valid entry: an empty patch) is
    # treated like padding, as the log domain treats it, instead of failing the positivity check below
    rows_with_mass, cols_with_mass = valid_rows & (mu > 0), valid_cols & (nu > 0)
    one = torch.ones((), dtype=kernel.dtype, device=kernel.device)
    v = cols_with_mass.to(kernel.dtype)
    # both sums as (1 x L) @ (L x L') batched products, the row sums through a contiguous transposed copy: on a
    # CPU that is about twice as fast as broadcasting products and sums (and forms no (B, N, M) temporary)
    kernel_t = kernel.transpose(1, 2).contiguous()
    for _ in range(num_iterations):
        u = mu / torch.where(rows_with_mass, torch.bmm(v[:, None, :], kernel_t)[:, 0], one)
        v = nu / torch.where(cols_with_mass, torch.bmm(u[:, None, :], kernel)[:, 0], one)
    tiny = torch.finfo(kernel.dtype).tiny
    if not (bool(torch.isfinite(u).all()) and bool(torch.isfinite(v).all())
            and bool((u[rows_with_mass] > tiny).all()) and bool((v[cols_with_mass] > tiny).all())):
        return None
    log_u = torch.where(rows_with_mass, u.clamp(min=tiny).log(), torch.full_like(u, LOG_ZERO)) - offset[:, :, 0]
    log_v = torch.where(cols_with_mass, v.clamp(min=tiny).log(), torch.full_like(v, LOG_ZERO))
    return log_u, log_v


def _log_marginal(mask: torch.Tensor, dustbin_mass: torch.Tensor, log_total: torch.Tensor) -> torch.Tensor:
    """Log of the normalised marginal: 1 per valid entry, ``dustbin_mass`` for the dustbin, 0 for padding."""
    real = torch.where(mask, torch.zeros_like(mask, dtype=log_total.dtype),
                       torch.full_like(mask, LOG_ZERO, dtype=log_total.dtype))
    bin_mass = torch.where(dustbin_mass > 0, torch.log(dustbin_mass.clamp(min=1.0)),
                           torch.full_like(dustbin_mass, LOG_ZERO))
    return torch.cat([real, bin_mass[:, None]], dim=1) - log_total[:, None]


class DustbinSinkhorn(nn.Module):
    """Dustbin optimal transport with one learnable dustbin score (see the module docstring for the marginals)."""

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
