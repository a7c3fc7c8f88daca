"""HBC and IRIS in the trainer: presets of Tables 12 and 13, built parts, config errors, a short run."""

from __future__ import annotations

import pytest
import torch

from manipagents.trainers import build_algorithm, get_preset, load_policy, train
from manipagents.trainers.config import ConfigError, apply_overrides, config_from_dict, config_to_dict
from manipagents.trainers.offline import data_spec, observation_keys

from .synthetic import SyntheticSource

SMALL = ["algo.planner.hidden_dims=[16]", "algo.actor.rnn.hidden_size=16"]
SMALL_VALUE = ["algo.value.critic_dims=[16]", "algo.value.vae_dims=[16]", "algo.value.actor_dims=[16]"]


def test_hbc_presets_follow_table_12():
    for dataset_type in ("ph", "mh", "mg"):
        algo = get_preset(f"hbc/low_dim/{dataset_type}").algo
        planner = algo.planner
        assert (planner.lr, planner.kl_weight, planner.prior, planner.latent_dim) == (1e-3, 5e-4, "gmm", 16)
        assert planner.hidden_dims == (1024, 1024) and planner.subgoal_horizon == 10
        assert algo.actor.lr == 1e-3 and algo.actor.actor.head == "deterministic" and algo.mode == "separate"
        mg = dataset_type == "mg"
        assert algo.actor.rnn.hidden_size == (100 if mg else 400)
        assert algo.actor.actor.mlp_dims == ((1024, 1024) if mg else ())


def test_iris_presets_follow_table_13():
    for dataset_type in ("ph", "mh", "mg"):
        config = get_preset(f"iris/low_dim/{dataset_type}")
        algo, value = config.algo, config.algo.value
        assert algo.planner.kl_weight == 5e-4 and algo.actor.rnn.hidden_size == 400 and algo.actor.actor.mlp_dims == ()
        assert algo.num_subgoals == 100
        assert (value.num_action_samples, value.num_eval_action_samples, value.action_sampler_lr) == (10, 100, 1e-4)
        mh, mg = dataset_type == "mh", dataset_type == "mg"
        assert value.critic_lr == (1e-4 if mh else 1e-3)
        assert value.vae_kl_weight == (0.05 if mh else 0.5)
        assert value.perturbation == mg and value.tau == (5e-3 if mg else 5e-4)
        assert config_from_dict(config_to_dict(config)) == config
    assert get_preset("iris/low_dim/mg").train.valid_split is None


def _parts(preset: str, *overrides: str):
    source = SyntheticSource()
    config = apply_overrides(get_preset(preset), [*SMALL, *(SMALL_VALUE if preset.startswith("iris") else []), *overrides])
    spec = data_spec(source, observation_keys(config, source))
    return config, build_algorithm(config, spec, source)


def test_iris_parts_give_the_value_its_own_optimisers_and_updater():
    config, parts = _parts("iris/low_dim/mg")
    names = {group.name: group for group in parts.optimizers}
    assert set(names) == {"planner", "actor", "value_action_sampler", "value_critic", "value_actor"}
    assert names["value_critic"].loss_keys == ("loss_value_qvalue",)
    assert names["value_critic"].optimizer.param_groups[0]["lr"] == config.algo.value.critic_lr
    owned = [p for group in parts.optimizers for p in group.parameters]
    assert {id(p) for p in owned} == {id(p) for p in parts.loss.parameters() if p.requires_grad}
    value = parts.loss.value_loss
    with torch.no_grad():
        value.qvalue_network_params.apply_(lambda p: p.add_(1.0))
    before = value.target_qvalue_network_params.clone()
    (updater,) = parts.updaters
    updater.step()  # tau = 5e-3 (MG) on the value's critics
    expected = before.apply(lambda t, o: 0.995 * t + 0.005 * o.detach(), value.qvalue_network_params)
    for key in expected.keys(True, True):
        torch.testing.assert_close(value.target_qvalue_network_params.get(key), expected.get(key))
    assert parts.sample_kind == "subgoal" and parts.sampler_kwargs == {"seq_len": 10, "goal_horizon": 10}
    keys = parts.sample_keys(SyntheticSource())
    assert ("next", "reward") in keys and ("next", "terminated") in keys
    assert parts.policy.planner.num_subgoals == 100 and parts.policy.planner.value.num_action_samples == 100


def test_hierarchical_config_errors_name_the_keys():
    with pytest.raises(ConfigError, match="algo.actor.rnn.horizon"):
        _parts("hbc/low_dim/ph", "algo.planner.subgoal_horizon=5")
    with pytest.raises(ConfigError, match="algo.value.n_step"):
        _parts("iris/low_dim/ph", "algo.value.n_step=3")


@pytest.mark.parametrize("preset", ["hbc/low_dim/ph", "iris/low_dim/mg"])
def test_short_run_with_rollouts_and_a_reloaded_policy(tmp_path, preset):
    overrides = [
        *SMALL, *(SMALL_VALUE if preset.startswith("iris") else []),
        "algo.num_subgoals=5" if preset.startswith("iris") else "algo.mode=cascade",
        "env=Lift", "train.num_epochs=2", "train.steps_per_epoch=3", "train.batch_size=8",
        "train.validation_batches=1", "eval.every_epochs=1", "eval.rollouts=2", "eval.num_envs=2",
        "eval.horizon=15", "logging.progress=false", "logging.plot=false", f"output_dir={tmp_path}",
    ]
    config = apply_overrides(get_preset(preset), overrides)
    if config.train.valid_split is None:
        config = apply_overrides(config, ["train.valid_split=valid", "train.train_split=train"])
    result = train(config, source=SyntheticSource())
    assert [row["epoch"] for row in result.history] == [1, 2]
    assert all("valid/loss_planner" in row and "eval/success_rate" in row for row in result.history)
    loaded = load_policy(result.run_dir / "checkpoints" / "last.pt")
    env = loaded.make_env(num_envs=2, seed=0)
    with torch.no_grad():
        rollout = env.rollout(12, loaded.policy, break_when_any_done=False)
    env.close()
    assert rollout["action"].shape == (2, 12, 7)
    assert rollout["subgoal_step"][0, :11, 0].tolist() == list(range(11))


def test_interrupted_iris_run_resumes_exactly(tmp_path):
    from manipagents.trainers import load_checkpoint, resume

    source = SyntheticSource()
    overrides = [
        *SMALL, *SMALL_VALUE, "train.num_epochs=3", "train.steps_per_epoch=3", "train.batch_size=8",
        "train.validation_batches=1", "eval.every_epochs=0", "logging.progress=false", "logging.plot=false",
    ]
    config = apply_overrides(get_preset("iris/low_dim/ph"), overrides)
    full = train(config, source=source, run_dir=tmp_path / "full")

    class Interrupted(Exception):
        pass

    def stop_after_two(trainer, epoch, metrics):
        if epoch == 2:
            raise Interrupted

    with pytest.raises(Interrupted):
        train(config, source=source, run_dir=tmp_path / "cut", callbacks=[stop_after_two])
    resumed = resume(tmp_path / "cut", source=source)
    keys = ["train/loss_value_qvalue", "train/loss_planner", "valid/loss"]
    assert [[row[k] for k in keys] for row in resumed.history] == [[row[k] for k in keys] for row in full.history]
    a, b = (load_checkpoint(tmp_path / run / "checkpoints" / "last.pt")["model"] for run in ("full", "cut"))
    assert any("target_qvalue_network_params" in k for k in a)
    assert all(torch.equal(a[k], b[k]) for k in a)
