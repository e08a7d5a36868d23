"""Distributed data parallel training on CPU: two torchrun processes (gloo) on one pair each take the same step as
one process on the mean loss of both pairs (the issue's proof that multi-process training is the same training)."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ddp_worker import parameter_gradients, train_config
from flat_ros.training.samples import to_device
from flat_ros.training.trainer import Trainer

WORKER = Path(__file__).resolve().parent / "ddp_worker.py"
TORCHRUN = Path(sys.executable).parent / "torchrun"
WORLD_SIZE = 2


def _free_port() -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module")
def ddp_ranks(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    """What each rank of a two-process torchrun job saved after its training step."""
    if not TORCHRUN.is_file():
        pytest.skip(f"torchrun not found next to {sys.executable}")
    out = tmp_path_factory.mktemp("ddp")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "MASTER_ADDR": "127.0.0.1",
           "MASTER_PORT": str(_free_port())}
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        env.pop(name, None)
    command = [str(TORCHRUN), "--nnodes", "1", "--nproc_per_node", str(WORLD_SIZE), "--master_addr",
               env["MASTER_ADDR"], "--master_port", env["MASTER_PORT"], str(WORKER), str(out)]
    done = subprocess.run(command, env=env, cwd=WORKER.parents[1], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"torchrun failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return [torch.load(out / f"rank{rank}.pt", weights_only=True) for rank in range(WORLD_SIZE)]


@pytest.fixture(scope="module")
def single_process(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The same trainer in one process: the mean loss over samples 0 and 1, backward, one optimiser step."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with pytest.MonkeyPatch.context() as patch:
            for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
                patch.delenv(name, raising=False)
            trainer = Trainer(train_config(), device="cpu", output_dir=str(tmp_path_factory.mktemp("single")),
                              quiet=True)
        assert trainer.ctx.world_size == 1
        trainer.objective.train()
        trainer.optimizer.zero_grad(set_to_none=True)
        losses, first_only = [], None
        for index in range(WORLD_SIZE):
            loss = trainer.objective(to_device(trainer.train_data[index], trainer.device))["loss"]
            (loss / WORLD_SIZE).backward()
            losses.append(float(loss.detach()))
            if first_only is None:  # after sample 0 alone: half its gradient
                first_only = {k: WORLD_SIZE * g for k, g in parameter_gradients(trainer.objective).items()}
        grads = parameter_gradients(trainer.objective)
        trainer.optimizer.step()
        params = {name: p.detach().clone() for name, p in trainer.objective.named_parameters()}
    finally:
        torch.set_num_threads(threads)
    return {"losses": losses, "grads": grads, "first_only": first_only, "params": params}


def test_each_rank_trains_on_its_own_pair(ddp_ranks: list[dict], single_process: dict) -> None:
    """Rank r computed the loss of sample r, the same value one process computes for that sample."""
    assert [r["world_size"] for r in ddp_ranks] == [WORLD_SIZE] * WORLD_SIZE
    assert [r["rank"] for r in ddp_ranks] == list(range(WORLD_SIZE))
    for rank, saved in enumerate(ddp_ranks):
        assert saved["loss"] == pytest.approx(single_process["losses"][rank], rel=1e-5)
    assert single_process["losses"][0] != pytest.approx(single_process["losses"][1], rel=1e-3)


def test_ddp_gradients_equal_single_process_mean(ddp_ranks: list[dict], single_process: dict) -> None:
    """Rank 0's gradients after the all-reduce are those of the mean loss over both pairs in one process, and
    clearly not those of its own pair alone (so the comparison would catch a missing all-reduce)."""
    grads, reference = ddp_ranks[0]["grads"], single_process["grads"]
    assert grads.keys() == reference.keys()
    for name, grad in grads.items():
        torch.testing.assert_close(grad, reference[name], rtol=1e-4, atol=1e-7, msg=lambda m: f"{name}: {m}")
    flat = torch.cat([g.flatten() for g in grads.values()])
    alone = torch.cat([single_process["first_only"][k].flatten() for k in grads])
    assert torch.linalg.norm(flat) > 0
    assert torch.linalg.norm(flat - alone) > 0.05 * torch.linalg.norm(flat)


def test_ddp_replicas_stay_identical_and_match_single_process_step(ddp_ranks: list[dict],
                                                                   single_process: dict) -> None:
    """After the optimiser step both ranks hold the same weights, equal to the single-process step's."""
    for name, param in ddp_ranks[0]["params"].items():
        assert torch.equal(param, ddp_ranks[1]["params"][name]), name
        torch.testing.assert_close(param, single_process["params"][name], rtol=0, atol=1e-6,
                                   msg=lambda m: f"{name}: {m}")
