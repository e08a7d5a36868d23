"""Fit a preset's calibration (:mod:`flat_ros.registration.calibration`): register labelled pairs the model was
never tested or selected on, record each answer's evidence and whether it met the preset's success criterion, fit
the logistic model and choose ``min_p_correct``.

The fitting pairs, all deterministic:

* simulator pairs of the preset's kind from seed ``SIM_SEED`` on (700 000+: the synthetic test sets use seeds
  >= 1 000 000 and the selection sets 600 000+). Outdoor pairs lie 5-50 m apart, indoor pairs span 10-90 % overlap;
  every ``TURN_EVERY``-th has its source turned, outdoors about z by a random angle (as a sharp turn or a loop
  closed the other way), indoors by a random rotation (a camera held any way), so that the search and its
  failures are represented;
* every ``UNRELATED_EVERY``-th simulator pair has its target replaced by the target of another scene: no answer is
  right, the signature of a wrong loop-closure candidate;
* outdoor only, with ``--sequences``: pairs mined (:func:`flat_ros.data.mining.mine_pairs`, ICP-verified pseudo
  ground truth) from the ``train`` scan range of every sequence whose ``meta.json`` names one (unverified scans
  left out); validation scans and validation pairs are never read.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from flat_ros.data.mining import mine_pairs
from flat_ros.data.simulator import simulate_pair
from flat_ros.evaluation.metrics import PROTOCOLS, registration_rmse, rre_deg, rte
from flat_ros.geometry.transforms import apply_transform, random_rotation
from flat_ros.registration.calibration import (FEATURES, CalibrationModel, choose_min_p_correct,
                                               expected_calibration_error, file_sha256, fit_logistic)
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.registration.heading_search import yaw_rotation

LOG = logging.getLogger(__name__)
SIM_SEED = 700_000
TURN_EVERY = 3
UNRELATED_EVERY = 6
#: The other scene an unrelated pair's target comes from: this far in seeds (still below the test sets' 1e6).
UNRELATED_SEED_OFFSET = 50_000
OUTDOOR_SEPARATION_M = (5.0, 50.0)
MINED_SEPARATION_M = (3.0, 25.0)


@dataclass
class LabelledPair:
    """A fitting pair: clouds, ground truth (None: the clouds share no scene, so no answer is right), its origin."""

    name: str
    origin: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray | None


def simulator_pairs(kind: str, count: int, seed: int = SIM_SEED) -> Iterator[LabelledPair]:
    """``count`` simulator pairs of ``kind`` from ``seed`` on, some turned or unrelated (see the module notes)."""
    rng = np.random.default_rng(seed)
    for i in range(count):
        extra = {"separation_range_m": OUTDOOR_SEPARATION_M} if kind == "outdoor" else {}
        pair = simulate_pair(kind, seed + i, (0.1, 0.9), **extra)
        source, T, origin = pair.source, np.asarray(pair.T_target_source, dtype=float), "simulator"
        angle = float(rng.uniform(30.0, 330.0))
        if i % UNRELATED_EVERY == UNRELATED_EVERY - 1:
            other = simulate_pair(kind, seed + i + UNRELATED_SEED_OFFSET, (0.1, 0.9), **extra)
            yield LabelledPair(f"sim-{kind}-{seed + i}-unrelated", "simulator_unrelated", source, other.target, None)
            continue
        if i % TURN_EVERY == TURN_EVERY - 1:
            turn = np.eye(4)
            turn[:3, :3] = yaw_rotation(angle) if kind == "outdoor" else random_rotation(rng)
            source, T, origin = apply_transform(turn, source), T @ np.linalg.inv(turn), "simulator_turned"
        yield LabelledPair(f"sim-{kind}-{seed + i}", origin, source, pair.target, T)


def _train_indices(meta: dict) -> list[int]:
    """The train scan indices a sequence's meta.json names (roles.train [first, last]), unverified ones left out."""
    first, last = meta["roles"]["train"]
    skip = {k for low, high in meta.get("unverified", []) for k in range(int(low), int(high) + 1)}
    return [k for k in range(int(first), int(last) + 1) if k not in skip]


def _read_poses(path: Path) -> np.ndarray:
    """poses.txt: one row-major 3x4 [R t] per line, as (N, 4, 4)."""
    rows = np.loadtxt(path, dtype=np.float64).reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows
    return poses


