"""The simulator stream of training: a seed without a pair falls back to a distant, fixed seed, never crashes."""
from __future__ import annotations

import numpy as np
import pytest

from flat_ros.training import samples

RANGE = (0.3, 0.9)


def test_a_seed_without_a_pair_falls_back_to_a_distant_fixed_seed(monkeypatch):
    real = samples.simulate_pair
    asked = []

    def no_pair_below_the_stride(kind, seed, overlap_range):
        asked.append(seed)
        if seed < samples.FALLBACK_SEED_STRIDE:
            raise RuntimeError("no pair with overlap in range")
        return real(kind, seed, overlap_range)

    monkeypatch.setattr(samples, "simulate_pair", no_pair_below_the_stride)
    raw = samples._simulator("indoor", 0, RANGE)
    with pytest.warns(RuntimeWarning, match="sample 3: no pair with overlap in range; using seed 1000000003"):
        pair = raw(3)
    assert asked == [3, samples.FALLBACK_SEED_STRIDE + 3]
    expected = real("indoor", samples.FALLBACK_SEED_STRIDE + 3, RANGE)
    np.testing.assert_array_equal(pair["source"], expected.source)
    np.testing.assert_array_equal(pair["T_target_source"], expected.T_target_source)


def test_the_stream_gives_up_with_a_clear_error_after_the_fallbacks(monkeypatch):
    asked = []

    def never(kind, seed, overlap_range):
        asked.append(seed)
        raise RuntimeError("no pair with overlap in range")

    monkeypatch.setattr(samples, "simulate_pair", never)
    with pytest.raises(RuntimeError, match="sample 0: .* and 3 fallback seeds"), pytest.warns(RuntimeWarning):
        samples._simulator("indoor", 5, RANGE)(0)
    assert asked == [5 + k * samples.FALLBACK_SEED_STRIDE for k in range(samples.FALLBACK_TRIES + 1)]
