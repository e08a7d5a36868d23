"""Reader for the pairs format of DATA.md: a directory with pairs.json naming cloud files and their ground truth.

Every entry is validated when the directory is read (unique id, category, existing cloud files with a supported
extension, a finite rigid 4x4 ``T_target_source``), so that a bad directory fails at once with a message naming the
entry and the problem, not half way through a benchmark. Clouds are loaded by ``flat_ros.io.files.load_cloud``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flat_ros.geometry.transforms import is_rigid
from flat_ros.io.files import LOAD_SUFFIXES, load_cloud

PAIRS_FILE = "pairs.json"
#: Tolerance on R^T R = I and det R = 1 for ground truth read from files: published ground truths (3DMatch's gt.log
#: among them) are orthonormal only to about 5e-4.
GT_RIGID_TOL = 1e-3


@dataclass
class PairRecord:
    """One entry of pairs.json with absolute cloud paths; ``extra`` keeps the keys the format does not define."""

    id: str
    category: str
    source: Path
    target: Path
    T_target_source: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def is_indoor(self) -> bool:
        """Indoor success criteria apply when the category starts with 'indoor' (DATA.md)."""
        return self.category.startswith("indoor")

    def load(self, trusted: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The (source, target) clouds as float32 (N, 3) arrays; ``trusted`` allows .pth pickles."""
        return (load_cloud(self.source, trusted).astype(np.float32),
                load_cloud(self.target, trusted).astype(np.float32))


def read_pairs_dir(directory: str | Path) -> list[PairRecord]:
    """Read and validate ``directory/pairs.json``; raises FileNotFoundError or ValueError saying what is wrong."""
    directory = Path(directory)
    path = directory / PAIRS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (a pairs directory holds pairs.json and its clouds)")
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(entries, list):
        raise ValueError(f"{path}: expected a JSON list of pair objects, got {type(entries).__name__}")
    records = [_parse_entry(entry, index, directory, path) for index, entry in enumerate(entries)]
    seen: set[str] = set()
    for record in records:
        if record.id in seen:
            raise ValueError(f"{path}: duplicate pair id {record.id!r}")
        seen.add(record.id)
    return records


def _parse_entry(entry: Any, index: int, directory: Path, path: Path) -> PairRecord:
    """Validate one pairs.json entry and turn it into a PairRecord."""
    where = f"{path}: entry {index}"
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
    missing = [key for key in ("id", "category", "source", "target", "T_target_source") if key not in entry]
    if missing:
        raise ValueError(f"{where}: missing keys {missing}")
    for key in ("id", "category", "source", "target"):
        if not isinstance(entry[key], str) or not entry[key]:
            raise ValueError(f"{where}: '{key}' must be a non-empty string, got {entry[key]!r}")
    where = f"{path}: pair {entry['id']!r}"
    clouds = {}
    for role in ("source", "target"):
        cloud = directory / entry[role]
        if cloud.suffix.lower() not in LOAD_SUFFIXES:
            raise ValueError(f"{where}: {role} {entry[role]!r} has an unsupported extension; known: "
                             f"{', '.join(LOAD_SUFFIXES)}")
        if not cloud.is_file():
            raise FileNotFoundError(f"{where}: {role} cloud {cloud} does not exist")
        clouds[role] = cloud
    try:
        T = np.array(entry["T_target_source"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: T_target_source must be 4 rows of 4 numbers") from None
    if T.shape != (4, 4):
        raise ValueError(f"{where}: T_target_source must be 4x4, got shape {T.shape}")
    if not is_rigid(T, tol=GT_RIGID_TOL):
        raise ValueError(f"{where}: T_target_source is not a finite rigid transform (orthonormal rotation with "
                         f"det +1 and last row 0 0 0 1)")
    extra = {k: v for k, v in entry.items() if k not in ("id", "category", "source", "target", "T_target_source")}
    return PairRecord(entry["id"], entry["category"], clouds["source"], clouds["target"], T, extra)
