"""robomimic's per-epoch learning-rate schedules: the rate of every epoch, resume, bad settings."""

from __future__ import annotations

import pytest
import torch

from manipagents.trainers import ConfigError, apply_overrides, get_preset, load_checkpoint, resume, train

from .synthetic import SyntheticSource, tiny_config
from .test_offline import Interrupted, interrupt_after

LR = 1e-3


def _rates(history, group: str = "policy") -> list[float]:
    return [row[f"optim/lr_{group}"] for row in history]


@pytest.mark.parametrize(
    "schedule, expected",
    [
        # stepped after each epoch: epoch e trains with the rate after e - 1 steps
        ([], [LR] * 4),
        # linear to 0.1 x by epoch 2: lr (1 + (0.1 - 1) min(s, 2) / 2) after s steps
        (["train.lr_schedule=linear", "train.lr_epoch_schedule=[2]"], [LR, 0.55 * LR, 0.1 * LR, 0.1 * LR]),
        # x 0.5 once 2 and once 3 steps are done
        (["train.lr_epoch_schedule=[2,3]", "train.lr_decay_factor=0.5"], [LR, LR, 0.5 * LR, 0.25 * LR]),
    ],
)
def test_every_epoch_trains_with_the_scheduled_rate(tmp_path, schedule, expected):
    cfg = tiny_config("bc/low_dim/ph", tmp_path, f"algo.lr={LR}", *schedule)
    result = train(cfg, source=SyntheticSource())
    assert _rates(result.history) == pytest.approx(expected, rel=1e-12)


def test_every_optimiser_of_an_algorithm_follows_the_schedule(tmp_path):
    cfg = tiny_config("bcq/low_dim/ph", tmp_path, "train.lr_epoch_schedule=[1]", "train.lr_decay_factor=0.5",
                      "algo.critic_lr=1e-3", "algo.action_sampler_lr=2e-3", "algo.actor_lr=4e-3")
    history = train(cfg, source=SyntheticSource()).history
    for group, lr in (("critic", 1e-3), ("action_sampler", 2e-3), ("actor", 4e-3)):
        assert _rates(history, group) == pytest.approx([lr] + [0.5 * lr] * 3, rel=1e-12)


def test_a_resumed_run_continues_the_schedule_where_it_stopped(tmp_path):
    source = SyntheticSource()
    cfg = tiny_config("bc/low_dim/ph", tmp_path, "train.lr_schedule=linear", "train.lr_epoch_schedule=[3]")
    full = train(cfg, source=source, run_dir=tmp_path / "full")
    with pytest.raises(Interrupted):
        train(cfg, source=source, run_dir=tmp_path / "cut", callbacks=[interrupt_after(2)])
    resumed = resume(tmp_path / "cut", source=source)
    assert _rates(resumed.history) == _rates(full.history)
    assert [row["train/loss"] for row in resumed.history] == [row["train/loss"] for row in full.history]
    a = load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_schedule_changes_the_weights_it_trains(tmp_path):
    """Guards the tests above: the logged rate is the rate the optimiser applies."""
    source = SyntheticSource()
    constant = train(tiny_config("bc/low_dim/ph", tmp_path, "name=constant"), source=source)
    decayed = train(tiny_config("bc/low_dim/ph", tmp_path, "name=decayed", "train.lr_epoch_schedule=[1]"), source=source)
    assert constant.history[0]["train/loss"] == decayed.history[0]["train/loss"]  # epoch 1: the same rate
    assert constant.history[-1]["train/loss"] != decayed.history[-1]["train/loss"]


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["train.lr_epoch_schedule=[3,2]"], "increasing epochs"),
        (["train.lr_epoch_schedule=[0]"], "increasing epochs"),
        (["train.lr_schedule=linear", "train.lr_epoch_schedule=[10,20]"], "takes one epoch"),
        (["train.lr_decay_factor=0"], "must be positive"),
        (["train.lr_epoch_schedule=[10]", "train.compile=true"], "recompile"),
    ],
)
def test_bad_schedules_are_refused_with_the_reason(overrides, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(get_preset("bc/low_dim/ph"), overrides)