def mined_sequence_pairs(root: str | Path, per_sequence: int, seed: int = 0) -> tuple[list[LabelledPair], dict]:
    """Pairs mined from the train ranges of the sequences under ``root`` (each ``<name>/meta.json`` with
    ``roles.train``), and per sequence the mining counts. Sequences without a train range are not read."""
    pairs: list[LabelledPair] = []
    counts: dict[str, dict] = {}
    for directory in sorted(Path(root).iterdir()):
        meta_path = directory / "meta.json"
        if not meta_path.is_file():
            continue
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if "train" not in (meta.get("roles") or {}):
            continue
        indices = _train_indices(meta)
        scans = sorted((directory / "scans").glob("*.npy"))
        times_path = directory / "times.txt"
        stamps = np.loadtxt(times_path) if times_path.is_file() else None
        mined = mine_pairs([str(path) for path in scans], _read_poses(directory / "poses.txt"), indices,
                           None if stamps is None else stamps.tolist(), separation_m=MINED_SEPARATION_M,
                           max_pairs=per_sequence, seed=seed)
        counts[directory.name] = {"train_scans": len(indices), **mined.counts()}
        for pair in mined.pairs:
            pairs.append(LabelledPair(f"{directory.name}_{pair.source_index:06d}_{pair.target_index:06d}",
                                      f"mined:{directory.name}", np.load(scans[pair.source_index]),
                                      np.load(scans[pair.target_index]), pair.T_target_source))
    return pairs, counts


def is_right(protocol: str, T: np.ndarray, truth: np.ndarray | None, source: np.ndarray, success: bool) -> bool:
    """Whether an answer meets the protocol's success criterion (never for a failure or an unrelated pair)."""
    if truth is None or not success:
        return False
    return PROTOCOLS[protocol].success(rre_deg(T, truth), rte(T, truth), registration_rmse(T, truth, source))


def collect(registrar: FlatRegistrar, pairs: Iterator[LabelledPair] | list[LabelledPair], protocol: str,
            progress: Callable[[str], None] = LOG.info) -> list[dict]:
    """Register every pair twice: its first estimate alone (what the preset returns when the gate trusts it) and
    with the heading search (what it returns otherwise; the second row is left out when the search did not run or
    kept the first estimate: the same answer counted twice would count its error twice in the gate's rule). One
    row per answer: name, origin, answer ("first" or "searched"), right, success, seconds and the evidence (None
    for a failure: its p_correct is 0 by definition, it takes no part in the fit). ``registrar`` must be built
    with ``use_calibration=False``: the answers must not depend on the calibration being fitted."""
    if registrar.calibration is not None:
        raise ValueError("collect needs a registrar built with use_calibration=False")
    budget = registrar.time_budget_s
    rows = []
    try:
        for pair in pairs:
            for answer in ("first", "searched"):
                registrar.time_budget_s = 0.0 if answer == "first" else budget
                start = time.perf_counter()
                result = registrar.register(pair.source, pair.target)
                seconds = time.perf_counter() - start
                if answer == "searched" and (result.heading_search is None
                                             or result.heading_search["chosen"] == "first"):
                    continue
                right = is_right(protocol, result.T_target_source, pair.T_target_source, pair.source,
                                 result.success)
                rows.append({"name": pair.name, "origin": pair.origin, "answer": answer, "right": right,
                             "success": result.success, "seconds": seconds, "evidence": result.evidence})
                progress(f"{pair.name} ({answer}): {'right' if right else 'wrong'} ({seconds:.1f} s)")
    finally:
        registrar.time_budget_s = budget
    return rows


def fit_rows(rows: list[dict], registrar: FlatRegistrar, protocol: str, description: str,
             extra_counts: dict | None = None, l2: float = 1.0) -> CalibrationModel:
    """The calibration model fitted on the successful rows, with ``min_p_correct`` chosen on them and the counts
    (pairs, answers, successes, right; per origin: answers and right) in ``data``."""
    usable = [row for row in rows if row["evidence"] is not None]
    X = np.array([[row["evidence"][name] for name in FEATURES] for row in usable], dtype=np.float64)
    y = np.array([row["right"] for row in usable], dtype=bool)
    mean, scale, coef, intercept = fit_logistic(X, y, l2)
    voxel = registrar.voxel_size
    model = CalibrationModel(preset=str(registrar.cfg["preset"]), protocol=protocol, fit_radius=0.5 * voxel,
                             voxel_size=voxel, mean=mean.tolist(), scale=scale.tolist(), coef=coef.tolist(),
                             intercept=intercept, min_p_correct=0.0,
                             weights_sha256=file_sha256(registrar.weights_path) if registrar.weights_path else "",
                             steep_surfaces=registrar.heading_search.steep_surfaces)
    p = model.probabilities(X) if len(X) else np.zeros(0)
    model.min_p_correct = choose_min_p_correct(p, y)
    accepted = p >= model.min_p_correct
    origins = sorted({row["origin"] for row in rows})
    model.data = {
        "description": description,
        "pairs": len({row["name"] for row in rows}), "answers": len(rows),
        "successes": len(usable),
        "right": int(y.sum()),
        "per_origin": {origin: {"answers": sum(r["origin"] == origin for r in rows),
                                "right": sum(r["right"] for r in rows if r["origin"] == origin)} for origin in origins},
        "accepted": int(accepted.sum()), "accepted_wrong": int(np.sum(accepted & ~y)),
        "right_accepted": int(np.sum(accepted & y)),
        "ece_fitting": expected_calibration_error(p, y),
        "median_seconds_per_answer": float(np.median([r["seconds"] for r in rows])) if rows else math.nan,
        **({"mining": extra_counts} if extra_counts else {}),
    }
    return model
