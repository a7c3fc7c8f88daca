"""Data-parallel training: 2 CPU processes (gloo) stay identical while sampling their own batches."""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from manipagents.trainers import load_checkpoint, train

from .synthetic import SyntheticSource, tiny_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    """One torchrun-like process: the environment variables torchrun would set, then train()."""
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    first_losses = []

    def record(trainer, epoch, metrics):
        if epoch == 1:
            first_losses.append(metrics["train/loss"])
        params = {name: p.detach().clone() for name, p in trainer.parts.loss.named_parameters()}
        torch.save({"params": params, "first_loss": first_losses[0], "step": trainer.step}, f"{out_dir}/rank{rank}.pt")

    cfg = tiny_config("bc_rnn/low_dim/ph", out_dir, "train.num_epochs=2", "train.steps_per_epoch=4")
    train(cfg, source=SyntheticSource(), run_dir=f"{out_dir}/run", callbacks=[record])


@pytest.mark.slow
def test_two_gloo_processes_keep_identical_replicas(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    assert r0["step"] == r1["step"] == 8
    assert r0["params"].keys() == r1["params"].keys()
    for name in r0["params"]:
        assert torch.equal(r0["params"][name], r1["params"][name]), f"replicas differ at {name}"
    assert r0["first_loss"] != r1["first_loss"], "each rank samples its own batches"
    # rank 0 wrote the checkpoint, with the RNG states of both ranks
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert len(ckpt["rng"]) == 2
    assert not torch.equal(ckpt["rng"][0]["generators"]["train"], ckpt["rng"][1]["generators"]["train"])
    for name, value in r0["params"].items():
        assert torch.equal(ckpt["model"][name], value)
