"""Speed of the 1-D embedding lookup's running maximum (``SinusoidLookup.max_over``), inference and training.

The cross-angle term of FLAT takes, for every pair (i, j) of superpoints and both directions, a per-channel maximum
over k_a = 10 lookups; GeoTransformer's self-attention angles do the same over 3. This script times, on random
values of the size of the real indoor pair (``--entries`` 140 007 = 339 x 413, ``--slots`` 10, width 16, a
512-node table, float32) and in the same process:

* inference (no autograd): ``max_over`` (nearest node of an 8x finer table) against the interpolated running
  maximum in chunks (the baseline: gather, interpolate, maximum per slice; the forward of the training path);
* training (forward + backward into the Linear weights and sigma): ``max_over`` against autograd through the
  stacked interpolated slots (the baseline, which materialises k x entries x width);

and checks that each pair of results agrees (inference within the documented bound, training gradients to float32
round-off: 1e-2 relative at most). Prints medians in milliseconds and the ratios baseline / ours.

Run: ``.venv/bin/python benchmarks/bench_lookup.py [--entries 140007] [--slots 10] [--repeats 7] [--threads 1]``
"""
from __future__ import annotations

import argparse
from typing import Callable

import torch

from flat_ros.model.embedding import SinusoidLookup, _InterpolatedMax
from flat_ros.utils.timing import median_wall_ms


def interpolated_slots(lookup: SinusoidLookup, u: torch.Tensor) -> torch.Tensor:
    """(k, entries, width) interpolated table values of every slot, differentiable (the baseline's building block)."""
    packed, lo, step = lookup._table(u)
    pos = (u - lo) / step
    node = pos.detach().floor().clamp(0, lookup.table_size - 2).long()
    weight = pos - node.to(pos.dtype)
    width = packed.shape[1] // 2
    return torch.stack([torch.addcmul(packed[node[k], :width], packed[node[k], width:], weight[k, :, None])
                        for k in range(u.shape[0])])


def interpolated_running_max(lookup: SinusoidLookup, u: torch.Tensor) -> torch.Tensor:
    """The exact interpolated running maximum (what training computes), without autograd."""
    packed, lo, step = lookup._table(u)
    return _InterpolatedMax.apply(packed, u, lo, step, lookup.table_size)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--entries", type=int, default=339 * 413)
    parser.add_argument("--slots", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    lookup = SinusoidLookup(128, 16, 512)
    angles = torch.rand(args.slots, args.entries) * 180.0
    upstream = torch.randn(args.entries, 16)
    sigma = torch.tensor(15.0, requires_grad=True)

    with torch.no_grad():
        ours_inference = lookup.max_over(angles / 15.0)
        baseline_inference = interpolated_running_max(lookup, angles / 15.0)
        rows = lookup.direct(torch.linspace(float(angles.min()) / 15.0, float(angles.max()) / 15.0, 512))
    bound = float((rows[1:] - rows[:-1]).abs().max()) / 16
    inference_error = float((ours_inference - baseline_inference).abs().max())

    def train(evaluate: Callable[[torch.Tensor], torch.Tensor]) -> tuple[torch.Tensor, ...]:
        lookup.zero_grad()
        sigma.grad = None
        (evaluate(angles / sigma) * upstream).sum().backward()
        return sigma.grad.clone(), lookup.linear.weight.grad.clone()

    ours_grads = train(lookup.max_over)
    baseline_grads = train(lambda u: interpolated_slots(lookup, u).amax(dim=0))
    gradient_error = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(ours_grads, baseline_grads))

    with torch.no_grad():
        inference = (median_wall_ms(lambda: lookup.max_over(angles / 15.0), args.repeats),
                     median_wall_ms(lambda: interpolated_running_max(lookup, angles / 15.0), args.repeats))
    training = (median_wall_ms(lambda: train(lookup.max_over), args.repeats),
                median_wall_ms(lambda: train(lambda u: interpolated_slots(lookup, u).amax(dim=0)), args.repeats))

    print(f"max over {args.slots} slots of {args.entries} entries, width 16, table 512, {args.threads} thread(s), "
          f"median of {args.repeats}")
    print(f"{'case':44s} {'ours ms':>9s} {'baseline ms':>12s} {'ratio':>7s}")
    print(f"{'inference (baseline: interpolated, chunked)':44s} {inference[0]:9.1f} {inference[1]:12.1f} "
          f"{inference[1] / inference[0]:7.2f}")
    print(f"{'training fwd + bwd (baseline: autograd)':44s} {training[0]:9.1f} {training[1]:12.1f} "
          f"{training[1] / training[0]:7.2f}")
    print(f"inference max |difference| {inference_error:.2e} (bound {bound:.2e}); training gradients max relative "
          f"difference {gradient_error:.1e}")
    # float32 sums of millions of terms in another order: up to ~1e-3 relative on sigma's gradient (in float64 the
    # two agree to 1e-15; test/test_transformer.py checks that)
    if inference_error > bound + 1e-6 or gradient_error > 1e-2:
        print("MISMATCH: the fast paths disagree with their baselines")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
