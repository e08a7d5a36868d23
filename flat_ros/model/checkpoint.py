"""Versioned weight files: safetensors tensors plus the configuration they were trained with.

The file's metadata holds ``format`` (always ``flat_ros.weights``), ``version``, the architecture sections of the
preset as JSON and free-form training provenance. Loading never unpickles anything.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from safetensors import safe_open

FORMAT = "flat_ros.weights"
VERSION = 1
#: Sections whose values change the network's tensors or their meaning; weights are bound to them.
ARCHITECTURE_SECTIONS = ("preprocessing", "backbone", "transformer", "cross_geometry", "coarse_matching", "patches")
#: Keys inside those sections that may differ at inference without invalidating the weights.
RUNTIME_KEYS = {"preprocessing": ("max_points", "min_points", "range_crop"),
                "coarse_matching": ("tau_c", "max_correspondences", "min_correspondences", "sinkhorn_iterations")}
#: Longest JSON header a safetensors file may declare (the safetensors library's own limit, 100 MB).
_MAX_HEADER_BYTES = 100_000_000


class CheckpointError(ValueError):
    """A weights file that cannot be used; the message names the file and the problem."""


def architecture(cfg: dict[str, Any]) -> dict[str, Any]:
    """The part of a preset that weights depend on (runtime-only keys removed)."""
    out = {}
    for section in ARCHITECTURE_SECTIONS:
        values = dict(cfg[section])
        for key in RUNTIME_KEYS.get(section, ()):
            values.pop(key, None)
        out[section] = values
    return out


def save_weights(path: str | Path, model: torch.nn.Module, cfg: dict[str, Any],
                 provenance: dict[str, Any] | None = None) -> None:
    """Write the model's parameters and buffers with the architecture config and provenance."""
    tensors = {name: t.detach().to("cpu").contiguous() for name, t in model.state_dict().items()}
    metadata = {"format": FORMAT, "version": str(VERSION), "preset": str(cfg.get("preset", "")),
                "architecture": json.dumps(architecture(cfg), sort_keys=True),
                "provenance": json.dumps(provenance or {}, sort_keys=True)}
    save_file(tensors, str(path), metadata=metadata)


def _truncation(path: Path) -> str | None:
    """How ``path`` falls short of the size its safetensors header declares, or None when it does not.

    The layout is an 8-byte little-endian header length, the JSON header, then the tensor bytes whose extent the
    header's ``data_offsets`` give. A length beyond _MAX_HEADER_BYTES or a header that is not such JSON means the
    file is not safetensors at all (None: the caller reports that instead).
    """
    size = path.stat().st_size
    with open(path, "rb") as handle:
        prefix = handle.read(8)
        if len(prefix) < 8:
            return f"it holds {size} bytes, less than the 8-byte header length"
        header_bytes = int.from_bytes(prefix, "little")
        if header_bytes > _MAX_HEADER_BYTES:
            return None
        if 8 + header_bytes > size:
            return f"its header declares {header_bytes} bytes, the file holds {size - 8} after the length"
        try:
            header = json.loads(handle.read(header_bytes))
            ends = [int(entry["data_offsets"][1]) for key, entry in header.items() if key != "__metadata__"]
        except (ValueError, TypeError, KeyError, IndexError, AttributeError):
            return None
    expected = 8 + header_bytes + max(ends, default=0)
    return f"it holds {size} bytes, its header declares {expected}" if size < expected else None


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The decoded metadata of a weights file (raises CheckpointError when unreadable)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"weights file {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as handle:
            raw = handle.metadata() or {}
    except (SafetensorError, OSError, ValueError) as error:
        short = _truncation(path)
        if short:
            raise CheckpointError(f"weights file {path} is truncated: {short}") from error
        raise CheckpointError(f"weights file {path} is not a readable safetensors file ({error})") from error
    if raw.get("format") != FORMAT:
        raise CheckpointError(f"weights file {path} is not a flat_ros weights file (format={raw.get('format')!r})")
    if raw.get("version") != str(VERSION):
        raise CheckpointError(f"weights file {path} has version {raw.get('version')}, this flat_ros reads {VERSION}")
    try:
        architecture_cfg = json.loads(raw["architecture"])
        provenance = json.loads(raw.get("provenance", "{}"))
    except KeyError as error:
        raise CheckpointError(f"weights file {path} has no architecture metadata") from error
    except json.JSONDecodeError as error:
        raise CheckpointError(f"weights file {path} has metadata that is not valid JSON ({error})") from error
    if not isinstance(architecture_cfg, dict):
        raise CheckpointError(f"weights file {path}: its architecture metadata is not a JSON object")
    return {"preset": raw.get("preset", ""), "architecture": with_implied_keys(architecture_cfg),
            "provenance": provenance}


def with_implied_keys(arch: dict[str, Any]) -> dict[str, Any]:
    """``arch`` with the architecture keys added after a file was written set to the behaviour that file was
    trained with, so weights from an earlier flat_ros still load under a preset that states that behaviour.

    ``cross_geometry.angle_neighbors``: before the key existed the cross angles ran over all ``num_neighbors``.
    """
    cross = arch.get("cross_geometry")
    if isinstance(cross, dict) and "angle_neighbors" not in cross and "num_neighbors" in cross:
        arch = {**arch, "cross_geometry": {**cross, "angle_neighbors": cross["num_neighbors"]}}
    return arch


def load_weights(path: str | Path, model: torch.nn.Module, cfg: dict[str, Any]) -> dict[str, Any]:
    """Load weights into ``model`` after checking they were trained with the same architecture; returns metadata."""
    meta = read_metadata(path)
    expected = architecture(cfg)
    diffs = [f"{section}.{key}: file {meta['architecture'].get(section, {}).get(key)!r} != preset {value!r}"
             for section, values in expected.items() for key, value in values.items()
             if meta["architecture"].get(section, {}).get(key) != value]
    if diffs:
        raise CheckpointError(f"weights file {path} was trained with a different configuration: " + "; ".join(diffs))
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"weights file {path} is truncated or corrupt ({error})") from error
    own = model.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    shape_errors = [f"{k}: file {tuple(v.shape)} != model {tuple(own[k].shape)}" for k, v in tensors.items()
                    if k in own and own[k].shape != v.shape]
    if missing or unexpected or shape_errors:
        raise CheckpointError(f"weights file {path} does not match the model: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}, shapes {shape_errors[:5]}")
    model.load_state_dict(tensors, strict=True)
    return meta
