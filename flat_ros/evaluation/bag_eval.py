"""Evaluate a registrar on a recorded bag: clouds + ground truth + a pair policy -> errors, recall, plots, a bag.

The pipeline: :func:`load_inputs` reads the cloud topic(s) and the ground truth and gives every cloud its pose;
:func:`make_pairs` applies a pair policy; :func:`evaluate_bag` registers every pair (with a progress bar), and
writes the per-pair table (CSV and JSON), the summary (registration recall, rotation / translation errors, success
against distance and overlap), the plots and an output bag with the poses and correspondence clouds.
Plots are drawn on ``matplotlib.figure.Figure`` objects and saved with the Agg renderer: no pyplot, no display,
no global backend state.
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from flat_ros.bags.ground_truth import GroundTruthSpec, Trajectory, load_ground_truth, relative_transform
from flat_ros.bags.pair_policies import Pair, build_pairs, synchronized
from flat_ros.bags.reader import BagReader, CloudSequence
from flat_ros.bags.writer import BagWriter
from flat_ros.evaluation.metrics import (BenchmarkProtocol, inlier_ratio, protocol_for_category,
                                         registration_rmse, rre_deg, rte)
from flat_ros.geometry.overlap import overlap_ratio
from flat_ros.registration.result import Registrar, RegistrationResult

DISTANCE_EDGES = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, math.inf)
OVERLAP_EDGES = (0.0, 0.1, 0.3, 0.5, 0.7, 1.0)
OVERLAP_SAMPLE = 5000


def protocol_for_preset(preset: str, max_rre_deg: float | None = None,
                        max_rte_m: float | None = None) -> BenchmarkProtocol:
    """The success criterion of a preset (indoor presets: 3DMatch's RMSE < 0.2 m; others: KITTI's RRE < 5 deg and
    RTE < 2 m), with explicit bounds on RRE / RTE replacing or adding to it."""
    protocol = protocol_for_category(Path(preset).stem)
    if max_rre_deg is None and max_rte_m is None:
        return protocol
    for name, bound in (("max RRE", max_rre_deg), ("max RTE", max_rte_m)):
        if bound is not None and not bound > 0:
            raise ValueError(f"{name} must be positive, got {bound}")
    return replace(protocol, name=f"{protocol.name}+custom",
                   max_rre_deg=protocol.max_rre_deg if max_rre_deg is None else max_rre_deg,
                   max_rte=protocol.max_rte if max_rte_m is None else max_rte_m)


@dataclass
class EvalInputs:
    """Clouds of the source and target topics (the same object for one topic), with ground-truth poses if known."""

    bag: str
    storage: str
    source: CloudSequence
    target: CloudSequence
    trajectory: Trajectory | None
    source_poses: np.ndarray | None
    target_poses: np.ndarray | None
    without_ground_truth: int = 0
    read_seconds: float = 0.0

    @property
    def single_topic(self) -> bool:
        """True when sources and targets come from one topic."""
        return self.source is self.target

    @property
    def duration_s(self) -> float:
        """Time spanned by the source clouds (seconds)."""
        stamps = self.source.stamps_ns
        return float(stamps.max() - stamps.min()) * 1e-9 if len(stamps) else 0.0


def load_inputs(bag_path: str | Path, topic: str | None = None, target_topic: str | None = None,
                ground_truth: GroundTruthSpec | None = None, gt_tolerance_s: float = 0.05) -> EvalInputs:
    """Read the cloud topic(s) and the ground truth of a bag; clouds the ground truth does not cover are dropped.

    Raises ValueError for an unreadable bag, a missing topic or a topic without usable clouds.
    """
    start = time.perf_counter()
    with BagReader(bag_path) as bag:
        source = bag.read_clouds(topic)
        target = bag.read_clouds(target_topic) if target_topic and target_topic != source.topic else source
        trajectory = None
        if ground_truth is not None:
            trajectory = load_ground_truth(ground_truth, bag, [f.points for f in source.frames], source.stamps_ns)
        storage = bag.storage
    inputs = EvalInputs(str(bag_path), storage, source, target, trajectory, None, None)
    if trajectory is not None:
        tolerance = int(round(gt_tolerance_s * 1e9))
        inputs.source, inputs.source_poses, dropped = _with_poses(source, trajectory, tolerance)
        inputs.without_ground_truth = dropped
        if target is source:
            inputs.target, inputs.target_poses = inputs.source, inputs.source_poses
        else:
            inputs.target, inputs.target_poses, dropped = _with_poses(target, trajectory, tolerance)
            inputs.without_ground_truth += dropped
    inputs.read_seconds = time.perf_counter() - start
    return inputs


def _with_poses(sequence: CloudSequence, trajectory: Trajectory,
                tolerance_ns: int) -> tuple[CloudSequence, np.ndarray, int]:
    """Keep the clouds the trajectory covers; return them, their poses and how many were dropped."""
    poses, valid = trajectory.poses_at(sequence.stamps_ns, tolerance_ns)
    if not valid.any():
        raise ValueError(f"the ground truth ({trajectory.label}) covers none of the {len(valid)} clouds of "
                         f"'{sequence.topic}'; check the topic, the file or the stamps")
    kept = CloudSequence(sequence.topic, [f for f, ok in zip(sequence.frames, valid) if ok], sequence.skipped)
    return kept, poses[valid], int(np.count_nonzero(~valid))


def make_pairs(inputs: EvalInputs, policy: str = "consecutive", sync_tolerance_s: float = 0.05,
               **policy_options: Any) -> list[Pair]:
    """Pairs by ``policy`` over one topic, or by nearest stamp when sources and targets are on two topics."""
    if not inputs.single_topic:
        if policy != "consecutive":
            raise ValueError(f"with a target topic, pairs are formed by nearest stamp; the '{policy}' policy "
                             "applies to one topic")
        return synchronized(inputs.source.stamps_ns, inputs.target.stamps_ns, int(round(sync_tolerance_s * 1e9)))
    if policy in ("keyframes", "loops") and inputs.source_poses is None:
        raise ValueError(f"the '{policy}' policy needs sensor positions: give a ground truth source")
    positions = inputs.source_poses[:, :3, 3] if inputs.source_poses is not None else np.zeros((0, 3))
    return build_pairs(policy, positions, inputs.source.stamps_ns, **policy_options)


@dataclass
class PairRecord:
    """Everything measured for one pair. Errors (None without ground truth) are those of the returned transform,
    which is the identity for a failed registration; ``correct`` needs success and the protocol's bounds."""

    pair: int
    target_index: int
    source_index: int
    target_stamp_ns: int
    source_stamp_ns: int
    time_gap_s: float
    status: str
    reason: str
    confidence: float
    inliers: int
    inlier_ratio: float
    inlier_rmse: float | None
    num_correspondences: int
    seconds: float
    wall_seconds: float
    timings: dict[str, float]
    T_est: list[list[float]]
    T_gt: list[list[float]] | None = None
    distance_m: float | None = None
    overlap: float | None = None
    rre_deg: float | None = None
    rte_m: float | None = None
    rmse_m: float | None = None
    gt_inlier_ratio: float | None = None
    correct: bool = False
    p_correct: float | None = None   # the registrar's calibrated probability of being right (None: uncalibrated)
    accepted: bool = False           # ... and the verdict of its default gate (min_p_correct)

    def row(self, stages: Sequence[str]) -> dict[str, Any]:
        """A flat CSV row: scalars, one column per timing stage, and both transforms as 16 row-major numbers."""
        out = {k: v for k, v in asdict(self).items() if k not in ("timings", "T_est", "T_gt")}
        out.update({f"time_{s}": self.timings.get(s) for s in stages})
        out["T_est"] = " ".join(f"{v:.9g}" for v in np.ravel(self.T_est))
        out["T_gt"] = " ".join(f"{v:.9g}" for v in np.ravel(self.T_gt)) if self.T_gt is not None else ""
        return out


