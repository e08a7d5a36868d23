"""``flat-ros train --config config/train_<preset>.yaml``: train FLAT (one process, or many under torchrun)."""
from __future__ import annotations

import argparse
import json

import yaml

NAME = "train"
HELP = "train FLAT from a training config (CPU or GPU; multi-process with torchrun)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("--config", required=True, help="training config YAML (config/train_indoor.yaml)")
    parser.add_argument("--out", default=None, help="output directory (default: the config's output_dir)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last_state.pt when present")
    parser.add_argument("--init-weights", default=None,
                        help="start from these weights (fresh optimiser), e.g. flat_ros/weights/indoor.safetensors")
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in total")
    parser.add_argument("--epochs", type=int, default=None, help="override optim.epochs")
    parser.add_argument("--steps-per-epoch", type=int, default=None, help="override optim.steps_per_epoch")


def run(args: argparse.Namespace) -> int:
    """Train and print a one-line JSON summary."""
    from flat_ros.training.trainer import Trainer

    with open(args.config, "r", encoding="utf-8") as handle:
        train_cfg = yaml.safe_load(handle)
    if args.epochs is not None:
        train_cfg["optim"]["epochs"] = args.epochs
    if args.steps_per_epoch is not None:
        train_cfg["optim"]["steps_per_epoch"] = args.steps_per_epoch
    trainer = Trainer(train_cfg, device=args.device, output_dir=args.out, resume=args.resume,
                      max_steps=args.max_steps, init_weights=args.init_weights)
    summary = trainer.fit()
    if trainer.ctx.is_main:
        print(json.dumps(summary))
    return 0
