"""The offline loop: exact resume, checkpoint selection, optimiser ownership of loss terms."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule

from manipagents.trainers import OfflineTrainer, TrainConfig, load_checkpoint, resume, train
from manipagents.trainers.algorithms import AlgorithmParts, DataSpec, OptimizerGroup
from manipagents.trainers.selection import EvalResult

from .synthetic import SyntheticSource, tiny_config


class Interrupted(Exception):
    pass


def interrupt_after(epoch: int):
    def callback(trainer, current, metrics):
        if current == epoch:
            raise Interrupted

    return callback


def _params(run_dir):
    return load_checkpoint(run_dir / "checkpoints" / "last.pt")["model"]


@pytest.mark.parametrize(
    "preset, images",
    [
        ("bc_rnn/low_dim/ph", False),
        # random crops draw from torch's global RNG, which must be restored as well
        ("bc/image/ph", True),
    ],
)
def test_resume_reproduces_an_uninterrupted_run_exactly(tmp_path, preset, images):
    source = SyntheticSource(images=images)
    overrides = []
    if images:
        keys = "observation.keys=observation.robot0_eef_pos,observation.images.agentview"
        overrides = [keys, "observation.image_core=shallow_conv", "observation.crop_size=20"]
    cfg = tiny_config(preset, tmp_path, *overrides)
    full = train(cfg, source=source, run_dir=tmp_path / "full")

    with pytest.raises(Interrupted):
        train(cfg, source=source, run_dir=tmp_path / "cut", callbacks=[interrupt_after(2)])
    assert load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["epoch"] == 2
    resumed = resume(tmp_path / "cut", source=source)

    keys = ["train/loss", "valid/loss"]
    assert [[row[k] for k in keys] for row in resumed.history] == [[row[k] for k in keys] for row in full.history]
    assert len(resumed.history) == 4
    a, b = _params(tmp_path / "full"), _params(tmp_path / "cut")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the CSV log of the resumed run has one row per epoch, no duplicates
    rows = (tmp_path / "cut" / "logs" / "scalars" / "train" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [1, 2, 3, 4]


def test_resume_without_the_sampler_state_would_differ(tmp_path):
    """Guards the test above: a resumed run whose samplers restart gives other losses."""
    source = SyntheticSource()
    cfg = tiny_config("bc_rnn/low_dim/ph", tmp_path)
    full = train(cfg, source=source, run_dir=tmp_path / "full")
    with pytest.raises(Interrupted):
        train(cfg, source=source, run_dir=tmp_path / "cut", callbacks=[interrupt_after(2)])
    path = tmp_path / "cut" / "checkpoints" / "last.pt"
    payload = torch.load(path, weights_only=True)
    payload["rng"][0]["generators"]["train"] = torch.Generator().manual_seed(123).get_state()
    torch.save(payload, path)
    resumed = resume(tmp_path / "cut", source=source)
    assert resumed.history[3]["train/loss"] != full.history[3]["train/loss"]


def test_three_checkpoints_on_scripted_evaluations(tmp_path, monkeypatch):
    script = {2: 0.3, 4: 0.9, 6: 0.5, 7: 0.4}  # eval every 2 epochs and at the last (7)
    calls = []

    def scripted_evaluation(self, epoch):
        model = self.parts.loss.state_dict()
        calls.append((epoch, {k: v.clone() for k, v in model.items()}))
        success = script.get(epoch, 0.0)
        return EvalResult(success_rate=success, mean_return=success, mean_length=50.0, num_rollouts=10)

    monkeypatch.setattr(OfflineTrainer, "evaluate_policy", scripted_evaluation)
    cfg = tiny_config("bc/low_dim/ph", tmp_path, "train.num_epochs=7", "eval.every_epochs=2", "algo.lr=3e-2")
    result = train(cfg, source=SyntheticSource(), env_factory=lambda parts: None)

    valid = {int(row["epoch"]): row["valid/loss"] for row in result.history}
    best_valid = min(valid, key=valid.get)
    epochs = result.selection.epochs()
    assert epochs == {"best_success": 4, "best_valid": best_valid, "last": 7}
    ckpts = result.run_dir / "checkpoints"
    assert load_checkpoint(ckpts / "best_success.pt")["epoch"] == 4
    assert load_checkpoint(ckpts / "best_valid.pt")["epoch"] == best_valid
    assert load_checkpoint(ckpts / "last.pt")["epoch"] == 7
    evaluated = [epoch for epoch, _ in calls]
    if best_valid in script:
        assert evaluated == [2, 4, 6, 7]
    else:
        # the lowest-validation-loss checkpoint is evaluated at the end, with its own weights
        assert evaluated == [2, 4, 6, 7, best_valid]
        weights = load_checkpoint(ckpts / "best_valid.pt")["model"]
        assert all(torch.equal(calls[-1][1][k], weights[k]) for k in weights)
    rows = {row["checkpoint"]: row for row in result.selection.rows()}
    assert rows["best_success"]["success_rate"] == 0.9 and rows["last"]["success_rate"] == 0.4
    assert rows["best_valid"]["valid_loss"] == pytest.approx(valid[best_valid])
    table = (result.run_dir / "selection.txt").read_text()
    assert "best success" in table and "0.900" in table


def test_without_validation_split_there_is_no_valid_loss(tmp_path):
    cfg = tiny_config("bc_rnn/low_dim/mg", tmp_path, "train.num_epochs=2")
    result = train(cfg, source=SyntheticSource())
    assert all("valid/loss" not in row for row in result.history)
    assert result.selection.epochs() == {"last": 2}
    assert not (result.run_dir / "checkpoints" / "best_valid.pt").exists()


def test_missing_split_and_keys_are_reported(tmp_path):
    source = SyntheticSource()
    with pytest.raises(ValueError, match="no 'holdout' split"):
        train(tiny_config("bc/low_dim/ph", tmp_path, "train.valid_split=holdout"), source=source)
    with pytest.raises(ValueError, match="observation 'observation.objekt' is not in the dataset.*did you mean 'observation.object'"):
        train(tiny_config("bc/low_dim/ph", tmp_path, "observation.keys=observation.objekt"), source=source)
    with pytest.raises(ValueError, match="no evaluation env: set env="):
        train(tiny_config("bc/low_dim/ph", tmp_path, "eval.every_epochs=1"), source=source)


class TwoNetLoss(LossModule):
    """``loss_a = sum(a(x) * b(x))`` reaches both nets; ``loss_b = sum(b(x)^2)`` reaches only ``b``."""

    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Linear(3, 2), nn.Linear(3, 2)

    def forward(self, td):
        x = td["x"]
        return TensorDict({"loss_a": (self.a(x) * self.b(x)).sum(), "loss_b": self.b(x).square().sum()}, [])


def test_a_term_reaching_another_optimisers_network_is_reported():
    loss = TwoNetLoss()
    sgd = lambda m: torch.optim.SGD(m.parameters(), lr=1.0)  # noqa: E731
    parts = AlgorithmParts(
        loss=loss,
        optimizers=[OptimizerGroup("a", sgd(loss.a), ("loss_a",)), OptimizerGroup("b", sgd(loss.b), ("loss_b",))],
        policy=nn.Identity(),
        sample_kind="step",
    )
    spec = DataSpec(obs_shapes={"x": (3,)}, obs_dtypes={"x": "float32"}, action_dim=2)
    trainer = OfflineTrainer(TrainConfig(), parts, spec, train_buffer=None)
    batch = TensorDict({"x": torch.randn(5, 3)}, [5])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    with pytest.raises(ValueError, match=r"\['loss_a'\] of optimiser 'a' give gradients to the parameters of optimiser\(s\) \['b'\]"):
        trainer.optimize(batch)
    assert all(torch.equal(v, before[k]) for k, v in loss.state_dict().items()), "nothing was applied"


def test_init_weights_starts_a_fresh_run_from_a_checkpoints_networks(tmp_path):
    source = SyntheticSource()
    first = train(tiny_config("bc/low_dim/ph", tmp_path), source=source, run_dir=tmp_path / "first")
    start = _params(first.run_dir)
    # learning rate 0: the fine-tuned networks must stay exactly the initial ones
    tuned = train(
        tiny_config("bc/low_dim/ph", tmp_path, "algo.lr=0.0", "seed=5",
                    f"train.init_weights={first.run_dir / 'checkpoints' / 'last.pt'}"),
        source=source, run_dir=tmp_path / "tuned",
    )
    assert all(torch.equal(start[k], _params(tuned.run_dir)[k]) for k in start)
    assert len(tuned.history) == len(first.history)  # the epochs started afresh
    scratch = train(tiny_config("bc/low_dim/ph", tmp_path, "algo.lr=0.0", "seed=5"), source=source,
                    run_dir=tmp_path / "scratch")
    assert not all(torch.equal(start[k], _params(scratch.run_dir)[k]) for k in start)


def test_the_trainers_target_update_equals_softupdate_step():
    """The trainer's one-call target update lerps every target of every `SoftUpdate`
    (BCQ MG: the critics' and the perturbation actor's) as `SoftUpdate.step()` does."""
    from torchrl.objectives import SoftUpdate

    from manipagents.trainers import apply_overrides, build_algorithm, get_preset
    from manipagents.trainers.offline import _target_updates

    shapes = {("observation", "state"): (3,)}
    config = apply_overrides(
        get_preset("bcq/low_dim/mg"), ["algo.critic_dims=[8]", "algo.actor_dims=[8]", "algo.vae_dims=[8]", "algo.tau=0.3"]
    )
    parts = build_algorithm(config, DataSpec(shapes, {("observation", "state"): "float32"}, 2), None)
    assert [type(u) for u in parts.updaters] == [SoftUpdate]
    with torch.no_grad():
        for p in parts.loss.parameters():
            p.add_(torch.randn_like(p))  # the sources move away from their targets
    targets = [getattr(parts.loss, name) for name in ("target_qvalue_network_params", "target_actor_network_params")]
    before = [t.clone() for t in targets]
    _target_updates(parts.updaters)()
    ours = [t.clone() for t in targets]
    for target, start in zip(targets, before):  # back to the start, then TorchRL's own step
        target.update_(start)
    parts.updaters[0].step()
    for target, mine, start in zip(targets, ours, before):
        assert not (mine == start).all()
        for key, value in target.items(True, True):
            torch.testing.assert_close(mine.get(key), value, msg=str(key))
