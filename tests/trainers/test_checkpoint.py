"""Checkpoints: atomic writes, RNG state round trips, and what a run's checkpoint holds."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type

from manipagents.trainers import load_policy, train
from manipagents.trainers.checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from manipagents.trainers.config import config_to_dict

from .synthetic import SyntheticSource, tiny_config


def test_save_is_atomic_and_round_trips(tmp_path):
    path = tmp_path / "ckpt.pt"
    payload = {"model": {"w": torch.arange(5.0)}, "epoch": 3, "nested": {"a": [1, 2.5, "x"]}}
    save_checkpoint(path, payload)
    loaded = load_checkpoint(path)
    assert torch.equal(loaded["model"]["w"], torch.arange(5.0)) and loaded["epoch"] == 3
    assert loaded["nested"] == {"a": [1, 2.5, "x"]}
    # a write that fails half way leaves the previous checkpoint untouched and no temp file
    with pytest.raises(Exception):
        save_checkpoint(path, {"model": {"w": torch.zeros(2)}, "bad": lambda: None})
    assert torch.equal(load_checkpoint(path)["model"]["w"], torch.arange(5.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]


def test_foreign_files_are_rejected(tmp_path):
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a checkpoint of this library"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_rng_states_round_trip_through_a_file(tmp_path):
    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    torch.rand(3), np.random.rand(3), random.random(), torch.rand(2, generator=gen)
    save_checkpoint(tmp_path / "rng.pt", {"rng": capture_rng_state({"sampler": gen})})
    expected = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], torch.rand(4, generator=gen))
    torch.manual_seed(99), np.random.seed(99), random.seed(99), gen.manual_seed(99)
    restore_rng_state(load_checkpoint(tmp_path / "rng.pt")["rng"], {"sampler": gen})
    again = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], torch.rand(4, generator=gen))
    assert torch.equal(expected[0], again[0])
    assert np.array_equal(expected[1], again[1])
    assert expected[2] == again[2]
    assert torch.equal(expected[3], again[3])
    with pytest.raises(KeyError, match="no state for generator 'valid'"):
        restore_rng_state(load_checkpoint(tmp_path / "rng.pt")["rng"], {"valid": gen})


def test_run_checkpoint_contents_and_policy_reload(tmp_path):
    source = SyntheticSource()
    cfg = tiny_config("bc/low_dim/ph", tmp_path, "observation.normalize=true", "train.num_epochs=2")
    trainers = []
    result = train(cfg, source=source, callbacks=[lambda trainer, epoch, metrics: trainers.append(trainer)])
    ckpt = load_checkpoint(result.run_dir / "checkpoints" / "last.pt")
    assert ckpt["config"] == config_to_dict(cfg)
    assert (ckpt["epoch"], ckpt["step"]) == (2, 10)
    assert ckpt["specs"]["observation"]["observation.object"] == {"shape": [10], "dtype": "float32"}
    assert ckpt["specs"]["action"]["shape"] == [7]
    assert set(ckpt["optimizers"]) == {"policy"} and ckpt["optimizers"]["policy"]["state"]
    assert set(ckpt["rng"][0]["generators"]) == {"train", "valid"}
    low_dim = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
    assert set(ckpt["normalizer"]["modes"]) == {f"observation.{k}" for k in low_dim}
    mean = torch.as_tensor(source.stats["observation.object"]["mean"], dtype=torch.float32)
    index = list(ckpt["normalizer"]["modes"]).index("observation.object")
    assert torch.allclose(ckpt["normalizer"]["state"][f"shift_{index}"], mean)

    # a policy rebuilt from the checkpoint alone (no dataset) acts like the trained one
    loaded = load_policy(result.run_dir / "checkpoints" / "last.pt")
    assert loaded.epoch == 2
    trained = trainers[-1].rollout_policy()
    trained.policy.eval()
    obs = source.as_tensordict()[:6].select("observation")
    with set_interaction_type(InteractionType.DETERMINISTIC):
        a = loaded.policy(obs.clone())["action"]
        b = trained(obs.clone())["action"]
        raw = loaded.policy.policy(obs.clone())["action"]
    assert torch.equal(a, b)
    # the reloaded policy normalises its inputs as in training
    assert not torch.allclose(raw, a)
