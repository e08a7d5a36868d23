"""Score registrars on a pairs-format directory (``pairs.json`` + clouds, see DATA.md): per-pair records and a
markdown summary with the paper's metrics.

For each pair and method the record holds the estimate, the wall-clock seconds of ``register`` (file reading
excluded), RRE, RTE, RMSE, success under the pair's protocol (``metrics.protocol_for_category``) and the inlier
ratio of the method's correspondences under the ground truth, and the fitness of the estimate and of the ground
truth (the fraction of source points that land within the inlier threshold of a target point). A miss whose
estimate fits at least as well as the ground truth is *ambiguous*: the clouds alone prefer the wrong pose (a
symmetric room, a featureless corridor), so no geometric method can be expected to find the truth; the summary
counts such misses, which tells a method's errors from a data set's. Methods that output putative, scored
correspondences (FLAT) are also scored like the paper's Table 1: their top-k correspondences for each budget k
(5000 ... 250) give an inlier ratio, and correspondence RANSAC (the preset's ``estimation.ransac_*`` settings)
on those k alone gives a registration whose success counts towards RR at k.

FPFH+RANSAC reports RANSAC's consensus set as its correspondences, so its IR measures that set (inliers of its
own estimate), not putative matches; ICP reports none (IR n/a). The summary says so.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from flat_ros.evaluation.metrics import (FMR_THRESHOLD, PROTOCOLS, BenchmarkProtocol,
                                         feature_matching_recall, inlier_ratio, protocol_for_category,
                                         registration_rmse, rre_deg, rte, top_k_correspondences)
from flat_ros.geometry.overlap import overlap_ratios
from flat_ros.geometry.transforms import GT_RIGIDITY_TOLERANCE, is_rigid
from flat_ros.io.files import load_cloud
from flat_ros.registration.ransac import ransac_correspondences
from flat_ros.registration.result import Registrar, RegistrationResult

#: Methods whose correspondences are putative matches with meaningful scores (the sampled table applies).
PUTATIVE_METHODS = ("flat",)
#: Methods that never output correspondences: their inlier ratio is n/a rather than 0.
CORRESPONDENCE_FREE_METHODS = ("icp",)
_REQUIRED_KEYS = ("id", "category", "source", "target", "T_target_source")
#: Source points (a fixed-seed subset) on which fitness is measured: enough for a ratio to 1 %, cheap on big clouds.
FITNESS_POINTS = 5000


@dataclass(frozen=True)
class PairSpec:
    """One pair of a pairs-format directory, with its cloud paths resolved."""

    id: str
    category: str
    source: Path
    target: Path
    T_target_source: np.ndarray


@dataclass(frozen=True)
class RansacSettings:
    """Correspondence RANSAC used to re-register from sampled correspondences (the preset's estimation keys)."""

    distance: float
    max_iterations: int
    confidence: float

    @classmethod
    def from_config(cls, estimation: dict[str, Any]) -> "RansacSettings":
        """From a preset's ``estimation`` section."""
        return cls(float(estimation["ransac_distance"]), int(estimation["ransac_max_iterations"]),
                   float(estimation["ransac_confidence"]))


@dataclass
class PairRecord:
    """The outcome of one method on one pair (what ``--out`` writes, one JSON object each)."""

    id: str
    category: str
    method: str
    T_target_source: np.ndarray
    seconds: float
    rre: float
    rte: float
    rmse: float
    success: bool
    inlier_ratio: float | None
    num_correspondences: int
    status: str
    reason: str
    protocol: str
    fitness: float
    fitness_gt: float
    sampled: dict[int, tuple[float, bool]] = field(default_factory=dict)   # k -> (inlier ratio, success)
    warnings: list[str] = field(default_factory=list)
    source_heading_deg: float = 0.0   # FLAT's heading search: the turn of the source it kept (0: none)
    input_scale: float = 1.0          # ... and the scale of the clouds it kept (1: none)

    @property
    def ambiguous(self) -> bool:
        """A miss whose estimate fits the target at least as well as the ground truth (see the module notes)."""
        return self.status != "failed" and not self.success and self.fitness >= self.fitness_gt

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable dict (the sampled scores keyed by the budget as a string)."""
        return {"id": self.id, "category": self.category, "method": self.method,
                "T_target_source": np.asarray(self.T_target_source, dtype=float).tolist(),
                "seconds": self.seconds, "rre": self.rre, "rte": self.rte, "rmse": self.rmse,
                "success": self.success, "inlier_ratio": self.inlier_ratio,
                "num_correspondences": self.num_correspondences, "status": self.status, "reason": self.reason,
                "protocol": self.protocol, "fitness": self.fitness, "fitness_gt": self.fitness_gt,
                "ambiguous": self.ambiguous, "source_heading_deg": self.source_heading_deg,
                "input_scale": self.input_scale,
                "sampled": {str(k): {"inlier_ratio": ir, "success": ok} for k, (ir, ok) in self.sampled.items()}}


def load_pairs(directory: str | Path, limit: int | None = None) -> list[PairSpec]:
    """Read ``directory/pairs.json`` (the first ``limit`` pairs), checking every entry and that its files exist."""
    directory = Path(directory)
    index = directory / "pairs.json"
    if not index.is_file():
        raise FileNotFoundError(f"{index}: no such file (a pairs-format directory holds pairs.json)")
    try:
        entries = json.loads(index.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise ValueError(f"{index}: not valid JSON ({error})") from None
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{index}: must hold a non-empty JSON list of pairs")
    if limit is not None:
        if limit < 1:
            raise ValueError(f"--limit must be at least 1, got {limit}")
        entries = entries[:limit]
    pairs, seen = [], set()
    for number, entry in enumerate(entries):
        where = f"{index}: pair {number}"
        if not isinstance(entry, dict) or any(key not in entry for key in _REQUIRED_KEYS):
            raise ValueError(f"{where}: each pair needs the keys {', '.join(_REQUIRED_KEYS)}")
        if entry["id"] in seen:
            raise ValueError(f"{where}: duplicate id '{entry['id']}'")
        seen.add(entry["id"])
        T = np.asarray(entry["T_target_source"], dtype=np.float64)
        if not is_rigid(T, tol=GT_RIGIDITY_TOLERANCE):
            raise ValueError(f"{where} ('{entry['id']}'): T_target_source is not a 4x4 rigid transform")
        source, target = directory / entry["source"], directory / entry["target"]
        for path in (source, target):
            if not path.is_file():
                raise FileNotFoundError(f"{where} ('{entry['id']}'): cloud file {path} does not exist")
        pairs.append(PairSpec(str(entry["id"]), str(entry["category"]), source, target, T))
    return pairs


def _sampled_scores(result: RegistrationResult, pair: PairSpec, source: np.ndarray, protocol: BenchmarkProtocol,
                    threshold: float, samples: Sequence[int],
                    ransac: RansacSettings) -> dict[int, tuple[float, bool]]:
    """Inlier ratio and RANSAC success of the top-k correspondences for each budget k."""
    corr = result.correspondences
    scores: dict[int, tuple[float, bool]] = {}
    for k in samples:
        src, tgt, _ = top_k_correspondences(corr.source, corr.target, corr.scores, k)
        ratio = inlier_ratio(src, tgt, pair.T_target_source, threshold)
        success = False
        if len(src) >= 3:
            T, _ = ransac_correspondences(src, tgt, ransac.distance, ransac.max_iterations, ransac.confidence)
            success = protocol.success(rre_deg(T, pair.T_target_source), rte(T, pair.T_target_source),
                                       registration_rmse(T, pair.T_target_source, source))
        scores[k] = (ratio, success)
    return scores


def score_result(pair: PairSpec, source: np.ndarray, target: np.ndarray, result: RegistrationResult, seconds: float,
                 inlier_threshold: float | None = None, samples: Sequence[int] = (),
                 ransac: RansacSettings | None = None) -> PairRecord:
    """Score one registration result against the pair's ground truth (``score_results`` for a single result)."""
    return score_results(pair, source, target, [(result, seconds)], inlier_threshold, samples, ransac)[0]


def score_results(pair: PairSpec, source: np.ndarray, target: np.ndarray,
                  timed_results: Sequence[tuple[RegistrationResult, float]], inlier_threshold: float | None = None,
                  samples: Sequence[int] = (), ransac: RansacSettings | None = None) -> list[PairRecord]:
    """Score the (result, seconds) of several methods on one pair against its ground truth.

    The fitness of every estimate and of the ground truth is measured in one pass (one search structure over the
    target, the ground truth's once). ``inlier_threshold`` overrides the protocol's; ``samples`` (with ``ransac``)
    adds the sampled scores for methods in PUTATIVE_METHODS. A failed result is scored by its (identity)
    transform and never succeeds; its inlier ratio is 0 (no correspondences), n/a only for
    CORRESPONDENCE_FREE_METHODS.
    """
    protocol = protocol_for_category(pair.category)
    threshold = protocol.inlier_threshold if inlier_threshold is None else inlier_threshold
    T_gt = pair.T_target_source
    estimates = [np.asarray(result.T_target_source, dtype=np.float64) for result, _ in timed_results]
    fitness_gt, *fitnesses = overlap_ratios(source, target, [T_gt, *estimates], threshold, FITNESS_POINTS)
    records = []
    for (result, seconds), T, fitness in zip(timed_results, estimates, fitnesses):
        errors = rre_deg(T, T_gt), rte(T, T_gt), registration_rmse(T, T_gt, source)
        corr = result.correspondences
        free = result.method in CORRESPONDENCE_FREE_METHODS
        ratio = None if free else inlier_ratio(corr.source, corr.target, T_gt, threshold)
        sampled = {}
        if samples and result.method in PUTATIVE_METHODS:
            if ransac is None:
                raise ValueError("sampled scores need RANSAC settings")
            sampled = _sampled_scores(result, pair, source, protocol, threshold, samples, ransac)
        records.append(PairRecord(
            id=pair.id, category=pair.category, method=result.method, T_target_source=T, seconds=seconds,
            rre=errors[0], rte=errors[1], rmse=errors[2], success=bool(result.success and protocol.success(*errors)),
            inlier_ratio=ratio, num_correspondences=len(corr), status=result.status, reason=result.reason,
            protocol=protocol.name, fitness=fitness, fitness_gt=fitness_gt, sampled=sampled,
            warnings=list(result.warnings), source_heading_deg=float(result.source_heading_deg),
            input_scale=float(result.input_scale)))
    return records


def run_benchmark(pairs: Sequence[PairSpec], registrars: Sequence[Registrar], inlier_threshold: float | None = None,
                  samples: Sequence[int] = (), ransac: RansacSettings | None = None, trusted: bool = False,
                  progress: Callable[[PairRecord], None] | None = None) -> list[PairRecord]:
    """Register every pair with every registrar (clouds read once per pair) and score each result."""
    records = []
    for pair in pairs:
        source = load_cloud(pair.source, trusted=trusted)
        target = load_cloud(pair.target, trusted=trusted)
        timed_results = []
        for registrar in registrars:
            start = time.perf_counter()
            result = registrar.register(source, target)
            timed_results.append((result, time.perf_counter() - start))
        for record in score_results(pair, source, target, timed_results, inlier_threshold, samples, ransac):
            records.append(record)
            if progress is not None:
                progress(record)
    return records


# ------------------------------------------------------------------------------------------------- summary
def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}"


def _number(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _row_figures(records: Sequence[PairRecord]) -> list[str]:
    """IR, FMR, RR, RRE, RTE (means over successful pairs) and mean time of a group of records."""
    ratios = [r.inlier_ratio for r in records if r.inlier_ratio is not None]
    ok = [r for r in records if r.success]
    return [str(len(records)),
            _percent(float(np.mean(ratios)) if ratios else None),
            _percent(feature_matching_recall(ratios) if ratios else None),
            _percent(len(ok) / len(records)),
            _number(float(np.mean([r.rre for r in ok])) if ok else None, 2),
            _number(float(np.mean([r.rte for r in ok])) if ok else None, 3),
            _number(float(np.mean([r.seconds for r in records])), 2)]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _methods(records: Sequence[PairRecord]) -> list[str]:
    return list(dict.fromkeys(r.method for r in records))


def summary_markdown(records: Sequence[PairRecord], title: str, samples: Sequence[int] = (),
                     inlier_threshold: float | None = None) -> str:
    """The markdown report: per method, per category and method, and the sampled table for putative methods.

    ``inlier_threshold`` is the override the records were scored with (None: each protocol's own).
    """
    if not records:
        raise ValueError("no records to summarise")
    methods = _methods(records)
    figures = ["pairs", "IR (%)", "FMR (%)", "RR (%)", "RRE (deg)", "RTE (m)", "time (s)"]
    lines = [f"## {title}", ""]
    lines += _table(["method", *figures],
                    [[m, *_row_figures([r for r in records if r.method == m])] for m in methods])
    categories = list(dict.fromkeys(r.category for r in records))
    rows = []
    for category in categories:
        for method in methods:
            group = [r for r in records if r.category == category and r.method == method]
            if group:
                rows.append([category, group[0].protocol, method, *_row_figures(group)])
    lines += ["", "### Per category", ""] + _table(["category", "protocol", "method", *figures], rows)
    putative = [m for m in methods if any(r.sampled for r in records if r.method == m)]
    if samples and putative:
        rows = []
        for method in putative:
            group = [r for r in records if r.method == method and r.sampled]
            ratios = {k: [r.sampled[k][0] for r in group] for k in samples}
            successes = {k: [r.sampled[k][1] for r in group] for k in samples}
            rows.append([method, "IR (%)", *[_percent(float(np.mean(ratios[k]))) for k in samples]])
            rows.append([method, "FMR (%)", *[_percent(feature_matching_recall(ratios[k])) for k in samples]])
            rows.append([method, "RR (%)", *[_percent(float(np.mean(successes[k]))) for k in samples]])
        lines += ["", "### Sampled correspondences (paper Table 1; RR by correspondence RANSAC on the top k)", ""]
        lines += _table(["method", "metric", *[str(k) for k in samples]], rows)
    lines += ["", "### Misses", ""] + _table(
        ["method", "misses", "ambiguous"],
        [[m, str(sum(not r.success for r in records if r.method == m)),
          str(sum(r.ambiguous for r in records if r.method == m))] for m in methods])
    per_protocol = ", ".join(f"{p.name} {p.inlier_threshold} m" for p in PROTOCOLS.values())
    thresholds = f"{inlier_threshold} m" if inlier_threshold is not None else f"per protocol: {per_protocol}"
    lines += ["", f"IR: inlier ratio of the method's correspondences under the ground truth ({thresholds}); FMR: "
                  f"pairs with IR > {100 * FMR_THRESHOLD:.0f}%; RR: success under the pair's protocol; RRE/RTE: "
                  f"means over successful pairs; time: mean wall-clock seconds of register(). fpfh_ransac's "
                  f"correspondences are its RANSAC consensus set; icp has none (n/a). Ambiguous: misses whose estimate "
                  f"fits the target (source points within the inlier threshold of a target point) at least as well "
                  f"as the ground truth."]
    warnings = sorted({f"{r.method}: {w}" for r in records for w in r.warnings})
    lines += [f"- warning: {w}" for w in warnings]
    return "\n".join(lines) + "\n"


def write_records(path: str | Path, records: Sequence[PairRecord]) -> None:
    """Write the records as one JSON list."""
    Path(path).write_text(json.dumps([r.to_json() for r in records], indent=1) + "\n", encoding="utf-8")
