"""Loop-closure checking: accept or reject candidate pairs, and measure how trustworthy the acceptance is.

A candidate is *accepted* when registration succeeded with confidence >= ``min_confidence``, at least
``min_inliers`` inliers and, when ``min_p_correct`` is set, a calibrated p_correct at least that (a registrar
without a calibration passes that check). Against ground truth a candidate is a *true loop* when the scans really
overlap (overlap >= ``min_overlap``, or the ``is_loop`` flag of the candidates file). An accepted candidate counts
as a true positive only when it is a true loop AND its transform is correct: a wrong transform accepted into a pose
graph wrecks the map as surely as a false loop, so both are false positives. Recall is over the true loops.
"""
from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass
from itertools import groupby
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from flat_ros.bags.pair_policies import Pair
from flat_ros.bags.reader import CloudFrame
from flat_ros.evaluation.bag_eval import EvalInputs, PairRecord, run_pairs
from flat_ros.evaluation.metrics import BenchmarkProtocol
from flat_ros.registration.result import Registrar

TRUE_WORDS = {"1", "true", "yes", "y", "t"}
FALSE_WORDS = {"0", "false", "no", "n", "f"}


@dataclass
class AcceptancePolicy:
    """The thresholds a loop closure must pass to be accepted."""

    min_confidence: float = 0.0
    min_inliers: int = 0
    min_p_correct: float = 0.0

    def accepts(self, record: PairRecord) -> bool:
        """True when the registration succeeded and passes every threshold."""
        calibrated_ok = record.p_correct is None or record.p_correct >= self.min_p_correct
        return (record.status == "ok" and record.confidence >= self.min_confidence
                and record.inliers >= self.min_inliers and calibrated_ok)


@dataclass
class LoopDecision:
    """One candidate: the verdict, and (with ground truth) whether it is a true loop with a correct transform."""

    target_index: int
    source_index: int
    accepted: bool
    confidence: float
    inliers: int
    reason: str
    T_target_source: list[list[float]]
    true_loop: bool | None = None
    correct_transform: bool | None = None
    overlap: float | None = None
    rre_deg: float | None = None
    rte_m: float | None = None
    p_correct: float | None = None

    @property
    def true_positive(self) -> bool:
        """Accepted, a true loop, and the transform is within the success bounds."""
        return bool(self.accepted and self.true_loop and self.correct_transform)

    @property
    def good(self) -> bool:
        """What an ideal checker accepts: a true loop whose estimate is correct."""
        return bool(self.true_loop and self.correct_transform)


def decide(records: Sequence[PairRecord], policy: AcceptancePolicy, min_overlap: float = 0.3,
           flags: Sequence[bool | None] | None = None) -> list[LoopDecision]:
    """Verdicts for evaluated candidates; ``flags`` (``is_loop`` from the candidates file, aligned with
    ``records``, None where absent) override the overlap rule."""
    if flags is not None and len(flags) != len(records):
        raise ValueError(f"{len(flags)} is_loop flags for {len(records)} candidates")
    decisions = []
    for number, r in enumerate(records):
        accepted = policy.accepts(r)
        reason = r.reason if r.status != "ok" else ("" if accepted else "below the acceptance thresholds")
        decision = LoopDecision(r.target_index, r.source_index, accepted, r.confidence, r.inliers, reason, r.T_est,
                                overlap=r.overlap, rre_deg=r.rre_deg, rte_m=r.rte_m, p_correct=r.p_correct)
        if flags is not None and flags[number] is not None:
            decision.true_loop = flags[number]
        elif r.overlap is not None:
            decision.true_loop = r.overlap >= min_overlap
        if r.T_gt is not None:
            decision.correct_transform = r.correct
        decisions.append(decision)
    return decisions


def _ratio(numerator: int, denominator: int) -> float | None:
    return numerator / denominator if denominator else None


def precision_recall(decisions: Sequence[LoopDecision]) -> dict[str, Any]:
    """Counts, precision and recall of the acceptances (None where undefined: nothing accepted / no true loops)."""
    judged = [d for d in decisions if d.true_loop is not None and d.correct_transform is not None]
    if not judged:
        raise ValueError("precision and recall need ground truth for the candidates")
    tp = sum(d.true_positive for d in judged)
    fp = sum(d.accepted and not d.true_positive for d in judged)
    positives = sum(d.true_loop for d in judged)
    return {"candidates": len(judged), "true_loops": positives, "accepted": tp + fp, "true_positives": tp,
            "false_positives": fp, "false_negatives": positives - tp,
            "precision": _ratio(tp, tp + fp), "recall": _ratio(tp, positives)}