def run_pairs(inputs: EvalInputs, pairs: Sequence[Pair], registrar: Registrar, protocol: BenchmarkProtocol,
              overlap_radius: float) -> Iterator[tuple[PairRecord, RegistrationResult]]:
    """Register every pair; measure errors (RRE, RTE, RMSE), the correspondences' true inlier ratio, distance and
    overlap where ground truth exists."""
    for number, pair in enumerate(pairs):
        source, target = inputs.source.frames[pair.source], inputs.target.frames[pair.target]
        start = time.perf_counter()
        result = registrar.register(source.points, target.points)
        wall = time.perf_counter() - start
        T_est = np.asarray(result.T_target_source, dtype=float)
        record = PairRecord(
            pair=number, target_index=target.index, source_index=source.index, target_stamp_ns=target.stamp_ns,
            source_stamp_ns=source.stamp_ns, time_gap_s=(source.stamp_ns - target.stamp_ns) * 1e-9,
            status=result.status, reason=result.reason, confidence=float(result.confidence),
            inliers=result.inliers, inlier_ratio=float(result.inlier_ratio),
            inlier_rmse=float(result.inlier_rmse) if np.isfinite(result.inlier_rmse) else None,
            num_correspondences=len(result.correspondences), seconds=float(result.seconds), wall_seconds=wall,
            timings={k: float(v) for k, v in result.timings.items()}, T_est=T_est.tolist(),
            p_correct=result.p_correct, accepted=bool(result.accepted))
        if inputs.source_poses is not None and inputs.target_poses is not None:
            T_gt = relative_transform(inputs.target_poses[pair.target], inputs.source_poses[pair.source])
            record.T_gt = T_gt.tolist()
            record.distance_m = float(np.linalg.norm(T_gt[:3, 3]))
            record.overlap = overlap_ratio(source.points, target.points, T_gt, overlap_radius, OVERLAP_SAMPLE)
            record.rre_deg, record.rte_m = rre_deg(T_est, T_gt), rte(T_est, T_gt)
            record.rmse_m = registration_rmse(T_est, T_gt, source.points)
            matches = result.correspondences
            if len(matches):
                record.gt_inlier_ratio = inlier_ratio(matches.source, matches.target, T_gt,
                                                      protocol.inlier_threshold)
            record.correct = bool(result.success and protocol.success(record.rre_deg, record.rte_m, record.rmse_m))
        yield record, result


