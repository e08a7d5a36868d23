"""The simulator stream of training: a seed without a pair falls back to a distant, fixed seed, never crashes."""
from __future__ import annotations

import numpy as np
import pytest

from flat_ros.training import samples

RANGE = (0.3, 0.9)


def test_a_seed_without_a_pair_falls_back_to_a_distant_fixed_seed(monkeypatch):
    real = samples.simulate_pair
    asked = []

    def no_pair_below_the_stride(kind, seed, overlap_range, **options):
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


def never_a_pair(asked: list):
    """A simulator that finds no pair for any seed; it appends (seed, options) of each call to ``asked``."""
    def simulate(kind, seed, overlap_range, **options):
        asked.append((seed, options))
        raise RuntimeError("no pair with overlap in range")
    return simulate


def test_the_stream_gives_up_with_a_clear_error_after_the_fallbacks(monkeypatch):
    asked = []
    monkeypatch.setattr(samples, "simulate_pair", never_a_pair(asked))
    with pytest.raises(RuntimeError, match="sample 0: .* and 3 fallback seeds"), pytest.warns(RuntimeWarning):
        samples._simulator("indoor", 5, RANGE)(0)
    assert [seed for seed, _ in asked] == [5 + k * samples.FALLBACK_SEED_STRIDE
                                           for k in range(samples.FALLBACK_TRIES + 1)]


def _outdoor_cfg(**data):
    return {"seed": 0, "optim": {"epochs": 1, "steps_per_epoch": 2},
            "data": {"source": "simulator", "kind": "outdoor", "train_seed_start": 0, "val_seed_start": 500000,
                     "val_pairs": 2, "overlap_range": [0.1, 0.95], "augment": False, **data}}


def test_the_configured_scan_separation_reaches_the_simulator(monkeypatch):
    asked = []
    monkeypatch.setattr(samples, "simulate_pair", never_a_pair(asked))
    stream = samples.build_pair_dataset({}, _outdoor_cfg(separation_range_m=[10, 20]), "train")
    with pytest.raises(RuntimeError), pytest.warns(RuntimeWarning):
        stream.raw(0)
    assert asked[0][1] == {"separation_range_m": (10.0, 20.0)}


def test_a_simulated_training_pair_is_as_far_apart_as_configured():
    raw = samples._simulator("outdoor", 0, (0.1, 0.95), **samples._simulator_options(
        {"kind": "outdoor", "separation_range_m": [10, 15]}))
    distance = np.linalg.norm(np.asarray(raw(0)["T_target_source"])[:3, 3])
    assert 10.0 <= distance <= 15.0


def test_a_scan_separation_for_indoor_pairs_is_refused():
    cfg = _outdoor_cfg(separation_range_m=[10, 20])
    cfg["data"]["kind"] = "indoor"
    with pytest.raises(ValueError, match="outdoor simulator pairs only"):
        samples.build_pair_dataset({}, cfg, "train")
