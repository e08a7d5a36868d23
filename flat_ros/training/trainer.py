"""Training loop: on-the-fly data, Adam with per-epoch decay, checkpoints with exact resume, validation each
epoch, CSV (and TensorBoard when installed) logging, mixed precision on CUDA, and multi-process data parallel
training under torchrun.

Data order is a pure function of the global step (sample index = step * world_size + rank), and every random
choice made for a sample is seeded from its index, so resuming from a checkpoint replays exactly the same stream.
"""
from __future__ import annotations

import csv
import json
import pickle
import platform
import time
from pathlib import Path
from typing import Any, Iterator

import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from flat_ros.config import load_config
from flat_ros.model.checkpoint import load_weights, save_weights
from flat_ros.model.flat import FLAT
from flat_ros.registration.flat_registrar import select_device
from flat_ros.training.distributed import DistContext, init_distributed, shutdown_distributed
from flat_ros.training.objective import TrainingObjective
from flat_ros.training.samples import build_pair_dataset, to_device
from flat_ros.training.validation import validate

STATE_FILE = "last_state.pt"
LAST_WEIGHTS = "last.safetensors"
BEST_WEIGHTS = "best.safetensors"
#: Sub-directory of the run holding the weights of every ``training.snapshot_every``-th step (step_N.safetensors), so
#: checkpoints can be chosen afterwards on a larger selection set than the run's validation pairs.
SNAPSHOT_DIR = "snapshots"
#: Files a run leaves in its output directory besides the state; finding them without the state stops a resume.
RUN_FILES = (LAST_WEIGHTS, BEST_WEIGHTS, "train_metrics.csv", "val_metrics.csv")