def _stats(values: Sequence[float]) -> dict[str, float] | None:
    if not len(values):
        return None
    arr = np.asarray(values, dtype=float)
    return {"mean": float(arr.mean()), "median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)),
            "max": float(arr.max())}


def _recall_by(records: Sequence[PairRecord], key: str, edges: Sequence[float]) -> list[dict[str, Any]]:
    """Success rate per bin of ``key`` (distance_m or overlap); the last bin includes its upper edge."""
    values = [(getattr(r, key), r.correct) for r in records if getattr(r, key) is not None]
    bins = []
    for low, high in zip(edges, edges[1:]):
        last = high == edges[-1]
        inside = [correct for value, correct in values if low <= value < high or (last and value == high)]
        if inside:
            bins.append({"low": low, "high": None if math.isinf(high) else high, "pairs": len(inside),
                         "recall": sum(inside) / len(inside)})
    return bins


def summarize(records: Sequence[PairRecord], protocol: BenchmarkProtocol, inputs: EvalInputs) -> dict[str, Any]:
    """Registration recall (correct / all pairs), errors of the correct pairs, timings, and recall by bin."""
    evaluated = [r for r in records if r.T_gt is not None]
    correct = [r for r in evaluated if r.correct]
    registered = [r for r in records if r.status == "ok"]
    seconds = [r.wall_seconds for r in records]
    skipped = inputs.source.skipped_by_reason()
    if not inputs.single_topic:
        for reason, count in inputs.target.skipped_by_reason().items():
            skipped[reason] = skipped.get(reason, 0) + count
    return {
        "bag": inputs.bag, "storage": inputs.storage, "source_topic": inputs.source.topic,
        "target_topic": inputs.target.topic,
        "ground_truth": inputs.trajectory.label if inputs.trajectory else None,
        "pseudo_ground_truth": bool(inputs.trajectory and inputs.trajectory.pseudo),
        "protocol": asdict(protocol), "clouds": len(inputs.source.frames),
        "skipped_messages": sum(skipped.values()), "skipped_by_reason": skipped,
        "clouds_without_ground_truth": inputs.without_ground_truth,
        "ground_truth_skipped_messages": inputs.trajectory.skipped if inputs.trajectory else 0,
        "pairs": len(records), "registered": len(registered), "correct": len(correct),
        "registration_recall": len(correct) / len(evaluated) if evaluated else None,
        "rre_deg": _stats([r.rre_deg for r in correct]), "rte_m": _stats([r.rte_m for r in correct]),
        "rmse_m": _stats([r.rmse_m for r in correct]),
        "rre_deg_registered": _stats([r.rre_deg for r in registered if r.rre_deg is not None]),
        "rte_m_registered": _stats([r.rte_m for r in registered if r.rte_m is not None]),
        "seconds_per_pair": _stats(seconds), "bag_read_seconds": inputs.read_seconds,
        "bag_duration_s": inputs.duration_s,
        "recall_by_distance": _recall_by(evaluated, "distance_m", DISTANCE_EDGES),
        "recall_by_overlap": _recall_by(evaluated, "overlap", OVERLAP_EDGES),
    }


