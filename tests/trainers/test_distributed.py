"""Data-parallel training launched by `torchrun`: 2 local gloo processes.

The test launches this module on 2 processes (`torchrun --rdzv-backend=c10d` on a loopback
endpoint); each process trains tiny runs through `train` / `resume` and saves what the
test checks: the replicas stay identical, each rank samples its own batches, one step
applies the gradient of the `world_size x batch_size` batch, an epoch is
`steps_per_epoch` steps on every rank, rank 0 alone writes the run, and a run resumed
under torchrun ends where the uninterrupted run ends.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from manipagents.trainers import OfflineTrainer, apply_overrides, get_preset, load_checkpoint, resume, train

from .synthetic import SyntheticSource, tiny_config

STEPS, BATCH, WORLD = 3, 8, 2
BC = ("bc/low_dim/ph", f"train.steps_per_epoch={STEPS}", f"train.batch_size={BATCH}")
BCQ = [
    "algo.critic_dims=[16]", "algo.vae_dims=[16]", "algo.actor_dims=[16]", "algo.perturbation=true", "train.num_epochs=2",
    f"train.steps_per_epoch={STEPS}", f"train.batch_size={BATCH}", "eval.every_epochs=0", "logging.progress=false",
]
REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _record_train_batches(batches: list) -> None:
    """Make every train replay buffer built from now on append its batches to `batches`."""
    import manipagents.data.replay as replay

    build = replay.make_replay_buffer

    def recording(*args, **kwargs):
        buffer = build(*args, **kwargs)
        if kwargs.get("split") == "train":
            sample = buffer.sample

            def recorded_sample(*a, **k):
                batch = sample(*a, **k)
                batches.append(batch.clone())
                return batch

            buffer.sample = recorded_sample
        return buffer

    replay.make_replay_buffer = recording


def _snapshot(epochs: list):
    def callback(trainer, epoch, metrics):
        params = {name: p.detach().clone() for name, p in trainer.parts.loss.named_parameters()}
        epochs.append({"epoch": epoch, "step": trainer.step, "params": params})

    return callback


def _worker(out: Path) -> None:
    """One rank: an uninterrupted run, an interrupted run resumed, and a BCQ run (several optimisers)."""
    rank = int(os.environ["RANK"])
    torch.set_num_threads(1)
    batches: list = []
    _record_train_batches(batches)
    source = SyntheticSource()

    uninterrupted: list = []
    train(tiny_config(BC[0], out / "a", *BC[1:]), source=source, callbacks=[_snapshot(uninterrupted)])
    sampled_a = [b.batch_size[0] for b in batches]
    first_epoch = batches[:STEPS]

    interrupted: list = []
    result = train(tiny_config(BC[0], out / "b", *BC[1:], "train.num_epochs=2"), source=source)
    resume(result.run_dir, overrides=["train.num_epochs=4"], source=source, callbacks=[_snapshot(interrupted)])

    bcq: list = []
    config = apply_overrides(get_preset("bcq/low_dim/mg"), [*BCQ, f"output_dir={out / 'c'}"])
    train(config, source=source, callbacks=[_snapshot(bcq)])
    torch.save(
        {
            "uninterrupted": uninterrupted, "sampled": sampled_a, "first_epoch": first_epoch,
            "run_dir": result.run_dir, "resumed": interrupted, "bcq": bcq,
        },
        out / f"rank{rank}.pt",
    )


@pytest.fixture(scope="module")
def ranks(tmp_path_factory) -> tuple[dict, dict, Path]:
    out = tmp_path_factory.mktemp("torchrun")
    command = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes=1", f"--nproc-per-node={WORLD}",
        "--rdzv-backend=c10d", f"--rdzv-endpoint=127.0.0.1:{_free_port()}", "--rdzv-conf=join_timeout=60",
        "--local-addr=127.0.0.1", "--max-restarts=0", "-m", "tests.trainers.test_distributed", str(out),
    ]
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    errors = [line for line in done.stderr.splitlines() if line.startswith("[rank")]
    assert done.returncode == 0, "\n".join(errors[-40:]) or done.stderr[-3000:]
    r0, r1 = (torch.load(out / f"rank{r}.pt", weights_only=False) for r in range(WORLD))
    return r0, r1, out


def _assert_identical(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), f"replicas differ at {name}"


@pytest.mark.slow
def test_replicas_stay_identical_and_each_rank_samples_its_own_batches(ranks):
    r0, r1, _ = ranks
    for run in ("uninterrupted", "bcq"):
        assert len(r0[run]) == len(r1[run]) > 0
        for e0, e1 in zip(r0[run], r1[run]):
            _assert_identical(e0["params"], e1["params"])
        first = r0[run][0]["params"]
        assert any(not torch.equal(first[n], r0[run][-1]["params"][n]) for n in first), f"{run} did not train"
    for b0, b1 in zip(r0["first_epoch"], r1["first_epoch"]):
        assert not torch.equal(b0["action"], b1["action"]), "each rank samples its own batches"


@pytest.mark.slow
def test_an_epoch_is_steps_per_epoch_steps_of_world_size_times_batch_size(ranks):
    r0, r1, _ = ranks
    for r in (r0, r1):  # every rank runs M steps per epoch on B samples each
        assert [e["step"] for e in r["uninterrupted"]] == [STEPS * epoch for epoch in (1, 2, 3, 4)]
        assert r["sampled"] == [BATCH] * (4 * STEPS)
    # the first epoch equals M single-process steps on the W*B samples both ranks drew
    from manipagents.trainers.offline import build_parts, data_spec, observation_keys
    from manipagents.trainers.run_setup import seed_everything

    source = SyntheticSource()
    config = tiny_config(BC[0], "unused", *BC[1:])
    spec = data_spec(source, observation_keys(config, source))
    seed_everything(config.seed)  # the weights every rank starts from
    parts = build_parts(config, spec, source, torch.device("cpu"))
    trainer = OfflineTrainer(config, parts, spec, train_buffer=None)
    for b0, b1 in zip(r0["first_epoch"], r1["first_epoch"]):
        trainer.optimize(torch.cat([b0, b1]))
    after = r0["uninterrupted"][0]["params"]
    for name, p in parts.loss.named_parameters():
        torch.testing.assert_close(p.detach(), after[name], rtol=1e-5, atol=1e-6, msg=name)


@pytest.mark.slow
def test_rank_zero_writes_the_run_and_a_resumed_run_ends_where_the_uninterrupted_one_ends(ranks):
    r0, r1, out = ranks
    (run_a,) = (out / "a").glob("*/*")  # one run folder: rank 1 wrote none
    assert r0["run_dir"] == r1["run_dir"] and r0["run_dir"].parent.parent == out / "b"
    checkpoint = load_checkpoint(run_a / "checkpoints" / "last.pt")
    assert checkpoint["epoch"] == 4 and len(checkpoint["rng"]) == WORLD
    assert not torch.equal(checkpoint["rng"][0]["generators"]["train"], checkpoint["rng"][1]["generators"]["train"])
    _assert_identical(
        {k: v for k, v in checkpoint["model"].items() if k in r0["uninterrupted"][-1]["params"]},
        r0["uninterrupted"][-1]["params"],
    )
    for r in (r0, r1):  # every rank loaded the same checkpoint and continued its own sampler
        assert [e["epoch"] for e in r["resumed"]] == [3, 4]
        _assert_identical(r["resumed"][-1]["params"], r["uninterrupted"][-1]["params"])



@pytest.mark.parametrize(
    "device, cuda, backend, expected",
    [("cuda", True, "nccl", torch.device("cuda", 1)), (None, True, "nccl", torch.device("cuda", 1)),
     ("cpu", True, "gloo", torch.device("cpu")), (None, False, "gloo", torch.device("cpu"))],
)
def test_a_cuda_rank_joins_by_nccl_on_its_local_gpu_and_a_cpu_rank_by_gloo(monkeypatch, device, cuda, backend, expected):
    """The process-group choice on a machine this test only simulates (no GPU needed): torchrun's
    environment for rank 1 of 2, CUDA present or not, the group's creation captured."""
    from manipagents.trainers import distributed

    joined, devices = [], []
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(torch.cuda, "set_device", devices.append)
    monkeypatch.setattr(distributed.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(distributed.dist, "init_process_group", lambda **kwargs: joined.append(kwargs))
    monkeypatch.setattr(distributed.atexit, "register", lambda function: None)
    context, train_device = distributed.init_distributed(device)
    assert [(j["backend"], j["rank"], j["world_size"]) for j in joined] == [(backend, 1, 2)]
    assert train_device == expected and devices == ([1] if backend == "nccl" else [])
    assert (context.rank, context.world_size, context.local_rank) == (1, 2, 1)


@pytest.mark.slow
def test_an_example_launched_unchanged_by_torchrun_collects_once_and_writes_one_run(tmp_path):
    """`examples/train_bc_rnn.py` on 2 ranks from an empty cache: the ranks share one collected
    dataset (one collects, the other waits for it), and rank 0 alone writes and reports the run."""
    command = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes=1", f"--nproc-per-node={WORLD}",
        "--rdzv-backend=c10d", f"--rdzv-endpoint=127.0.0.1:{_free_port()}", "--rdzv-conf=join_timeout=60",
        "--local-addr=127.0.0.1", "--max-restarts=0", str(REPO / "examples" / "train_bc_rnn.py"),
        "--epochs", "2", "--steps-per-epoch", "3", "--eval-every", "2", "--rollouts", "1", "--horizon", "15",
        "--episodes", "6", "--threads", "1", "--out", str(tmp_path / "runs"),
    ]
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1", "MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert [p.name for p in (tmp_path / "cache" / "demonstrations").iterdir()] == ["Lift-ph-low_dim-6ep-seed0"]
    # one bar started (tqdm may print a finished bar twice, at its last update and at close)
    assert len(re.findall(r"collect Lift ph: +0%\|[^\r\n]*\| 0/6 \[00:00<\?", done.stderr)) == 1
    (run,) = (tmp_path / "runs").glob("*/*")
    assert (run / "checkpoints" / "last.pt").is_file()
    assert done.stdout.count("policy selection") == 1


if __name__ == "__main__":
    _worker(Path(sys.argv[1]))
