"""Sinusoidal embeddings of scalars and a memory-light, differentiable lookup for ``Linear(sinusoid(x / sigma))``.

The geometric embeddings of GeoTransformer and FLAT apply a linear map to the sinusoidal embedding (Vaswani et al.
2017) of a scalar (a distance, an angle, a transport score) and then take a maximum over k neighbours. Done
literally this builds an N x M x k x width tensor (0.5 GB at N = 400 for the self-attention alone). But
``u -> Linear(sinusoid(u))`` is a function of ONE variable, so :class:`SinusoidLookup` tabulates it on a grid of
``u = x / sigma`` and interpolates linearly: the table is rebuilt at every call from the current Linear weights
(gradient reaches them through the table rows) and the interpolation weights depend on ``x / sigma`` (gradient
reaches a learnable sigma through the slope of the interpolant). :meth:`SinusoidLookup.max_over` aggregates the
maximum over k in a running maximum, one (rows, width) slice at a time, in row chunks that stay in cache, so the
k-fold tensor never exists. Without autograd it reads a finer copy of the same interpolant at the nearest node,
which saves the interpolation arithmetic (see :meth:`SinusoidLookup.max_over`).
"""
from __future__ import annotations

import math
from typing import Any, Iterator

import torch
from torch import nn

# Entries of the (k, entries) input processed per step of the running maximum: small enough that a chunk's
# (rows, width) slices stay in the CPU cache, large enough that the Python loop overhead is negligible.
_CHUNK_ROWS = 16384
# Inference reads the interpolant at the nearest of this many nodes per table interval (8 x 512 float32 rows of
# width 16: 256 kB, cache-resident): within 1/16 of one interval's change of the interpolated value.
_REFINEMENT = 8


