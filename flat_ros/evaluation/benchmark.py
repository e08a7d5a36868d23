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

Breakdowns: LiDAR pairs (the KITTI protocol) are also scored by the ground-truth yaw between the scans
(``metrics.YAW_BINS_DEG``); pairs flagged ``geometrically_ambiguous`` in ``pairs.json`` (scan geometry alone does not
single out their ground truth) are reported with and without. The rotation-robustness benchmark
(``rotated_cases``) scores each pair as recorded and with its source turned by random rotations, uniform on SO(3),
the ground truth turned with it, and bins the recall by the angle of each case's ground-truth rotation
(``metrics.ROTATION_BINS_DEG``).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from flat_ros.evaluation.metrics import (FMR_THRESHOLD, PROTOCOLS, ROTATION_BINS_DEG, YAW_BINS_DEG,
                                         BenchmarkProtocol, BinRecall, feature_matching_recall, inlier_ratio,
                                         protocol_for_category, recall_by_bin, registration_rmse, rotation_angle_deg,
                                         rre_deg, rte, top_k_correspondences, yaw_deg)
from flat_ros.geometry.overlap import overlap_ratios
from flat_ros.geometry.transforms import GT_RIGIDITY_TOLERANCE, apply_transform, invert_transform, is_rigid
from flat_ros.io.files import load_cloud
from flat_ros.registration.calibration import calibration_summary
from flat_ros.registration.ransac import ransac_correspondences
from flat_ros.registration.result import Registrar, RegistrationResult

#: Methods whose correspondences are putative matches with meaningful scores (the sampled table applies).
PUTATIVE_METHODS = ("flat",)
#: Methods that never output correspondences: their inlier ratio is n/a rather than 0.
CORRESPONDENCE_FREE_METHODS = ("icp",)
_REQUIRED_KEYS = ("id", "category", "source", "target", "T_target_source")
#: Source points (a fixed-seed subset) on which fitness is measured: enough for a ratio to 1 %, cheap on big clouds.
FITNESS_POINTS = 5000
#: The ``pairs.json`` flag of pairs whose ground truth scan geometry alone does not single out (reported apart).
AMBIGUITY_FLAG = "geometrically_ambiguous"


@dataclass(frozen=True)
class PairSpec:
    """One pair of a pairs-format directory, with its cloud paths resolved.

    ``extras`` holds the entry's other keys as written (flags, overlap, separation, ...). A rotation case of the
    rotation-robustness benchmark has ``case`` > 0 and ``source_motion``, the rotation applied to the source cloud
    once it is read; its ``T_target_source`` is the ground truth of the turned source.
    """

    id: str
    category: str
    source: Path
    target: Path
    T_target_source: np.ndarray
    extras: dict[str, Any] = field(default_factory=dict)
    case: int = 0
    source_motion: np.ndarray | None = None

    @property
    def geometrically_ambiguous(self) -> bool:
        """Whether ``pairs.json`` flags the pair as geometrically ambiguous."""
        return bool(self.extras.get(AMBIGUITY_FLAG, False))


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
    case: int = 0                     # 0: the pair as recorded; k > 0: its k-th rotation case
    gt_rotation_deg: float = 0.0      # angle of the ground-truth rotation
    gt_yaw_deg: float = 0.0           # heading change about z of the ground truth
    geometrically_ambiguous: bool = False   # flagged so in pairs.json
    p_correct: float | None = None    # the registrar's calibrated probability of being right (None: uncalibrated)
    accepted: bool = False            # the verdict of its default gate (min_p_correct)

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
                "input_scale": self.input_scale, "case": self.case, "gt_rotation_deg": self.gt_rotation_deg,
                "gt_yaw_deg": self.gt_yaw_deg, "geometrically_ambiguous": self.geometrically_ambiguous,
                "p_correct": self.p_correct, "accepted": self.accepted,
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
        extras = {key: value for key, value in entry.items() if key not in _REQUIRED_KEYS}
        pairs.append(PairSpec(str(entry["id"]), str(entry["category"]), source, target, T, extras))
    return pairs