@dataclass
class PrCurve:
    """Precision and recall when accepting every eligible candidate with confidence >= each threshold."""

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    full_precision_threshold: float | None
    full_precision_recall: float | None


def pr_curve(records: Sequence[PairRecord], decisions: Sequence[LoopDecision], policy: AcceptancePolicy,
             score: str = "confidence") -> PrCurve:
    """Sweep a threshold on ``score`` (``confidence`` or ``p_correct``, a record attribute) over the eligible
    candidates (registered, enough inliers; with a p_correct for that score).

    ``full_precision_threshold`` is the lowest threshold at which no accepted candidate is a false positive (None
    when even the most confident candidate is one); the recall it keeps is reported alongside.
    """
    positives = sum(bool(d.true_loop) for d in decisions)
    eligible = sorted(((getattr(r, score), d.good) for r, d in zip(records, decisions)
                       if r.status == "ok" and r.inliers >= policy.min_inliers and getattr(r, score) is not None),
                      key=lambda item: -item[0])
    thresholds, precision, recall = [], [], []
    tp = fp = 0
    full_threshold, full_recall = None, None
    for threshold, group in groupby(eligible, key=lambda item: item[0]):   # ties enter (or leave) together
        outcomes = [good for _, good in group]
        tp += sum(outcomes)
        fp += len(outcomes) - sum(outcomes)
        thresholds.append(threshold)
        precision.append(tp / (tp + fp))
        recall.append(tp / positives if positives else 0.0)
        if fp == 0 and tp > 0:
            full_threshold, full_recall = threshold, recall[-1]
    return PrCurve(np.array(thresholds), np.array(precision), np.array(recall), full_threshold, full_recall)


def plot_pr_curve(curve: PrCurve, chosen: dict[str, Any], path: Path) -> None:
    """The precision-recall curve over confidence, with the chosen operating point and the 100%-precision point."""
    figure = Figure(figsize=(6, 5))
    axes = figure.subplots()
    if len(curve.thresholds):
        axes.step(curve.recall, curve.precision, where="post", color="tab:blue", label="over confidence")
    if chosen.get("precision") is not None and chosen.get("recall") is not None:
        axes.plot([chosen["recall"]], [chosen["precision"]], "o", color="tab:orange", label="chosen thresholds")
    if curve.full_precision_threshold is not None:
        axes.plot([curve.full_precision_recall], [1.0], "*", ms=12, color="tab:green",
                  label=f"100% precision at conf >= {curve.full_precision_threshold:.3g}")
    axes.set_xlim(-0.02, 1.02)
    axes.set_ylim(0.0, 1.05)
    axes.set_xlabel("recall")
    axes.set_ylabel("precision")
    axes.set_title("loop-closure acceptance")
    axes.legend(loc="lower left")
    figure.savefig(path, dpi=110, bbox_inches="tight")


