"""Training samples: raw pairs from a data source, augmented and turned into neighbour pyramids inside DataLoader
worker processes (the geometry is the expensive part of a CPU step, so it overlaps with the network).

Sample ``index`` fixes everything random about it (the simulator seed and the augmentation), so a data stream
is a pure function of the indices it is asked for.
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from flat_ros.data.augment import augmentation_for
from flat_ros.data.datasets import KittiOdometryDataset, PairsDirDataset, ThreeDMatchDataset
from flat_ros.data.simulator import simulate_pair
from flat_ros.geometry.preprocess import preprocess_cloud
from flat_ros.geometry.pyramid import build_pyramid

RawPair = dict[str, Any]
#: Training streams never collide with the seeds of the synthetic test sets, [TEST_SEED_START, TEST_SEED_END)
#: (tools/evaluate_weights.sh); a recipe may train below or above them.
TEST_SEED_START = 1_000_000
TEST_SEED_END = 1_500_000
#: When the simulator finds no pair for a sample's seed (a room too cramped for the overlap asked for, say), the
#: sample takes the seed this far above it, up to ``FALLBACK_TRIES`` times: far above every other seed range, so
#: the stream stays a pure function of the index and shares no seed with validation, selection or test sets.
FALLBACK_SEED_STRIDE = 1_000_000_000
FALLBACK_TRIES = 3
#: Data sources read from a directory (``data.data_dir``).
FILE_SOURCES = ("pairs", "3dmatch", "kitti")


class PreparedPairs(Dataset):
    """Pyramids of ``raw(index)`` pairs: cropped, voxelised and capped, then augmented (generator seeded by
    ``seed`` and the index) as GeoTransformer does, so augmentation acts on the points the network sees."""

    def __init__(self, raw: Callable[[int], RawPair], length: int, cfg: dict[str, Any], kind: str, augment: bool,
                 seed: int, max_rotation_deg: float = 180.0, max_yaw_deg: float = 0.0,
                 max_tilt_deg: float = 0.0) -> None:
        self.raw = raw
        self.length = int(length)
        self.cfg = cfg
        self.kind = kind
        self.augmentation = (augmentation_for(kind, max_rotation_deg, max_yaw_deg, max_tilt_deg) if augment
                             else None)
        self.seed = int(seed)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < self.length:
            raise IndexError(index)
        pair = self.raw(int(index))
        T = np.asarray(pair["T_target_source"], dtype=np.float64)
        pre = self.cfg["preprocessing"]
        crop = pre.get("range_crop")
        source, target = (preprocess_cloud(np.asarray(cloud), float(pre["voxel_size"]), int(pre["max_points"]),
                                           tuple(crop) if crop else None, seed=int(index))
                          for cloud in (pair["source"], pair["target"]))
        if self.augmentation is not None:
            rng = np.random.default_rng([self.seed, int(index)])
            source, target, T = self.augmentation(source, target, T, rng)
        pyramids = [build_pyramid(points, float(pre["voxel_size"]), int(pre["num_stages"]),
                                  float(pre["radius_factor"]), list(pre["neighbor_limits"]))
                    for points in (source, target)]
        return {"source": pyramids[0], "target": pyramids[1],
                "T_target_source": torch.as_tensor(T, dtype=torch.float32), "index": int(index),
                "id": str(pair.get("id", index)), "category": str(pair["category"])}


def _simulator(kind: str, start: int, overlap_range: tuple[float, float],
               **simulator_options: Any) -> Callable[[int], RawPair]:
    def raw(index: int) -> RawPair:
        seed = start + index
        for attempt in range(FALLBACK_TRIES + 1):
            try:
                pair = simulate_pair(kind, seed, overlap_range, **simulator_options)
                break
            except RuntimeError as error:
                if attempt == FALLBACK_TRIES:
                    raise RuntimeError(f"sample {index}: the simulator found no pair for its seed and "
                                       f"{FALLBACK_TRIES} fallback seeds ({error})") from error
                seed += FALLBACK_SEED_STRIDE
                warnings.warn(f"sample {index}: {error}; using seed {seed} instead", RuntimeWarning)
        return {"source": pair.source, "target": pair.target, "T_target_source": pair.T_target_source,
                "id": pair.id, "category": pair.category}
    return raw


#: ``data`` keys passed to :func:`simulate_pair` as they are (outdoor realism: ``sensor``, ``clutter``, ...).
REALISM_KEYS = ("sensor", "clutter", "height_jitter_m", "pitch_jitter_deg")


def _simulator_options(data: dict[str, Any]) -> dict[str, Any]:
    """Keyword options of :func:`simulate_pair` set by the ``data`` section: ``separation_range_m`` [lo, hi], how
    far apart the two outdoor scans are (the KITTI protocol pairs scans at least 10 m apart), and the outdoor
    realism keys of ``REALISM_KEYS`` (see ``flat_ros.data.simulator.OutdoorRealism``)."""
    options = {key: data[key] for key in REALISM_KEYS if data.get(key) is not None}
    separation = data.get("separation_range_m")
    if separation is not None:
        if len(separation) != 2:
            raise ValueError(f"data.separation_range_m must be [lo, hi] in metres, got {separation!r}")
        options["separation_range_m"] = (float(separation[0]), float(separation[1]))
    if options and data["kind"] != "outdoor":
        raise ValueError(f"data.{', data.'.join(options)} apply to outdoor simulator pairs only; remove them for "
                         f"kind '{data['kind']}'")
    return options


def _from_dataset(dataset: Dataset) -> Callable[[int], RawPair]:
    return lambda index: dataset[index % len(dataset)]


def _mixed(files: Callable[[int], RawPair], simulator: Callable[[int], RawPair],
           sim_ratio: float) -> Callable[[int], RawPair]:
    """A stream in which a ``sim_ratio`` share of the samples are simulator pairs, spread evenly: sample k is the
    simulator's when floor((k + 1) r) > floor(k r). Each part keeps its own consecutive numbering, so the file
    pairs cycle in order and the simulator seeds run on from ``train_seed_start``."""
    def raw(index: int) -> RawPair:
        simulated_before = math.floor(index * sim_ratio)
        if math.floor((index + 1) * sim_ratio) > simulated_before:
            return simulator(simulated_before)
        return files(index - simulated_before)
    return raw


def _sim_ratio(data: dict[str, Any]) -> float:
    """``data.sim_ratio``: the share of simulator pairs mixed into a file source (0: none, the default)."""
    ratio = float(data.get("sim_ratio", 0.0))
    if not 0.0 <= ratio < 1.0:
        raise ValueError(f"data.sim_ratio must be in [0, 1), got {ratio} (1 would be data.source: simulator)")
    if ratio and data["source"] == "simulator":
        raise ValueError("data.sim_ratio mixes simulator pairs into a file source; the source is the simulator")
    return ratio


def build_pair_dataset(cfg: dict[str, Any], train_cfg: dict[str, Any], split: str) -> PreparedPairs:
    """The train or val stream described by the ``data`` section of a training config."""
    data = train_cfg["data"]
    kind = data["kind"]
    train = split == "train"
    steps = int(train_cfg["optim"]["epochs"]) * int(train_cfg["optim"]["steps_per_epoch"])
    source = data["source"]
    sim_ratio = _sim_ratio(data)
    if source == "simulator" or (train and sim_ratio):
        start = int(data["train_seed_start"] if train else data["val_seed_start"])
        end = start + steps * 8   # up to 8 ranks, each on its own seeds
        if train and start < TEST_SEED_END and end > TEST_SEED_START:
            raise ValueError(f"training seeds [{start}, {end}) would reach the synthetic test seeds "
                             f"[{TEST_SEED_START}, {TEST_SEED_END})")
        simulator = _simulator(kind, start, tuple(data["overlap_range"]), **_simulator_options(data))
    if source == "simulator":
        raw = simulator
        length = steps * 64 if train else int(data["val_pairs"])
    else:
        if source not in FILE_SOURCES:
            raise ValueError(f"unknown data source '{source}' (simulator, pairs, 3dmatch, kitti)")
        if not data.get("data_dir"):
            raise ValueError(f"data.source '{source}' reads files: set data.data_dir in the training config")
        root = Path(data["data_dir"])
        if source == "pairs":
            dataset: Dataset = PairsDirDataset(root / split)
        elif source == "3dmatch":
            dataset = ThreeDMatchDataset(root, split, data["metadata"][split], trusted=bool(data.get("trusted")))
        else:
            dataset = KittiOdometryDataset(root, split)
        raw = _from_dataset(dataset)
        if train and sim_ratio:
            raw = _mixed(raw, simulator, sim_ratio)
        length = steps * 64 if train else min(len(dataset), int(data["val_pairs"]))
    return PreparedPairs(raw, length, cfg, kind, augment=train and bool(data.get("augment", True)),
                         seed=int(train_cfg["seed"]),
                         max_rotation_deg=float(data.get("augment_max_rotation_deg", 180.0)),
                         max_yaw_deg=float(data.get("augment_yaw_deg", 0.0)),
                         max_tilt_deg=float(data.get("augment_tilt_deg", 0.0)))


def to_device(sample: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """A copy of a prepared sample with its tensors on ``device``."""
    return {**sample, "source": sample["source"].to(device), "target": sample["target"].to(device),
            "T_target_source": sample["T_target_source"].to(device)}