def sinusoidal_embedding(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Vaswani's sinusoidal embedding of every scalar in ``x``: shape ``x.shape + (dim,)``.

    Channel 2i is ``sin(x * w_i)`` and channel 2i+1 is ``cos(x * w_i)`` with ``w_i = 10000^(-2i / dim)``.
    """
    if dim < 2 or dim % 2:
        raise ValueError(f"sinusoidal embedding width must be an even number >= 2, got {dim}")
    freqs = torch.exp(torch.arange(0, dim, 2, device=x.device, dtype=x.dtype) * (-math.log(10000.0) / dim))
    angles = x.unsqueeze(-1) * freqs
    return torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)


class SinusoidLookup(nn.Module):
    """``u -> Linear(sinusoid(u))`` evaluated through a linearly interpolated table over the range of ``u``.

    The grid spans [min u, max u] of the values of the call (detached), with ``table_size`` nodes; the
    interpolation error is below ``(grid step)^2 / 8`` times the second derivative of the function, i.e. below
    1e-3 of its amplitude for the ranges met in FLAT (u up to about 50 with 512 nodes).
    """

    def __init__(self, sinusoid_dim: int, out_dim: int, table_size: int) -> None:
        super().__init__()
        if table_size < 2:
            raise ValueError(f"embedding_table_size must be >= 2, got {table_size}")
        if sinusoid_dim < 2 or sinusoid_dim % 2:
            raise ValueError(f"sinusoidal embedding width must be an even number >= 2, got {sinusoid_dim}")
        self.sinusoid_dim = int(sinusoid_dim)
        self.table_size = int(table_size)
        self.linear = nn.Linear(self.sinusoid_dim, int(out_dim))

    def direct(self, u: torch.Tensor) -> torch.Tensor:
        """The exact function ``Linear(sinusoid(u))`` (materialises ``u.shape + (sinusoid_dim,)``: reference only)."""
        return self.linear(sinusoidal_embedding(u, self.sinusoid_dim))

    def _table(self, u: torch.Tensor) -> tuple[torch.Tensor, float, float]:
        """Table rows packed with their forward differences, the grid origin and step covering the values of u."""
        with torch.no_grad():
            lo, hi = float(u.min()), float(u.max())
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError("embedding input contains NaN or infinite values")
        step = max(hi - lo, 1e-6) / (self.table_size - 1)
        grid = lo + step * torch.arange(self.table_size, device=u.device, dtype=u.dtype)
        rows = self.direct(grid)
        slopes = torch.cat([rows[1:] - rows[:-1], torch.zeros_like(rows[:1])], dim=0)
        return torch.cat([rows, slopes], dim=1), lo, step

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """``Linear(sinusoid(u))`` for every value of ``u``: shape ``u.shape + (out_dim,)``."""
        return self.max_over(u.unsqueeze(0))

    def max_over(self, u: torch.Tensor) -> torch.Tensor:
        """``max_k Linear(sinusoid(u[k]))`` per output channel, k the LEADING dim: shape ``u.shape[1:] + (out,)``.

        Slot-major input keeps every slot contiguous. The maximum is a running maximum over the k slices of each
        chunk of entries, ``row[a] + w * (row[a+1] - row[a])`` per slice; nothing of size ``k x entries x out_dim``
        is allocated. With autograd it is :class:`_InterpolatedMax`, whose backward sends each output's gradient to
        the winning slot's table rows and ``u`` (no graph per chunk and slot). Without autograd (inference) the
        interpolant is read at the nearest node of an 8x finer table in reused buffers
        (:meth:`_running_max_nearest`): 1.7x faster on CPU, and within 1/16 of a table interval's change of the
        interpolated values.
        """
        if u.dim() < 2 or u.shape[0] == 0 or u[0].numel() == 0:
            raise ValueError(f"max_over needs a leading non-empty k dimension and entries, got {tuple(u.shape)}")
        u = u.to(self.linear.weight.dtype)
        packed, lo, step = self._table(u)
        flat = u.reshape(u.shape[0], -1)
        if torch.is_grad_enabled() and (flat.requires_grad or packed.requires_grad):
            out = _InterpolatedMax.apply(packed, flat, lo, step, self.table_size)
        else:
            out = self._running_max_nearest(packed, flat, lo, step)
        return out.reshape(*u.shape[1:], out.shape[1])

    def _running_max_nearest(self, packed: torch.Tensor, u: torch.Tensor, lo: float, step: float) -> torch.Tensor:
        """The running maximum of :class:`_InterpolatedMax` without autograd, on the interpolant sampled at
        ``_REFINEMENT`` nodes per table interval and read at the nearest node: one gather and one maximum per slice
        instead of a gather, an interpolation and a maximum. Every value is within ``max |row[a+1] - row[a]| /
        (2 _REFINEMENT)`` of the interpolated one. Indices are computed per chunk and every intermediate lives in
        buffers reused across chunks and slots."""
        slots, entries = u.shape
        width = packed.shape[1] // 2
        table, fine_step = self._fine_table(packed, step)
        last = table.shape[0] - 1
        chunk = min(_CHUNK_ROWS, entries)
        out = packed.new_empty((entries, width))
        value = packed.new_empty((chunk, width))
        scaled = u.new_empty((slots, chunk))
        index = torch.empty((slots, chunk), dtype=torch.int64, device=u.device)
        for start in range(0, entries, chunk):
            stop = min(start + chunk, entries)
            count = stop - start
            pos = torch.sub(u[:, start:stop], lo, out=scaled[:, :count]).div_(fine_step).round_().clamp_(0, last)
            idx = index[:, :count]
            idx.copy_(pos)
            best = out[start:stop]
            torch.index_select(table, 0, idx[0], out=best)
            for slot in range(1, slots):
                torch.index_select(table, 0, idx[slot], out=value[:count])
                torch.maximum(best, value[:count], out=best)
        return out

    @staticmethod
    def _fine_table(packed: torch.Tensor, step: float) -> tuple[torch.Tensor, float]:
        """The interpolant of the packed table at ``_REFINEMENT`` equally spaced nodes per interval (and the last
        node), and the spacing of those nodes."""
        width = packed.shape[1] // 2
        frac = torch.arange(_REFINEMENT, device=packed.device, dtype=packed.dtype) / _REFINEMENT
        inner = packed[:-1, None, :width] + frac[None, :, None] * packed[:-1, None, width:]
        return torch.cat([inner.reshape(-1, width), packed[-1:, :width]], dim=0), step / _REFINEMENT


class _InterpolatedMax(torch.autograd.Function):
    """Per channel, the maximum over the k slots of the linearly interpolated table, with a hand-written backward.

    Autograd through a chunked running maximum records one gather, interpolation, maximum and slice per chunk and
    slot, and its backward fills a full-size zero gradient for every slice: most of a CPU training step. Here the
    forward runs without a graph; the backward recomputes each slot's values chunk by chunk (bitwise the same as
    the forward's) and sends each output's gradient to the first slot that attains the maximum, which is the
    derivative of the maximum wherever it is unique: to the two table rows it interpolated (the packed ``row[a]``
    and ``slope[a] = row[a+1] - row[a]``, with weights 1 and w) and to its ``u`` through the slope.
    """

    @staticmethod
    def forward(ctx: Any, packed: torch.Tensor, u: torch.Tensor, lo: float, step: float, table_size: int
                ) -> torch.Tensor:
        pos = (u.detach() - lo) / step
        index = pos.floor().clamp_(0, table_size - 2).long()
        weight = pos - index.to(pos.dtype)
        table = packed.detach()
        out = table.new_empty((index.shape[1], table.shape[1] // 2))
        for start, stop, slot, _, value in _slot_values(table, index, weight):
            best = out[start:stop]
            if slot == 0:
                best.copy_(value)
            else:
                torch.maximum(best, value, out=best)
        ctx.save_for_backward(table, index, weight, out.clone())   # callers may add to ``out`` in place
        ctx.step = step
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        table, index, weight, out = ctx.saved_tensors
        width = table.shape[1] // 2
        grad_rows, grad_slopes = torch.zeros_like(table[:, :width]), torch.zeros_like(table[:, :width])
        grad_u = torch.zeros_like(weight) if ctx.needs_input_grad[1] else None
        claimed = torch.empty(out[:_CHUNK_ROWS].shape, dtype=torch.bool, device=out.device)
        for start, stop, slot, rows, value in _slot_values(table, index, weight):
            taken = claimed[:stop - start]
            if slot == 0:
                taken.zero_()
            wins = (value == out[start:stop]).logical_and_(taken.logical_not())
            taken.logical_or_(wins)
            share = grad[start:stop] * wins
            nodes, w = index[slot, start:stop], weight[slot, start:stop, None]
            grad_rows.index_add_(0, nodes, share)
            grad_slopes.index_add_(0, nodes, share * w)
            if grad_u is not None:
                grad_u[slot, start:stop] = (share * rows[:, width:]).sum(dim=1) / ctx.step
        grad_table = torch.cat([grad_rows, grad_slopes], dim=1) if ctx.needs_input_grad[0] else None
        return grad_table, grad_u, None, None, None


def _slot_values(table: torch.Tensor, index: torch.Tensor, weight: torch.Tensor
                 ) -> Iterator[tuple[int, int, int, torch.Tensor, torch.Tensor]]:
    """(start, stop, slot, packed table rows, interpolated values (stop - start, width)) chunk by chunk, slots in
    order within a chunk: the one traversal that the forward and the backward of :class:`_InterpolatedMax` share."""
    width = table.shape[1] // 2
    slots, entries = index.shape
    for start in range(0, entries, _CHUNK_ROWS):
        stop = min(start + _CHUNK_ROWS, entries)
        for slot in range(slots):
            rows = torch.index_select(table, 0, index[slot, start:stop])
            yield (start, stop, slot, rows,
                   torch.addcmul(rows[:, :width], rows[:, width:], weight[slot, start:stop, None]))