def write_tables(records: Sequence[PairRecord], summary: dict[str, Any], out_dir: Path) -> list[Path]:
    """pairs.csv, pairs.json (every field, transforms as 4x4 lists) and summary.json."""
    stages = sorted({s for r in records for s in r.timings})
    paths = [out_dir / "pairs.csv", out_dir / "pairs.json", out_dir / "summary.json"]
    with open(paths[0], "w", newline="", encoding="utf-8") as handle:
        columns = list(PairRecord.__dataclass_fields__)
        columns = [c for c in columns if c != "timings"] + [f"time_{s}" for s in stages]
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for record in records:
            writer.writerow({k: "" if v is None else v for k, v in record.row(stages).items()})
    paths[1].write_text(json.dumps([asdict(r) for r in records], indent=1), encoding="utf-8")
    paths[2].write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return paths


def _pair_colour(record: PairRecord) -> str:
    if record.status != "ok":
        return "tab:gray"
    return "tab:green" if record.correct else "tab:red"


def plot_trajectory(inputs: EvalInputs, pairs: Sequence[Pair], records: Sequence[PairRecord], path: Path) -> None:
    """Top view of the ground-truth trajectory with each pair drawn as a segment coloured by its outcome."""
    figure = Figure(figsize=(7, 7))
    axes = figure.subplots()
    positions = inputs.source_poses[:, :3, 3]
    targets = inputs.target_poses[:, :3, 3]
    axes.plot(positions[:, 0], positions[:, 1], "-", color="black", lw=1, label="trajectory")
    for pair, record in zip(pairs, records):
        a, b = targets[pair.target], positions[pair.source]
        axes.plot([a[0], b[0]], [a[1], b[1]], "-", color=_pair_colour(record), lw=2, alpha=0.8)
    for colour, label in (("tab:green", "correct"), ("tab:red", "wrong"), ("tab:gray", "failed")):
        axes.plot([], [], color=colour, lw=2, label=label)
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    title = inputs.trajectory.label if inputs.trajectory else "trajectory"
    axes.set_title(f"pairs on {title}")
    axes.legend(loc="best")
    figure.savefig(path, dpi=110, bbox_inches="tight")


def _error_panels(protocol: BenchmarkProtocol) -> list[tuple[str, float | None, str]]:
    return [("rre_deg", protocol.max_rre_deg, "RRE (deg)"), ("rte_m", protocol.max_rte, "RTE (m)"),
            ("rmse_m", protocol.max_rmse, "RMSE (m)")]


def plot_error_histograms(records: Sequence[PairRecord], protocol: BenchmarkProtocol, path: Path) -> None:
    """Histograms of RRE, RTE and RMSE of the registered pairs, with the protocol's bounds where it sets them."""
    registered = [r for r in records if r.status == "ok" and r.rre_deg is not None]
    figure = Figure(figsize=(14, 4))
    axes = figure.subplots(1, 3)
    for ax, (key, bound, unit) in zip(axes, _error_panels(protocol)):
        values = [getattr(r, key) for r in registered]
        if values:
            ax.hist(values, bins=30, color="tab:blue")
        if bound is not None:
            ax.axvline(bound, color="tab:red", ls="--", label=f"bound {bound:g}")
            ax.legend()
        ax.set_xlabel(unit)
        ax.set_ylabel("pairs")
    figure.suptitle(f"errors of {len(registered)} registered pairs ({protocol.name} protocol)")
    figure.savefig(path, dpi=110, bbox_inches="tight")


def plot_error_vs_distance(records: Sequence[PairRecord], protocol: BenchmarkProtocol, path: Path) -> None:
    """RRE, RTE and RMSE against the true distance between the scans, coloured by outcome."""
    shown = [r for r in records if r.rre_deg is not None]
    figure = Figure(figsize=(14, 4))
    axes = figure.subplots(1, 3)
    for ax, (key, bound, unit) in zip(axes, _error_panels(protocol)):
        ax.scatter([r.distance_m for r in shown], [getattr(r, key) for r in shown], s=12,
                   c=[_pair_colour(r) for r in shown])
        if bound is not None:
            ax.axhline(bound, color="tab:red", ls="--", lw=1)
        ax.set_xlabel("distance between scans (m)")
        ax.set_ylabel(unit)
    figure.savefig(path, dpi=110, bbox_inches="tight")


@dataclass
class OutputBag:
    """Topics of the output bag, and the bag's frame for world poses."""

    path: Path
    storage: str
    world_frame: str = "world"
    topics: dict[str, str] = field(default_factory=lambda: {
        "ground_truth": "/bag_eval/ground_truth", "estimate": "/bag_eval/estimate",
        "relative": "/bag_eval/relative", "correspondences": "/bag_eval/correspondences"})


def _write_result(bag: BagWriter, out: OutputBag, inputs: EvalInputs, pair: Pair, result: RegistrationResult) -> None:
    """One pair in the output bag: relative pose (target frame), estimated world pose, correspondences."""
    source, target = inputs.source.frames[pair.source], inputs.target.frames[pair.target]
    stamp = source.stamp_ns
    bag.write_pose(out.topics["relative"], stamp, target.frame_id, result.T_target_source)
    if inputs.target_poses is not None:
        bag.write_pose(out.topics["estimate"], stamp, out.world_frame,
                       inputs.target_poses[pair.target] @ np.asarray(result.T_target_source, dtype=float))
    bag.write_correspondences(out.topics["correspondences"], stamp, target.frame_id, result.correspondences,
                              result.inlier_mask)


def evaluate_bag(inputs: EvalInputs, pairs: Sequence[Pair], registrar: Registrar, protocol: BenchmarkProtocol,
                 out_dir: str | Path, overlap_radius: float, out_storage: str | None = None,
                 progress: bool = True) -> dict[str, Any]:
    """Run every pair and write tables, plots and the output bag into ``out_dir``; return the summary."""
    if not pairs:
        raise ValueError("the pair policy produced no pairs; check the policy options against the bag")
    if inputs.trajectory is None:
        raise ValueError("bag evaluation needs ground truth (a topic, a poses file or KISS-ICP)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = OutputBag(out_dir / "eval_bag", out_storage or inputs.storage)
    records: list[PairRecord] = []
    with BagWriter(out.path, out.storage) as bag:
        bag.set_custom_data("flat_ros.bag_eval.ground_truth", inputs.trajectory.label)
        for frame, pose in zip(inputs.source.frames, inputs.source_poses):
            bag.write_pose(out.topics["ground_truth"], frame.stamp_ns, out.world_frame, pose)
        bar = tqdm(total=len(pairs), unit="pair", disable=not progress, desc="bag-eval")
        for pair, (record, result) in zip(pairs, run_pairs(inputs, pairs, registrar, protocol, overlap_radius)):
            records.append(record)
            _write_result(bag, out, inputs, pair, result)
            bar.update(1)
            bar.set_postfix(recall=f"{sum(r.correct for r in records) / len(records):.2f}")
        bar.close()
    summary = summarize(records, protocol, inputs)
    summary["method"] = registrar.name
    summary["output_bag"] = str(out.path)
    summary["output_topics"] = out.topics
    write_tables(records, summary, out_dir)
    plot_trajectory(inputs, pairs, records, out_dir / "trajectory.png")
    plot_error_histograms(records, protocol, out_dir / "error_histograms.png")
    plot_error_vs_distance(records, protocol, out_dir / "error_vs_distance.png")
    return summary