class Trainer:
    """Owns the model, optimiser and data stream of one training run (one process of a torchrun job)."""

    def __init__(self, train_cfg: dict[str, Any], device: str = "auto", output_dir: str | None = None,
                 resume: bool = False, max_steps: int | None = None, quiet: bool = False,
                 init_weights: str | Path | None = None) -> None:
        self.train_cfg = train_cfg
        self.cfg = load_config(train_cfg["preset"], train_cfg.get("overrides"))  # optional preset overrides
        self.ctx: DistContext = init_distributed(select_device(device))
        self.device = self.ctx.device
        self.output_dir = Path(output_dir or train_cfg["output_dir"])
        self.quiet = quiet or not self.ctx.is_main
        optim = train_cfg["optim"]
        self.steps_per_epoch = int(optim["steps_per_epoch"])
        self.total_steps = int(optim["epochs"]) * self.steps_per_epoch
        if max_steps is not None:
            self.total_steps = min(self.total_steps, int(max_steps))
        torch.manual_seed(int(train_cfg["seed"]))  # identical initial weights on every rank
        self.model = FLAT(self.cfg).to(self.device)
        self.objective = TrainingObjective(self.model, self.cfg, train_cfg["training"]).to(self.device)
        self.module: torch.nn.Module = self.objective
        if self.ctx.world_size > 1:
            self.module = DistributedDataParallel(self.objective, find_unused_parameters=True,
                                                  device_ids=[self.device.index] if self.device.type == "cuda"
                                                  else None)
        self.optimizer = torch.optim.Adam(self.objective.parameters(), lr=float(optim["lr"]),
                                          weight_decay=float(optim["weight_decay"]))
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=float(optim["lr_decay"]))
        self.use_amp = bool(optim.get("amp", False)) and self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.step = 0
        self.best_recall = -1.0
        self.wall_seconds = 0.0
        if init_weights is not None:
            # Fine-tuning / continuing from a weights file (e.g. the shipped ones): weights only, a fresh optimiser.
            load_weights(init_weights, self.model, self.cfg)
        if resume:
            self._resume(self.output_dir / STATE_FILE)
        self.train_data = build_pair_dataset(self.cfg, train_cfg, split="train")
        self.val_data = build_pair_dataset(self.cfg, train_cfg, split="val")
        self._writer = self._tensorboard()

    # ---- state -------------------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        return {"model": self.objective.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "scaler": self.scaler.state_dict(), "step": self.step,
                "best_recall": self.best_recall, "wall_seconds": self.wall_seconds,
                "torch_rng": torch.get_rng_state()}

    def _resume(self, path: Path) -> None:
        """Continue from ``path``. A directory without any run output starts a new run (so a restart loop may
        always pass --resume); one holding a run's outputs but no state is an error, because starting over there
        would silently mix two runs in one set of logs and weights."""
        if path.is_file():
            self._load_state(path)
            return
        leftovers = [name for name in RUN_FILES if (self.output_dir / name).exists()]
        if leftovers:
            raise FileNotFoundError(f"cannot resume: {path} does not exist but {self.output_dir} holds a run's "
                                    f"outputs ({', '.join(leftovers)}); use a new output directory, or delete "
                                    f"those files to start over")

    def _load_state(self, path: Path) -> None:
        try:
            state = torch.load(path, map_location=self.device, weights_only=True)
        except (RuntimeError, pickle.UnpicklingError, EOFError, OSError) as error:
            raise ValueError(f"cannot resume: {path} is not a readable training state (truncated, corrupt, or "
                             f"holding objects other than tensors and plain values): {error}") from error
        expected = list(self._state())
        missing = [key for key in expected if key not in state] if isinstance(state, dict) else expected
        if missing:
            raise ValueError(f"cannot resume: {path} is not a training state written by this trainer "
                             f"(missing {missing})")
        try:
            self.objective.load_state_dict(state["model"])
        except RuntimeError as error:
            raise ValueError(f"cannot resume: {path} was written for a different model configuration: "
                             f"{error}") from error
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        self.best_recall = float(state["best_recall"])
        self.wall_seconds = float(state["wall_seconds"])
        torch.set_rng_state(state["torch_rng"].cpu())
        if self.ctx.is_main:
            self._truncate_logs()

    def _truncate_logs(self) -> None:
        """Drop metric rows logged after the restored step (written before a crash), so a resumed run's CSVs
        hold each step once."""
        for kind in ("train", "val"):
            path = self.output_dir / f"{kind}_metrics.csv"
            if not path.is_file():
                continue
            with open(path, newline="", encoding="utf-8") as handle:
                rows = list(csv.reader(handle))
            kept = rows[:1] + [row for row in rows[1:] if row and int(row[0]) <= self.step]
            if len(kept) != len(rows):
                with open(path, "w", newline="", encoding="utf-8") as handle:
                    csv.writer(handle).writerows(kept)

    def save_checkpoint(self) -> None:
        """Write the resumable state and the current weights (rank 0 only; atomic replace)."""
        if not self.ctx.is_main:
            return
        self.output_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.output_dir / (STATE_FILE + ".tmp")
        torch.save(self._state(), tmp)
        tmp.replace(self.output_dir / STATE_FILE)
        save_weights(self.output_dir / LAST_WEIGHTS, self.model, self.cfg, self.provenance())

    def save_snapshot(self) -> None:
        """Keep the current weights as ``snapshots/step_<step>.safetensors`` (rank 0 only)."""
        if not self.ctx.is_main:
            return
        (self.output_dir / SNAPSHOT_DIR).mkdir(parents=True, exist_ok=True)
        save_weights(self.output_dir / SNAPSHOT_DIR / f"step_{self.step}.safetensors", self.model, self.cfg,
                     self.provenance())

    def provenance(self) -> dict[str, Any]:
        """What a model card needs to say about how these weights were made."""
        return {"steps": self.step, "wall_seconds": round(self.wall_seconds, 1), "world_size": self.ctx.world_size,
                "device": str(self.device), "machine": f"{platform.machine()} {platform.processor()}".strip(),
                "data": self.train_cfg["data"], "optim": self.train_cfg["optim"],
                "best_val_recall": self.best_recall}

    # ---- logging -----------------------------------------------------------------------------------------
    def _tensorboard(self) -> Any:
        if not self.ctx.is_main:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return None
        return SummaryWriter(str(self.output_dir / "tensorboard"))

    def _log(self, kind: str, values: dict[str, float]) -> None:
        if not self.ctx.is_main:
            return
        self.output_dir.mkdir(parents=True, exist_ok=True)
        path = self.output_dir / f"{kind}_metrics.csv"
        row = {"step": self.step, "time": round(time.time(), 3), **{k: round(float(v), 6) for k, v in values.items()}}
        new = not path.exists()
        with open(path, "a", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(f"{kind}/{key}", float(value), self.step)

    # ---- training ----------------------------------------------------------------------------------------
    def _stream(self) -> Iterator[dict[str, Any]]:
        indices = [s * self.ctx.world_size + self.ctx.rank for s in range(self.step, self.total_steps)]
        workers = int(self.train_cfg["data"].get("num_workers", 0))
        loader = DataLoader(self.train_data, batch_size=None, sampler=indices, num_workers=workers,
                            persistent_workers=False, prefetch_factor=2 if workers else None)
        yield from loader

    def train_step(self, sample: dict[str, Any]) -> dict[str, float]:
        """One optimisation step on one pair (gradients averaged over ranks by DDP)."""
        self.module.train()
        sample = to_device(sample, self.device)
        self.optimizer.zero_grad(set_to_none=True)
        with torch.autocast(device_type=self.device.type, enabled=self.use_amp):
            losses = self.module(sample)
        loss = losses["loss"]
        if not torch.isfinite(loss):
            raise RuntimeError(f"non-finite loss at step {self.step} on sample {sample.get('id')}")
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        clip = float(self.train_cfg["optim"].get("grad_clip", 0))
        if clip > 0:
            torch.nn.utils.clip_grad_norm_(self.objective.parameters(), clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        return {k: float(v.detach()) for k, v in losses.items()}

    def run_validation(self) -> dict[str, float]:
        """Registration metrics on the validation pairs (rank 0)."""
        metrics = validate(self.model, self.cfg, self.val_data, self.device)
        self._log("val", metrics)
        recall = metrics.get("registration_recall", 0.0)
        if recall >= self.best_recall and self.ctx.is_main:
            self.best_recall = recall
            self.output_dir.mkdir(parents=True, exist_ok=True)
            save_weights(self.output_dir / BEST_WEIGHTS, self.model, self.cfg, self.provenance())
        return metrics

    def fit(self) -> dict[str, Any]:
        """Train until ``total_steps``, validating and checkpointing as configured; returns a summary."""
        every = int(self.train_cfg["training"]["checkpoint_every"])
        snapshot_every = int(self.train_cfg["training"].get("snapshot_every", 0))
        log_every = int(self.train_cfg["training"]["log_every"])
        bar = tqdm(total=self.total_steps, initial=self.step, disable=self.quiet, dynamic_ncols=True)
        running: dict[str, float] = {}
        last_val: dict[str, float] = {}
        tick = time.perf_counter()
        for sample in self._stream():
            values = self.train_step(sample)
            self.step += 1
            now = time.perf_counter()
            self.wall_seconds += now - tick
            tick = now
            running = {k: 0.9 * running.get(k, v) + 0.1 * v for k, v in values.items()}
            bar.update(1)
            bar.set_postfix({k: f"{running[k]:.3f}" for k in ("loss", "inlier_ratio") if k in running})
            if self.step % log_every == 0:
                self._log("train", {**values, "lr": self.optimizer.param_groups[0]["lr"]})
            if self.step % self.steps_per_epoch == 0:
                self.scheduler.step()
                if self.ctx.is_main:
                    last_val = self.run_validation()
                if not self.quiet:
                    rounded = {k: round(v, 4) for k, v in last_val.items()}
                    bar.write(f"step {self.step}: validation {json.dumps(rounded)}")
            if self.step % every == 0:
                self.save_checkpoint()
            if snapshot_every and self.step % snapshot_every == 0:
                self.save_snapshot()
        bar.close()
        if self.ctx.is_main and self.total_steps % self.steps_per_epoch != 0:
            last_val = self.run_validation()
        self.save_checkpoint()
        if self._writer is not None:
            self._writer.close()
        shutdown_distributed()
        return {"steps": self.step, "wall_seconds": self.wall_seconds, "validation": last_val,
                "output_dir": str(self.output_dir),
                "final_loss": running.get("loss")}
