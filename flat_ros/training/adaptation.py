"""Self-supervised adaptation of a preset to a user's own recordings (``flat-ros adapt``).

For each recording: its scans are posed (a poses file, a pose topic, the directory's poses.txt or KISS-ICP; see
``flat_ros.data.sequences``), the last ``holdout`` share by time is held back (and of it only the scans farther
than ``holdout_radius_m`` from every training scan, so no held-back place was trained on), and pairs are mined
from each part by ``flat_ros.data.mining`` (pose-composed pseudo ground truth, refined and checked by ICP). The
network is fine-tuned from the preset's weights by the ordinary ``Trainer`` (progress bar, checkpoints, resume,
CPU / GPU / torchrun) on the mined pairs mixed with simulator pairs (``sim_ratio``) under the training recipe's
augmentation (outdoor: the recipe's yaw and tilt, none in the CPU default; indoor: any rotation). The held-back
pairs are scored by ``flat_ros.evaluation.benchmark`` with the starting weights, with the new weights and with
FPFH + RANSAC.

Layout of ``out``: ``pairs/train`` and ``pairs/val`` (pairs format), ``data.json`` (the mining account),
``training/`` (the trainer's run: checkpoints, metrics, ``last_state.pt`` for resume), ``weights.safetensors``,
``report.json`` and ``report.md``.
"""
from __future__ import annotations

import json
import math
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import yaml
from scipy.spatial import cKDTree

from flat_ros.config import find_config_file, load_config, resolve_weights
from flat_ros.data.mining import FitChecks, MinedPairs, mine_pairs, write_pairs_dir
from flat_ros.data.sequences import ScanSequence, load_sequence
from flat_ros.evaluation.benchmark import PairRecord, load_pairs, run_benchmark
from flat_ros.registration.factory import build_registrar

DATA_FILE = "data.json"
WEIGHTS_FILE = "weights.safetensors"
#: The training recipe an adaptation starts from, by the kind of the preset.
RECIPES = {"outdoor": "train_outdoor_real_gentle", "indoor": "train_indoor_finetune"}
#: The report's summaries of the held-back pairs (report.json keys) and their rows in report.md.
SUMMARIES = {"before": "FLAT before", "after": "FLAT after",
             "before_network": "FLAT before, network alone (search off)",
             "after_network": "FLAT after, network alone (search off)", "fpfh_ransac": "FPFH + RANSAC"}
#: Held-back pairs the trainer validates on while it runs (the report scores all of them).
TRAINER_VAL_PAIRS = 8


@dataclass
class SourceSpec:
    """One recording: a bag or a scan directory, and how to read and pose it."""

    path: str
    topic: str | None = None
    pose_topic: str | None = None
    poses_file: str | None = None
    times: str | None = None
    kiss_icp: bool = False
    indices: list[int] | None = None


@dataclass
class AdaptSettings:
    """Everything ``adapt`` needs besides the recordings; each field has the command's default."""

    preset: str = "outdoor"
    steps: int = 1000
    init_weights: str | None = None
    train_config: str | None = None
    sim_ratio: float = 0.5
    lr: float | None = None
    separation_m: tuple[float, float] = (5.0, 30.0)
    revisit_min_gap_s: float = 30.0
    max_pairs: int = 300
    max_holdout_pairs: int = 60
    holdout: float = 0.2
    holdout_radius_m: float = 10.0
    seed: int = 0
    device: str = "auto"
    num_workers: int = 1
    checks: FitChecks = field(default_factory=FitChecks)

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"--steps must be at least 1, got {self.steps}")
        if not 0.0 < self.holdout < 1.0:
            raise ValueError(f"--holdout must be a share in (0, 1), got {self.holdout}")
        if not self.holdout_radius_m >= 0.0:
            raise ValueError(f"--holdout-radius must be >= 0 m, got {self.holdout_radius_m}")
        if self.lr is not None and not self.lr > 0:
            raise ValueError(f"--lr must be positive, got {self.lr}")

    @property
    def kind(self) -> str:
        """'indoor' for the indoor presets, else 'outdoor' (the benchmark protocols follow the same rule)."""
        return "indoor" if Path(self.preset).stem.startswith("indoor") else "outdoor"


@dataclass
class HoldoutSplit:
    """Recording numbers of the training scans and of the held-back scans, and the held-back scans dropped
    for lying within the radius of a training scan."""

    train: list[int]
    holdout: list[int]
    dropped_near_train: int


def split_holdout(sequence: ScanSequence, share: float, radius_m: float) -> HoldoutSplit:
    """The last ``share`` of ``sequence`` by time is held back, less its scans within ``radius_m`` of a training
    scan; the rest trains."""
    if sequence.poses is None:
        raise ValueError(f"{sequence.name}: the scans have no poses")
    stamps = sequence.stamps_s
    cut = stamps[0] + (1.0 - share) * (stamps[-1] - stamps[0])
    late = stamps > cut if len(stamps) > 1 else np.zeros(1, dtype=bool)
    train = np.flatnonzero(~late)
    late_at = np.flatnonzero(late)
    positions = sequence.poses[:, :3, 3]
    if len(late_at) and radius_m > 0:
        distance, _ = cKDTree(positions[train]).query(positions[late_at], k=1)
        kept = late_at[distance > radius_m]
    else:
        kept = late_at
    numbers = sequence.indices
    return HoldoutSplit([int(numbers[k]) for k in train], [int(numbers[k]) for k in kept],
                        int(len(late_at) - len(kept)))


def _mine(sequence: ScanSequence, numbers: Sequence[int], settings: AdaptSettings, max_pairs: int,
          seed: int) -> MinedPairs:
    """Mine pairs among the scans numbered ``numbers``; the returned pairs carry recording numbers."""
    position = {int(n): k for k, n in enumerate(sequence.indices)}
    mined = mine_pairs(sequence.scans, sequence.poses, [position[n] for n in numbers], sequence.stamps_s,
                       settings.separation_m, settings.revisit_min_gap_s, max_pairs, seed, settings.checks)
    for pair in mined.pairs:
        pair.source_index = int(sequence.indices[pair.source_index])
        pair.target_index = int(sequence.indices[pair.target_index])
    return mined


class _ByNumber:
    """A sequence's scans looked up by their recording number (what ``write_pairs_dir`` indexes with)."""

    def __init__(self, sequence: ScanSequence) -> None:
        self.scans = {int(n): scan for n, scan in zip(sequence.indices, sequence.scans)}

    def __getitem__(self, number: int) -> np.ndarray:
        return self.scans[int(number)]

    def __len__(self) -> int:
        return len(self.scans)


def prepare_data(sources: Sequence[SourceSpec], out: Path, settings: AdaptSettings,
                 log: Callable[[str], None] = print) -> dict[str, Any]:
    """Read, split and mine every recording; write ``out/pairs/{train,val}`` and ``out/data.json``; return the
    data summary. Raises ValueError when no training or no held-back pair survives, saying what to change."""
    train_batches, val_batches, summary = [], [], []
    names: dict[str, int] = {}
    for number, spec in enumerate(sources):
        sequence = load_sequence(spec.path, spec.topic, spec.pose_topic, spec.poses_file, spec.times, spec.kiss_icp,
                                 spec.indices)
        names[sequence.name] = names.get(sequence.name, 0) + 1
        name = sequence.name if names[sequence.name] == 1 else f"{sequence.name}_{names[sequence.name]}"
        split = split_holdout(sequence, settings.holdout, settings.holdout_radius_m)
        log(f"{name}: {len(sequence.scans)} scans posed by {sequence.pose_source}; {len(split.train)} train, "
            f"{len(split.holdout)} held back ({split.dropped_near_train} more within {settings.holdout_radius_m} m "
            f"of a training scan left out); mining pairs...")
        train = _mine(sequence, split.train, settings, settings.max_pairs, settings.seed + 2 * number)
        val = _mine(sequence, split.holdout, settings, settings.max_holdout_pairs, settings.seed + 2 * number + 1)
        log(f"{name}: train pairs {train.counts()}; held-back pairs {val.counts()}")
        scans = _ByNumber(sequence)
        train_batches.append((name, scans, train))
        val_batches.append((name, scans, val))
        summary.append({"name": name, "source": spec.path, "origin": sequence.origin, "scans": len(sequence.scans),
                        "pose_source": sequence.pose_source, "pseudo_poses": sequence.pseudo,
                        "skipped_messages": sequence.skipped, "train_scans": len(split.train),
                        "holdout_scans": len(split.holdout), "holdout_dropped_near_train": split.dropped_near_train,
                        "train_pairs": train.counts(), "holdout_pairs": val.counts()})
    category = f"{settings.kind}-adapt"
    train_count = sum(len(mined.pairs) for _, _, mined in train_batches)
    val_count = sum(len(mined.pairs) for _, _, mined in val_batches)
    if not train_count:
        raise ValueError("no training pair passed the fit checks; record a longer sequence, widen --separation, "
                         "or give better poses (--poses)")
    if not val_count:
        raise ValueError("no held-back pair passed the fit checks; raise --holdout, lower --holdout-radius or "
                         "widen --separation")
    write_pairs_dir(out / "pairs" / "train", train_batches, category)
    write_pairs_dir(out / "pairs" / "val", val_batches, category)
    data = {"sequences": summary, "train_pairs": train_count, "holdout_pairs": val_count,
            "settings": {"separation_m": list(settings.separation_m), "revisit_min_gap_s": settings.revisit_min_gap_s,
                         "max_pairs": settings.max_pairs, "max_holdout_pairs": settings.max_holdout_pairs,
                         "holdout": settings.holdout, "holdout_radius_m": settings.holdout_radius_m,
                         "fit_checks": asdict(settings.checks)}}
    (out / DATA_FILE).write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    return data


def training_config(settings: AdaptSettings, out: Path, holdout_pairs: int) -> dict[str, Any]:
    """The trainer's config: the kind's recipe with the mined pairs (mixed with simulator pairs) as its data."""
    recipe = find_config_file(settings.train_config or RECIPES[settings.kind])
    with open(recipe, "r", encoding="utf-8") as handle:
        cfg = yaml.safe_load(handle)
    cfg["preset"] = settings.preset
    cfg["output_dir"] = str(out / "training")
    cfg["seed"] = int(cfg.get("seed", 0)) + settings.seed
    data = cfg["data"]
    data.update(source="pairs", data_dir=str(out / "pairs"), kind=settings.kind, sim_ratio=settings.sim_ratio,
                val_pairs=min(holdout_pairs, TRAINER_VAL_PAIRS), num_workers=settings.num_workers, augment=True)
    if settings.kind == "outdoor":
        data.setdefault("augment_yaw_deg", 180.0)
        data.setdefault("augment_tilt_deg", 3.0)
    else:
        data["augment_max_rotation_deg"] = 180.0
    optim = cfg["optim"]
    if settings.lr is not None:
        optim["lr"] = settings.lr
    optim["steps_per_epoch"] = min(int(optim["steps_per_epoch"]), settings.steps)
    optim["epochs"] = math.ceil(settings.steps / optim["steps_per_epoch"])
    cfg["training"]["snapshot_every"] = 0
    cfg["training"]["checkpoint_every"] = min(int(cfg["training"]["checkpoint_every"]), settings.steps)
    return cfg


def _summary(records: Sequence[PairRecord]) -> dict[str, Any]:
    """pairs, recall, mean RRE / RTE over the registered pairs, median seconds."""
    ok = [r for r in records if r.success]
    return {"pairs": len(records), "registered": len(ok), "recall": len(ok) / len(records) if records else None,
            "rre_deg": float(np.mean([r.rre for r in ok])) if ok else None,
            "rte_m": float(np.mean([r.rte for r in ok])) if ok else None,
            "median_seconds": float(np.median([r.seconds for r in records])) if records else None}


def evaluate(out: Path, settings: AdaptSettings, init_weights: Path | None) -> dict[str, Any]:
    """Score the held-back pairs: FLAT before (``init_weights``) and after (``out/weights.safetensors``), each as
    the preset runs it and as the network alone (``*_network``: the first estimate, no search, whose classical
    and bird's-eye candidates would not change with the weights), and FPFH + RANSAC; write the per-pair records
    to ``out/holdout_records.json``; return the five summaries."""
    pairs = load_pairs(out / "pairs" / "val")
    weights = {"before": str(init_weights) if init_weights else None, "after": str(out / WEIGHTS_FILE)}
    records = {"fpfh_ransac": run_benchmark(pairs, [build_registrar("fpfh_ransac", settings.preset)])}
    for when, path in weights.items():
        records[when] = run_benchmark(pairs, [build_registrar("flat", settings.preset, path, settings.device)])
        records[f"{when}_network"] = run_benchmark(pairs, [build_registrar(
            "flat", settings.preset, path, settings.device, time_budget_s=0.0)])
    (out / "holdout_records.json").write_text(
        json.dumps({k: [r.to_json() for r in v] for k, v in records.items()}, indent=1) + "\n", encoding="utf-8")
    return {k: _summary(v) for k, v in records.items()}


def _cell(value: Any, digits: int, percent: bool = False) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.1f}" if percent else f"{value:.{digits}f}"


def report_markdown(report: dict[str, Any]) -> str:
    """The human-readable report: before / after / FPFH on the held-back pairs, then the data account."""
    lines = [f"# flat-ros adapt: {report['preset']}", "",
             f"{report['training']['steps']} fine-tuning steps from `{report['init_weights']}` "
             f"(simulator share {report['training']['sim_ratio']}); held-back pairs: "
             f"{report['data']['holdout_pairs']}, training pairs: {report['data']['train_pairs']}.", "",
             "| method | pairs | registered | recall (%) | RRE (deg) | RTE (m) | median s / pair |",
             "|---|---|---|---|---|---|---|"]
    for key, label in SUMMARIES.items():
        row = report[key]
        lines.append(f"| {label} | {row['pairs']} | {row['registered']} | {_cell(row['recall'], 1, True)} | "
                     f"{_cell(row['rre_deg'], 2)} | {_cell(row['rte_m'], 3)} | {_cell(row['median_seconds'], 2)} |")
    lines += ["", "Registered: RRE and RTE within the protocol of the pairs' category "
                  f"({report['protocol']}); RRE / RTE are means over the registered pairs.", "",
              "## Data", "", "| recording | scans | poses | train scans | held back (dropped near train) | "
              "train pairs: candidates / refined / kept | held-back pairs: candidates / refined / kept | "
              "rejected (train + held back) |", "|---|---|---|---|---|---|---|---|"]
    for seq in report["data"]["sequences"]:
        train, val = seq["train_pairs"], seq["holdout_pairs"]
        rejected = {k: train["rejected"][k] + val["rejected"][k] for k in train["rejected"]}
        lines.append(f"| {seq['name']} | {seq['scans']} | {seq['pose_source']} | {seq['train_scans']} | "
                     f"{seq['holdout_scans']} ({seq['holdout_dropped_near_train']}) | {train['candidates']} / "
                     f"{train['refined']} / {train['kept']} | {val['candidates']} / {val['refined']} / {val['kept']} "
                     f"| {', '.join(f'{k} {v}' for k, v in rejected.items() if v) or 'none'} |")
    lines += ["", "Candidates beyond the pair caps are not refined (counted as not_refined_over_max_pairs in "
                  "report.json). Pseudo ground truth: the poses composed and refined by ICP, not surveyed truth."]
    return "\n".join(lines) + "\n"


def adapt(sources: Sequence[SourceSpec], out: str | Path, settings: AdaptSettings, resume: bool = False,
          log: Callable[[str], None] = print) -> dict[str, Any]:
    """The whole adaptation (see the module notes); returns the report that ``out/report.json`` holds.

    With ``resume`` an existing ``out`` continues: its mined pairs are reused and training resumes from its
    last checkpoint. Under torchrun only rank 0 mines and evaluates; every rank trains.
    """
    from flat_ros.registration.flat_registrar import select_device
    from flat_ros.training.distributed import init_distributed
    from flat_ros.training.trainer import LAST_WEIGHTS, Trainer

    if not sources:
        raise ValueError("adapt needs at least one recording")
    out = Path(out)
    init_weights = resolve_weights(load_config(settings.preset), settings.init_weights)
    if init_weights is not None and not init_weights.is_file():
        raise FileNotFoundError(f"initial weights '{init_weights}' do not exist")
    ctx = init_distributed(select_device(settings.device))
    if ctx.is_main:
        if (out / DATA_FILE).is_file() and resume:
            data = json.loads((out / DATA_FILE).read_text(encoding="utf-8"))
            log(f"reusing the pairs mined in {out}")
        elif (out / "pairs").exists():
            raise ValueError(f"{out} already holds an adaptation's pairs; pass --resume to continue it, or choose "
                             f"a new --out")
        else:
            data = prepare_data(sources, out, settings, log)
    if ctx.world_size > 1:
        import torch.distributed as dist
        dist.barrier()
        if not ctx.is_main:
            data = json.loads((out / DATA_FILE).read_text(encoding="utf-8"))
    cfg = training_config(settings, out, int(data["holdout_pairs"]))
    trainer = Trainer(cfg, device=settings.device, resume=resume, max_steps=settings.steps,
                      init_weights=init_weights)
    summary = trainer.fit()
    if not ctx.is_main:
        return {}
    shutil.copyfile(Path(cfg["output_dir"]) / LAST_WEIGHTS, out / WEIGHTS_FILE)
    log(f"trained {summary['steps']} steps in {summary['wall_seconds']:.0f} s; scoring the held-back pairs...")
    report = {"preset": settings.preset, "init_weights": str(init_weights) if init_weights else "untrained",
              "weights": str(out / WEIGHTS_FILE), "protocol": "3DMatch" if settings.kind == "indoor" else "KITTI",
              **evaluate(out, settings, init_weights), "data": data,
              "training": {"steps": summary["steps"], "wall_seconds": summary["wall_seconds"],
                           "sim_ratio": settings.sim_ratio, "lr": cfg["optim"]["lr"],
                           "augmentation": {k: v for k, v in cfg["data"].items() if k.startswith("augment")},
                           "final_loss": summary["final_loss"], "validation": summary["validation"]}}
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    (out / "report.md").write_text(report_markdown(report), encoding="utf-8")
    return report
