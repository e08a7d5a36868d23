"""torchrun worker of ``test_ddp.py``: one training step of the Trainer's distributed path, one pair per rank.

    torchrun --nproc_per_node 2 test/ddp_worker.py OUT_DIR

Rank r trains on sample index r, which is the trainer's own data order at step 0 (index = step * world_size +
rank). It runs ``Trainer.train_step`` (DistributedDataParallel averages the gradients over the ranks during the
backward pass, then Adam steps) and writes its loss, gradients and updated parameters to ``OUT_DIR/rank<r>.pt``.
The test imports ``train_config`` and ``parameter_gradients`` from here so that its single-process reference
builds exactly the same trainer.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import torch
import yaml

TINY_CONFIG = Path(__file__).resolve().parents[1] / "config" / "train_tiny.yaml"


def train_config() -> dict[str, Any]:
    """The tiny training config with gradient clipping off, so that the gradients compared are the raw mean."""
    with open(TINY_CONFIG, "r", encoding="utf-8") as handle:
        cfg = yaml.safe_load(handle)
    cfg["optim"]["grad_clip"] = 0.0
    return cfg


def parameter_gradients(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A copy of every parameter's gradient by name; zeros where the pair left a parameter unused."""
    return {name: (p.grad if p.grad is not None else torch.zeros_like(p)).detach().clone()
            for name, p in module.named_parameters()}


def main(out_dir: Path) -> None:
    """Join the torchrun job, take one step on this rank's pair and save what the test compares."""
    torch.set_num_threads(1)
    from flat_ros.training.distributed import shutdown_distributed
    from flat_ros.training.trainer import Trainer

    trainer = Trainer(train_config(), device="cpu", output_dir=str(out_dir / "run"), quiet=True)
    rank = trainer.ctx.rank
    losses = trainer.train_step(trainer.train_data[rank])
    torch.save({"world_size": trainer.ctx.world_size, "rank": rank, "loss": losses["loss"],
                "grads": parameter_gradients(trainer.objective),
                "params": {name: p.detach().clone() for name, p in trainer.objective.named_parameters()}},
               out_dir / f"rank{rank}.pt")
    shutdown_distributed()


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: torchrun --nproc_per_node 2 test/ddp_worker.py OUT_DIR")
    main(Path(sys.argv[1]))