def select_category(pairs: Sequence[PairSpec], prefix: str) -> list[PairSpec]:
    """The pairs whose category starts with ``prefix`` (case-insensitive); none is an error naming the categories."""
    chosen = [pair for pair in pairs if pair.category.lower().startswith(prefix.lower())]
    if not chosen:
        categories = ", ".join(sorted({pair.category for pair in pairs}))
        raise ValueError(f"no pair has a category starting with '{prefix}' (categories: {categories})")
    return chosen


def uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    """A 4x4 rotation drawn uniformly on SO(3): a 4-D Gaussian, normalised, is a uniform unit quaternion."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(rng.normal(size=4)).as_matrix()
    return T


def rotated_cases(pairs: Sequence[PairSpec], rotations: int, seed: int = 0) -> list[PairSpec]:
    """Each pair as recorded followed by ``rotations`` cases with its source turned by a uniform random rotation.

    A case's source is M p for the recorded source points p, so its ground truth is T_target_source M^-1. The
    rotations come from one generator seeded with ``seed``, drawn pair by pair, so a run is repeatable.
    """
    if rotations < 0:
        raise ValueError(f"--rotations must be 0 or more, got {rotations}")
    rng = np.random.default_rng(seed)
    cases = []
    for pair in pairs:
        cases.append(pair)
        for number in range(1, rotations + 1):
            motion = uniform_rotation(rng)
            cases.append(PairSpec(f"{pair.id}@rot{number}", pair.category, pair.source, pair.target,
                                  pair.T_target_source @ invert_transform(motion), pair.extras, number, motion))
    return cases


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
            input_scale=float(result.input_scale), case=pair.case, gt_rotation_deg=rotation_angle_deg(T_gt),
            gt_yaw_deg=yaw_deg(T_gt), geometrically_ambiguous=pair.geometrically_ambiguous,
            p_correct=result.p_correct, accepted=bool(result.accepted)))
    return records


def run_benchmark(pairs: Sequence[PairSpec], registrars: Sequence[Registrar], inlier_threshold: float | None = None,
                  samples: Sequence[int] = (), ransac: RansacSettings | None = None, trusted: bool = False,
                  progress: Callable[[PairRecord], None] | None = None) -> list[PairRecord]:
    """Register every pair with every registrar (clouds read once per pair or case) and score each result."""
    records = []
    for pair in pairs:
        source = load_cloud(pair.source, trusted=trusted)
        if pair.source_motion is not None:
            source = apply_transform(pair.source_motion, source)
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


def _fraction(successes: int, cases: int) -> str:
    return f"{successes}/{cases} ({_percent(successes / cases)})" if cases else "-"


def _recall_cell(records: Sequence[PairRecord]) -> str:
    return _fraction(sum(r.success for r in records), len(records))


def _bin_header(edges: Sequence[float]) -> list[str]:
    return [f"{low:g}-{high:g} deg" for low, high in zip(edges[:-1], edges[1:])]


def rotation_bins(records: Sequence[PairRecord]) -> dict[str, list[BinRecall]]:
    """Per method, the recall of its cases by the angle of their ground-truth rotation (``ROTATION_BINS_DEG``)."""
    bins = {}
    for method in _methods(records):
        group = [r for r in records if r.method == method]
        bins[method] = recall_by_bin([r.gt_rotation_deg for r in group], [r.success for r in group],
                                     ROTATION_BINS_DEG)
    return bins


def _breakdown_sections(records: Sequence[PairRecord], methods: Sequence[str]) -> list[str]:
    """Recall by ground-truth yaw (LiDAR pairs as recorded), with and without the flagged pairs, and by rotation
    angle (rotation cases); each section only where its records exist."""
    lines: list[str] = []
    lidar = [r for r in records if r.case == 0 and r.protocol == PROTOCOLS["kitti"].name]
    if lidar:
        rows = []
        for method in methods:
            group = [r for r in lidar if r.method == method]
            bins = recall_by_bin([r.gt_yaw_deg for r in group], [r.success for r in group], YAW_BINS_DEG)
            rows.append([method, _recall_cell(group), *[_fraction(b.successes, b.cases) for b in bins]])
        lines += ["", "### Recall by ground-truth yaw between the scans (LiDAR pairs as recorded)", ""]
        lines += _table(["method", "all", *_bin_header(YAW_BINS_DEG)], rows)
    if any(r.geometrically_ambiguous for r in records):
        rows = []
        for method in methods:
            group = [r for r in records if r.method == method]
            rows.append([method, _recall_cell(group),
                         _recall_cell([r for r in group if not r.geometrically_ambiguous]),
                         _recall_cell([r for r in group if r.geometrically_ambiguous])])
        lines += ["", f"### Pairs flagged {AMBIGUITY_FLAG} in pairs.json", ""]
        lines += _table(["method", "all", "without flagged", "flagged only"], rows)
    if any(r.case > 0 for r in records):
        rows = [[method, _recall_cell([r for r in records if r.method == method and r.case == 0]),
                 *[_fraction(b.successes, b.cases) for b in bins]] for method, bins in rotation_bins(records).items()]
        lines += ["", "### Recall by the angle of the ground-truth rotation (pairs as recorded and turned)", ""]
        lines += _table(["method", "as recorded", *_bin_header(ROTATION_BINS_DEG)], rows)
    return lines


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
    lines += _breakdown_sections(records, methods)
    lines += calibration_section(records, methods)
    lines += ["", "### Misses", ""] + _table(
        ["method", "misses", "ambiguous"],
        [[m, str(sum(not r.success for r in records if r.method == m)),
          str(sum(r.ambiguous for r in records if r.method == m))] for m in methods])
    per_protocol = ", ".join(f"{p.name} {p.inlier_threshold} m" for p in PROTOCOLS.values())
    thresholds = f"{inlier_threshold} m" if inlier_threshold is not None else f"per protocol: {per_protocol}"
    lines += ["", f"IR: inlier ratio of the method's correspondences under the ground truth ({thresholds}); FMR: "
                  f"pairs with IR > {100 * FMR_THRESHOLD:.0f}%; RR: success under the pair's protocol; RRE/RTE: "
                  f"means over successful pairs; time: mean wall-clock seconds of register(). fpfh_ransac's "
                  f"correspondences are its RANSAC consensus set, kiss_matcher's its initial feature matches; icp "
                  f"has none (n/a). Ambiguous: misses whose estimate "
                  f"fits the target (source points within the inlier threshold of a target point) at least as well "
                  f"as the ground truth."]
    warnings = sorted({f"{r.method}: {w}" for r in records for w in r.warnings})
    lines += [f"- warning: {w}" for w in warnings]
    return "\n".join(lines) + "\n"


def calibration_section(records: Sequence[PairRecord], methods: Sequence[str]) -> list[str]:
    """The p_correct table of the calibrated methods: ECE, and the answers the default gate accepted that are wrong
    and right against all right ones (empty when no method has a calibration)."""
    rows = []
    for method in methods:
        group = [r for r in records if r.method == method and r.p_correct is not None]
        if group:
            summary = calibration_summary([r.p_correct for r in group], [r.success for r in group],
                                          [r.accepted for r in group])
            rows.append([method, str(summary["answers"]), f"{summary['ece']:.3f}", str(summary["accepted_wrong"]),
                         str(summary["accepted_right"]), str(summary["right"])])
    if not rows:
        return []
    return ["", "### Calibration (p_correct; ECE over 10 equal bins; accepted: p_correct >= min_p_correct)", ""] + \
        _table(["method", "answers", "ECE", "accepted wrong", "accepted right", "right"], rows)


def write_records(path: str | Path, records: Sequence[PairRecord]) -> None:
    """Write the records as one JSON list (the file's directory is created when missing)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps([r.to_json() for r in records], indent=1) + "\n", encoding="utf-8")