def write_decisions(decisions: Sequence[LoopDecision], out_dir: Path) -> list[Path]:
    """decisions.csv (transform as 16 row-major numbers) and decisions.json, each with a true_positive column
    (empty without ground truth)."""
    paths = [out_dir / "decisions.csv", out_dir / "decisions.json"]
    rows = [{**asdict(d), "true_positive": d.true_positive if d.true_loop is not None else None} for d in decisions]
    paths[1].write_text(json.dumps(rows, indent=1), encoding="utf-8")
    with open(paths[0], "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            row["T_target_source"] = " ".join(f"{v:.9g}" for v in np.ravel(row["T_target_source"]))
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return paths


def _flag(value: Any, where: str) -> bool:
    text = str(value).strip().lower()
    if text in TRUE_WORDS:
        return True
    if text in FALSE_WORDS:
        return False
    raise ValueError(f"{where}: is_loop must be true/false or 1/0, got {value!r}")


def read_candidates(path: str | Path, sources: Sequence[CloudFrame], targets: Sequence[CloudFrame],
                    stamp_tolerance_s: float = 0.05) -> tuple[list[Pair], list[bool | None]]:
    """Candidate pairs from a CSV (header row) or JSON (list of objects) file, and their ``is_loop`` flags.

    Each candidate names its scans by cloud index (``target``, ``source``: the n-th cloud of the topic) or by stamp
    (``target_stamp``, ``source_stamp``: seconds, matched to the nearest cloud within ``stamp_tolerance_s``). The
    returned pairs are positions in ``targets`` / ``sources``; a scan that is not there (e.g. dropped for lack of
    ground truth) is an error.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"candidates file '{path}' does not exist")
    if path.suffix.lower() == ".json":
        rows = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise ValueError(f"{path}: a JSON candidates file is a list of objects")
    else:
        with open(path, newline="", encoding="utf-8") as handle:
            rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path}: no candidates")
    pairs, flags = [], []
    for number, row in enumerate(rows, start=1):
        where = f"{path} candidate {number}"
        pairs.append(Pair(_scan(row, "target", targets, stamp_tolerance_s, where),
                          _scan(row, "source", sources, stamp_tolerance_s, where)))
        flags.append(_flag(row["is_loop"], where) if row.get("is_loop") not in (None, "") else None)
    return pairs, flags


def _scan(row: dict[str, Any], role: str, frames: Sequence[CloudFrame], tolerance_s: float, where: str) -> int:
    """The position in ``frames`` of the scan a candidate names, by cloud index or by stamp."""
    if row.get(role) not in (None, ""):
        try:
            index = int(row[role])
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: {role} must be an integer scan index, got {row[role]!r}") from error
        positions = {frame.index: position for position, frame in enumerate(frames)}
        if index not in positions:
            raise ValueError(f"{where}: no usable cloud with index {index} (clouds without ground truth or "
                             "undecodable ones are left out)")
        return positions[index]
    if row.get(f"{role}_stamp") not in (None, ""):
        stamps = np.array([frame.stamp_ns for frame in frames], dtype=np.int64)
        wanted = int(round(float(row[f"{role}_stamp"]) * 1e9))
        index = int(np.argmin(np.abs(stamps - wanted)))
        if abs(int(stamps[index]) - wanted) > tolerance_s * 1e9:
            raise ValueError(f"{where}: no cloud within {tolerance_s} s of {role}_stamp {row[f'{role}_stamp']}")
        return index
    raise ValueError(f"{where}: give '{role}' (scan index) or '{role}_stamp' (seconds)")


def check_loops(inputs: EvalInputs, pairs: Sequence[Pair], registrar: Registrar, protocol: BenchmarkProtocol,
                policy: AcceptancePolicy, out_dir: str | Path, overlap_radius: float, min_overlap: float = 0.3,
                flags: Sequence[bool | None] | None = None, progress: bool = True) -> dict[str, Any]:
    """Register every candidate, decide, and write decisions, the summary and (with ground truth) the PR curve.

    The summary holds the acceptance counts, precision and recall at ``policy``'s thresholds, and the lowest
    confidence threshold that keeps precision at 100% on these candidates with the recall it leaves.
    """
    if not pairs:
        raise ValueError("no loop candidates to check; widen --loop-radius or lower --loop-min-gap")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    records = []
    for record, _ in tqdm(run_pairs(inputs, pairs, registrar, protocol, overlap_radius), total=len(pairs),
                          unit="pair", disable=not progress, desc="loop-check"):
        records.append(record)
    decisions = decide(records, policy, min_overlap, flags)
    write_decisions(decisions, out_dir)
    summary: dict[str, Any] = {
        "bag": inputs.bag, "method": registrar.name, "candidates": len(decisions),
        "accepted": sum(d.accepted for d in decisions), "thresholds": asdict(policy), "min_overlap": min_overlap,
        "protocol": asdict(protocol), "ground_truth": inputs.trajectory.label if inputs.trajectory else None,
        "pseudo_ground_truth": bool(inputs.trajectory and inputs.trajectory.pseudo)}
    if inputs.trajectory is not None:
        chosen = precision_recall(decisions)
        curve = pr_curve(records, decisions, policy)
        plot_pr_curve(curve, chosen, out_dir / "pr_curve.png")
        summary["at_thresholds"] = chosen
        summary["full_precision_confidence"] = curve.full_precision_threshold
        summary["full_precision_recall"] = curve.full_precision_recall
        summary["pr_curve"] = {"confidence": curve.thresholds.tolist(), "precision": curve.precision.tolist(),
                               "recall": curve.recall.tolist()}
        if any(r.p_correct is not None for r in records):
            by_p = pr_curve(records, decisions, policy, "p_correct")
            summary["full_precision_p_correct"] = by_p.full_precision_threshold
            summary["full_precision_p_correct_recall"] = by_p.full_precision_recall
            summary["pr_curve_p_correct"] = {"p_correct": by_p.thresholds.tolist(),
                                             "precision": by_p.precision.tolist(), "recall": by_p.recall.tolist()}
    (out_dir / "loop_summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary
