"""The trainer on the tiny config: the ``flat-ros train`` command end to end, its CSV logs and checkpoints, exact
resume, and clear errors for a missing or corrupt training state on --resume."""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest
import torch
import yaml

from flat_ros.cli import main
from flat_ros.config import load_config
from flat_ros.data.simulator import simulate_pair
from flat_ros.model.checkpoint import load_weights, read_metadata
from flat_ros.model.flat import FLAT
from flat_ros.registration.flat_registrar import FlatRegistrar
from flat_ros.training.trainer import BEST_WEIGHTS, LAST_WEIGHTS, SNAPSHOT_DIR, STATE_FILE, Trainer

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "config" / "train_tiny.yaml"
#: What the ``tiny_run`` fixture yields: the finished child process and its output directory.
Run = tuple[subprocess.CompletedProcess, Path]
VALIDATION_KEYS = {"inlier_ratio", "feature_matching_recall", "registration_recall", "median_rre", "median_rte"}


def _tiny(**optim: Any) -> dict[str, Any]:
    """The tiny training config, with ``optim`` entries replaced."""
    with open(TINY, "r", encoding="utf-8") as handle:
        cfg = yaml.safe_load(handle)
    cfg["optim"].update(optim)
    return cfg


def _rows(path: Path) -> list[dict[str, float]]:
    with open(path, "r", encoding="utf-8", newline="") as handle:
        return [{key: float(value) for key, value in row.items()} for row in csv.DictReader(handle)]


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """One torch thread, as on a shared machine (and so that runs in this process are reproducible)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """``flat-ros train --config config/train_tiny.yaml --out DIR`` run as users run it (a child process); it must
    exit 0 for the tests that read its outputs to mean anything."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    script = Path(sys.executable).parent / "flat-ros"
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "flat_ros.cli"]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    done = subprocess.run([*command, "train", "--config", str(TINY), "--out", str(out), "--device", "cpu"],
                          env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"flat-ros train failed ({done.returncode}):\n{done.stderr[-3000:]}"
    return done, out


def test_train_command_prints_a_json_summary(tiny_run: Run) -> None:
    """The last line of stdout is the run's summary: steps, output directory, last validation, final loss."""
    done, out = tiny_run
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 4
    assert Path(summary["output_dir"]) == out
    assert set(summary["validation"]) == VALIDATION_KEYS
    assert math.isfinite(summary["final_loss"]) and summary["final_loss"] > 0
    assert summary["wall_seconds"] > 0


def test_metrics_csv_rows(tiny_run: Run) -> None:
    """A train row per step (log_every 1) with the loss terms and the decayed learning rate; a validation row per
    epoch with metrics in their ranges."""
    _, out = tiny_run
    cfg = _tiny()
    optim = cfg["optim"]
    train = _rows(out / "train_metrics.csv")
    assert [row["step"] for row in train] == [1, 2, 3, 4]
    for row in train:
        assert {"loss", "coarse", "fine", "overlap", "inlier_ratio", "lr"} <= row.keys()
        assert all(math.isfinite(value) for value in row.values())
        assert row["loss"] > 0 and 0.0 <= row["inlier_ratio"] <= 1.0
        epoch = int(row["step"] - 1) // optim["steps_per_epoch"]
        assert row["lr"] == pytest.approx(optim["lr"] * optim["lr_decay"] ** epoch, rel=1e-5)
    val = _rows(out / "val_metrics.csv")
    assert [row["step"] for row in val] == [2, 4]
    for row in val:
        assert VALIDATION_KEYS <= row.keys()
        for key in ("inlier_ratio", "feature_matching_recall", "registration_recall"):
            assert 0.0 <= row[key] <= 1.0
        assert 0.0 <= row["median_rre"] <= 180.0 and row["median_rte"] >= 0.0


def test_checkpoints_load_into_the_model_and_the_registrar(tiny_run: Run) -> None:
    """last/best weights load with load_weights and FlatRegistrar(weights=...), and hold the weights of the
    resumable state (read with weights_only=True)."""
    _, out = tiny_run
    for name in (STATE_FILE, LAST_WEIGHTS, BEST_WEIGHTS):
        assert (out / name).is_file(), name
    state = torch.load(out / STATE_FILE, weights_only=True)
    assert state["step"] == 4
    cfg = load_config("indoor", _tiny()["overrides"])
    model = FLAT(cfg)
    meta = load_weights(out / LAST_WEIGHTS, model, cfg)
    assert meta["provenance"]["steps"] == 4
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, state["model"][f"model.{name}"]), name
    assert read_metadata(out / BEST_WEIGHTS)["provenance"]["steps"] in (2, 4)
    # snapshot_every 3 over 4 steps: the weights of step 3 alone are kept for checkpoint selection
    assert sorted(p.name for p in (out / SNAPSHOT_DIR).iterdir()) == ["step_3.safetensors"]
    assert read_metadata(out / SNAPSHOT_DIR / "step_3.safetensors")["provenance"]["steps"] == 3
    registrar = FlatRegistrar("indoor", weights=out / BEST_WEIGHTS, device="cpu",
                              overrides={"preprocessing": {"max_points": 300}})
    assert registrar.trained
    pair = simulate_pair("indoor", 900_000, (0.5, 0.9))
    result = registrar.register(pair.source, pair.target)
    assert result.T_target_source.shape == (4, 4) and np.isfinite(result.T_target_source).all()


def test_init_weights_starts_from_a_weights_file(tiny_run: Run, tmp_path: Path) -> None:
    """--init-weights loads a weights file into the model before training (fresh optimiser, step 0)."""
    _, out = tiny_run
    trainer = Trainer(_tiny(), device="cpu", output_dir=str(tmp_path / "finetune"), quiet=True,
                      init_weights=out / LAST_WEIGHTS)
    fresh = Trainer(_tiny(), device="cpu", output_dir=str(tmp_path / "fresh"), quiet=True)
    state = torch.load(out / STATE_FILE, weights_only=True)
    assert trainer.step == 0
    changed = 0
    for name, tensor in trainer.model.state_dict().items():
        assert torch.equal(tensor, state["model"][f"model.{name}"]), name
        changed += not torch.equal(tensor, fresh.model.state_dict()[name])
    assert changed > 0


def _final_state(trainer: Trainer) -> dict[str, Any]:
    return {"step": trainer.step, "lr": trainer.optimizer.param_groups[0]["lr"],
            "model": {k: v.clone() for k, v in trainer.objective.state_dict().items()},
            "adam": {index: {k: v.clone() for k, v in moments.items()}
                     for index, moments in trainer.optimizer.state_dict()["state"].items()}}


def test_exact_resume(tmp_path: Path) -> None:
    """Two steps straight equal one step, a stop, and one resumed step: weights, Adam moments and learning rate
    bitwise (the stop falls on an epoch boundary, so the decayed rate must come back from the state too)."""
    cfg = _tiny(epochs=2, steps_per_epoch=1)
    cfg["data"]["val_pairs"] = 1
    straight = Trainer(cfg, device="cpu", output_dir=str(tmp_path / "straight"), quiet=True)
    straight.fit()
    first = Trainer(cfg, device="cpu", output_dir=str(tmp_path / "split"), max_steps=1, quiet=True)
    assert first.fit()["steps"] == 1
    with open(tmp_path / "split" / "train_metrics.csv", "a", encoding="utf-8") as handle:
        handle.write("7," + ",".join(["0"] * 8) + "\n")  # a row logged after the checkpoint, before a crash
    resumed = Trainer(cfg, device="cpu", output_dir=str(tmp_path / "split"), resume=True, quiet=True)
    assert resumed.step == 1
    assert resumed.fit()["steps"] == 2
    expected, got = _final_state(straight), _final_state(resumed)
    assert got["step"] == expected["step"] == 2
    assert got["lr"] == expected["lr"] == pytest.approx(cfg["optim"]["lr"] * cfg["optim"]["lr_decay"] ** 2)
    for name, tensor in expected["model"].items():
        assert torch.equal(tensor, got["model"][name]), name
    assert expected["adam"].keys() == got["adam"].keys()
    for index, moments in expected["adam"].items():
        for key, tensor in moments.items():
            assert torch.equal(tensor, got["adam"][index][key]), (index, key)
    assert [row["step"] for row in _rows(tmp_path / "split" / "train_metrics.csv")] == [1, 2]


def test_resume_in_a_new_directory_starts_a_new_run(tmp_path: Path) -> None:
    """--resume on a directory with no run in it starts at step 0 (a restart loop may always pass it)."""
    trainer = Trainer(_tiny(), device="cpu", output_dir=str(tmp_path / "new"), resume=True, quiet=True)
    assert trainer.step == 0


def test_resume_without_state_next_to_a_runs_outputs_is_an_error(tiny_run: Run, tmp_path: Path) -> None:
    """The outputs of a run but no last_state.pt: starting over would mix two runs, so it stops and says why."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run[1], run, ignore=shutil.ignore_patterns(STATE_FILE))
    with pytest.raises(FileNotFoundError, match="cannot resume: .*last_state.pt does not exist"):
        Trainer(_tiny(), device="cpu", output_dir=str(run), resume=True, quiet=True)


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _garbage(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())


def _pickled_object(path: Path) -> None:
    """A torch file whose pickle holds an arbitrary Python object: weights_only loading must refuse it."""
    state = torch.load(path, weights_only=True)
    state["step"] = argparse.Namespace(step=4)
    torch.save(state, path)


def _not_a_state(path: Path) -> None:
    torch.save({"weights": torch.zeros(3)}, path)


@pytest.mark.parametrize("damage, message", [(_truncate, "not a readable training state"),
                                             (_garbage, "not a readable training state"),
                                             (_pickled_object, "not a readable training state"),
                                             (_not_a_state, "not a training state written by this trainer")])
def test_corrupt_state_on_resume_is_a_clear_error(tiny_run: Run, tmp_path: Path, damage: Any, message: str) -> None:
    """Truncated, random, pickling an object (refused by weights_only loading) or not a trainer state: each is a
    ValueError naming the file, before any training."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run[1], run)
    damage(run / STATE_FILE)
    with pytest.raises(ValueError, match=f"cannot resume: .*{message}"):
        Trainer(_tiny(), device="cpu", output_dir=str(run), resume=True, quiet=True)


def test_train_command_reports_a_corrupt_state(tiny_run: Run, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Through the command line the same problem is one line on stderr and exit status 2, not a traceback."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run[1], run)
    _garbage(run / STATE_FILE)
    assert main(["train", "--config", str(TINY), "--out", str(run), "--device", "cpu", "--resume"]) == 2
    assert "flat-ros train: error: cannot resume" in capsys.readouterr().err


def _recipe(name: str) -> dict[str, Any]:
    with open(REPO / "config" / name, "r", encoding="utf-8") as handle:
        return yaml.safe_load(handle)


def _keys(tree: Any, prefix: str = "") -> set[str]:
    if not isinstance(tree, dict):
        return {prefix}
    return set().union(*(_keys(value, f"{prefix}.{key}") for key, value in tree.items()))


@pytest.mark.parametrize("recipe, preset", [("train_indoor_paper.yaml", "indoor_paper"),
                                            ("train_outdoor_paper.yaml", "outdoor_paper")])
def test_paper_recipes_build_a_trainer(recipe: str, preset: str, tmp_path: Path) -> None:
    """The paper-sized GPU recipes have every key of the shipped recipes and build their trainer (preset found,
    training seeds clear of the validation seeds and of every evaluation set's: validation 500 000+, selection
    600 000+, calibration 700 000+, the indoor design set 900 000+, tests below 1 500 000); training itself needs
    a GPU."""
    cfg = _recipe(recipe)
    assert _keys(cfg) == _keys(_recipe("train_indoor.yaml"))
    trainer = Trainer(cfg, device="cpu", output_dir=str(tmp_path), quiet=True)
    assert trainer.cfg["preset"] == preset
    assert trainer.total_steps == cfg["optim"]["epochs"] * cfg["optim"]["steps_per_epoch"]
    start = cfg["data"]["train_seed_start"]
    assert start + 8 * trainer.total_steps <= cfg["data"]["val_seed_start"]
    assert start >= 1_500_000 or start + 8 * trainer.total_steps <= 500_000


@pytest.mark.parametrize("start, refused", [(999_990, True), (1_499_999, True), (1_500_000, False)])
def test_training_seeds_that_reach_the_test_sets_are_refused(start: int, refused: bool, tmp_path: Path) -> None:
    """A recipe whose training seeds (8 ranks' worth) would overlap the synthetic test sets' [10^6, 1.5 x 10^6) is
    a clear error; one that trains above them builds."""
    cfg = _recipe("train_tiny.yaml")
    cfg["data"]["train_seed_start"] = start
    cfg["data"]["val_seed_start"] = 3_000_000
    if refused:
        with pytest.raises(ValueError, match="would reach the synthetic test seeds"):
            Trainer(cfg, device="cpu", output_dir=str(tmp_path), quiet=True)
    else:
        assert Trainer(cfg, device="cpu", output_dir=str(tmp_path), quiet=True).total_steps > 0


@pytest.mark.parametrize("recipe, first_run", [("train_indoor_finetune.yaml", "train_indoor.yaml"),
                                               ("train_indoor_rotation.yaml", "train_indoor_finetune.yaml"),
                                               ("train_indoor_rotation_90.yaml", "train_indoor_rotation.yaml"),
                                               ("train_indoor_rotation_135.yaml", "train_indoor_rotation_90.yaml"),
                                               ("train_indoor_rotation_180.yaml", "train_indoor_rotation_135.yaml"),
                                               ("train_outdoor_kitti.yaml", "train_outdoor.yaml")])
def test_fine_tuning_recipes_draw_pairs_the_first_run_never_saw(recipe: str, first_run: str, tmp_path: Path) -> None:
    """A fine-tuning recipe builds its trainer for the same preset, and its training seeds lie clear of those of the
    run whose weights it starts from and of the validation seeds: it must see new pairs, not replay old ones."""
    cfg, base = _recipe(recipe), _recipe(first_run)
    trainer = Trainer(cfg, device="cpu", output_dir=str(tmp_path), quiet=True)
    assert trainer.cfg["preset"] == base["preset"]
    base_steps = base["optim"]["epochs"] * base["optim"]["steps_per_epoch"]
    assert cfg["data"]["train_seed_start"] >= base["data"]["train_seed_start"] + 8 * base_steps
    assert cfg["data"]["train_seed_start"] + 8 * trainer.total_steps <= cfg["data"]["val_seed_start"]


@pytest.mark.parametrize("stage, before", [("train_outdoor_real_yaw90.yaml", "train_outdoor_real.yaml"),
                                           ("train_outdoor_real_yaw180.yaml", "train_outdoor_real_yaw90.yaml")])
def test_adapt_heading_stages_widen_the_turn_on_new_simulator_seeds(stage: str, before: str) -> None:
    """Each stage of the adapt heading curriculum is its predecessor's recipe with a wider yaw range, and its
    simulator pairs come from seeds neither the stage before nor the validation draws."""
    cfg, base = _recipe(stage), _recipe(before)
    assert _keys(cfg) == _keys(base) and cfg["preset"] == base["preset"]
    assert cfg["data"]["augment_yaw_deg"] > base["data"]["augment_yaw_deg"]
    base_steps = base["optim"]["epochs"] * base["optim"]["steps_per_epoch"]
    steps = cfg["optim"]["epochs"] * cfg["optim"]["steps_per_epoch"]
    assert cfg["data"]["train_seed_start"] >= base["data"]["train_seed_start"] + 8 * base_steps
    assert cfg["data"]["train_seed_start"] + 8 * steps <= cfg["data"]["val_seed_start"]


@pytest.mark.parametrize("data, message", [({"source": "pairs", "data_dir": None}, "set data.data_dir"),
                                           ({"source": "bags"}, "unknown data source 'bags'")])
def test_bad_data_source_is_a_clear_error(data: dict[str, Any], message: str, tmp_path: Path) -> None:
    """A file source without data.data_dir, or an unknown source, is a ValueError saying which."""
    cfg = _tiny()
    cfg["data"].update(data)
    with pytest.raises(ValueError, match=message):
        Trainer(cfg, device="cpu", output_dir=str(tmp_path), quiet=True)
