"""The online GAIL + PPO trainer: config checks, parts, collected rewards, updates, bad input, checkpoints and resume."""

from __future__ import annotations

import copy
import functools
import os

import pytest
import torch
from tensordict import TensorDict

from manipagents.data import load_lerobot
from manipagents.data.errors import DatasetError
from manipagents.envs import make_env
from manipagents.envs.collect import cached_demonstrations
from manipagents.envs.rewards import LIFT_STAGES
from manipagents.envs.tasks.lift import Lift
from manipagents.envs.transforms import ActionDropping
from manipagents.losses import KL_BETA_BOUNDS, adapt_kl_beta
from manipagents.modules.actor_critic import EncodedMLP
from manipagents.trainers import ConfigError, apply_overrides, get_preset, load_checkpoint, load_policy
from manipagents.trainers.algorithms.gail_ppo import ARM_KEYS, network_keys
from manipagents.trainers.evaluation import RolloutPolicy
from manipagents.trainers.offline import build_parts
from manipagents.trainers.provenance import read_run_record
from manipagents.trainers.online import (
    EpisodeTracker,
    OnlineTrainer,
    _factories,
    _probe_spec,
    check_action_spec,
    demonstration_buffer,
    evaluate_stages,
    make_collector,
    make_curriculum,
    make_online_eval_env,
    make_training_env,
    resume_online,
    stage_rates,
    standardize_networks,
    train_online,
)

os.environ.setdefault("MUJOCO_GL", "egl")

TINY = [
    "algo.num_envs=2", "algo.window=10", "algo.lstm_hidden=8", "algo.low_dim_dims=[8]", "algo.value_dims=[8]",
    "algo.discriminator_dims=[8]", "algo.ppo_updates=2", "algo.discriminator_updates=2", "algo.episode_length=15",
    "train.batch_size=16", "eval.rollouts=2", "eval.num_envs=2", "logging.progress=false",
]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    os.environ.setdefault("MANIPAGENTS_CACHE", str(tmp_path_factory.mktemp("cache")))
    return load_lerobot(cached_demonstrations("Lift", "ph", 4, seed=0))


def _config(*overrides: str):
    return apply_overrides(get_preset("gail_ppo/low_dim/lift"), [*TINY, *overrides])


def _parts(config, demos):
    spec = _probe_spec(config)
    torch.manual_seed(0)
    return spec, build_parts(config, spec, demos, torch.device("cpu"))


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize("value", ["-0.1", "1.5"])
def test_lam_outside_the_unit_interval_is_rejected(value):
    with pytest.raises(ConfigError, match=rf"algo.lam .*\[0, 1\], got {value}"):
        _config(f"algo.lam={value}")


@pytest.mark.parametrize("name", ["input_scale_floor", "discriminator_scale_floor"])
@pytest.mark.parametrize("value", ["0", "-0.1"])
def test_a_non_positive_input_scale_floor_is_rejected(name, value):
    with pytest.raises(ConfigError, match=rf"algo.{name} must be positive, got {value}"):
        _config(f"algo.{name}={value}")


@pytest.mark.parametrize("name", ["gradient_penalty", "discriminator_entropy", "discriminator_updates"])
def test_negative_discriminator_settings_are_rejected(name):
    with pytest.raises(ConfigError, match=rf"algo.{name} must be non-negative, got -1"):
        _config(f"algo.{name}=-1")


def test_discriminator_regularisers_are_terms_of_the_discriminator_optimiser_only(demos):
    plain = {group.name: group.loss_keys for group in _parts(_config(), demos)[1].optimizers}
    assert plain["discriminator"] == ("loss_discriminator",)
    _, parts = _parts(_config("algo.gradient_penalty=10", "algo.discriminator_entropy=0.1"), demos)
    groups = {group.name: group.loss_keys for group in parts.optimizers}
    assert groups["discriminator"] == ("loss_discriminator", "loss_gradient_penalty", "loss_entropy")
    assert groups["policy"] == plain["policy"] == ("loss_objective",)
    loss = parts.loss.discriminator_loss
    assert (loss.gradient_penalty_coeff, loss.entropy_coeff) == (10.0, 0.1)


def test_the_study_variants_are_plain_overrides():
    full = _config()
    assert (full.algo.lam, full.algo.curriculum, full.algo.value_input) == (0.5, True, "privileged")
    keys = network_keys(full)
    assert keys["discriminator"] == ("observation.object",) and not set(ARM_KEYS) & set(keys["discriminator"])
    assert keys["value"] == ("observation.privileged_state",)
    assert _config("algo.lam=0").algo.lam == 0.0 and _config("algo.lam=1").algo.lam == 1.0
    assert _config("algo.curriculum=false").algo.curriculum is False
    policy_inputs = network_keys(_config("algo.value_input=observation"))
    assert policy_inputs["value"] == policy_inputs["policy"]
    unmasked = network_keys(_config(f"algo.discriminator_keys=[observation.object,{','.join(ARM_KEYS)}]"))
    assert set(ARM_KEYS) < set(unmasked["discriminator"])


def test_the_app_a_preset_follows_the_paper():
    config = get_preset("gail_ppo/image/stack")
    algo = config.algo
    assert (algo.policy_lr, algo.value_lr, algo.discriminator_lr, algo.auxiliary_lr) == (1e-4, 1e-3, 1e-4, 1e-4)
    assert (algo.window, algo.ppo_updates, algo.discriminator_updates, algo.auxiliary_updates) == (50, 50, 5, 5)
    assert (algo.lstm_hidden, algo.init_log_std, algo.discriminator_dims, algo.episode_length) == (100, -1.0, (100, 64), 500)
    assert algo.auxiliary and "observation.images.agentview" in network_keys(config)["policy"]


# --------------------------------------------------------------------------- parts


def test_each_network_reads_only_its_own_keys_and_optimisers_partition_them(demos):
    config = _config()
    _, parts = _parts(config, demos)
    losses = parts.loss
    assert set(parts.policy.in_keys) >= {("observation", "object"), ("observation", "robot0_eef_pos")}
    assert ("observation", "privileged_state") not in parts.policy.in_keys
    assert losses.ppo.critic_network.in_keys == [("observation", "privileged_state")]
    assert losses.discriminator_loss.discriminator.in_keys == [("observation", "object")]
    owned = [p for group in parts.optimizers for p in group.parameters]
    assert len({id(p) for p in owned}) == len(owned)
    assert {id(p) for p in owned} == {id(p) for p in losses.parameters() if p.requires_grad}
    lrs = {group.name: group.optimizer.param_groups[0]["lr"] for group in parts.optimizers}
    assert lrs == {"policy": config.algo.policy_lr, "value": config.algo.value_lr, "discriminator": config.algo.discriminator_lr}


def test_discriminator_feature_dims_select_app_c_s_displacement_and_are_standardised_on_it(demos):
    config = _config("algo.discriminator_feature_dims=[7,8,9]")  # Lift: gripper minus cube (App. C)
    spec, parts = _parts(config, demos)
    standardize_networks(config, parts, spec, demos)
    discriminator = parts.loss.discriminator_loss.discriminator
    assert discriminator.mlp[0].in_features == 3
    displacement = demos.as_tensordict()["observation", "object"][..., 7:10].reshape(-1, 3)
    torch.testing.assert_close(discriminator.feature_loc, displacement.mean(0))
    torch.testing.assert_close(discriminator.feature_scale, displacement.std(0).clamp_min(config.algo.discriminator_scale_floor))


def _batches(config, parts, demos, count):
    curriculum = make_curriculum(config, demos)
    collector = make_collector(
        config, functools.partial(make_training_env, config, parts, curriculum), parts.policy, parts.loss.reward,
        total_frames=count * config.algo.frames_per_batch, seed=0,
    )
    batches = [batch for batch in collector]
    collector.shutdown()
    return batches


def test_collected_batches_carry_their_own_task_reward_and_the_hybrid_reward(demos):
    config = _config()
    _, parts = _parts(config, demos)
    batches = _batches(config, parts, demos, 3)
    stage_reward = torch.tensor(LIFT_STAGES.values)
    for batch in batches:
        assert batch.shape == (2, 10)
        nxt = batch["next"]
        torch.testing.assert_close(nxt["reward_task"], stage_reward[nxt["stage"]])  # staged reward of this batch
        torch.testing.assert_close(nxt["reward"], 0.5 * nxt["reward_gail"] + 0.5 * nxt["reward_task"])
    # the curriculum starts episodes above stage 0 (control for the check above)
    assert any(bool((batch["next", "stage"] > 0).any()) for batch in batches)


def _trainer(config, parts, spec, demos):
    buffer = demonstration_buffer(config, parts, demos, seed=0)
    return OnlineTrainer(config, parts, spec, demonstrations=buffer, factories=_factories(config, parts, None))


def test_each_phase_moves_only_its_own_networks_and_beta_adapts_once_per_batch(demos):
    config = _config("algo.curriculum=false")
    spec, parts = _parts(config, demos)
    trainer = _trainer(config, parts, spec, demos)
    (batch,) = _batches(config, parts, demos, 1)
    groups = {group.name: group for group in parts.optimizers}

    def snapshot():
        return {name: [p.detach().clone() for p in group.parameters] for name, group in groups.items()}

    def moved(before):
        return {n for n, ps in before.items() if any(not torch.equal(a, b) for a, b in zip(ps, groups[n].parameters))}

    before = snapshot()
    beta = float(parts.loss.ppo.beta)
    metrics = trainer.ppo_updates(batch)
    assert moved(before) == {"policy", "value"}
    assert metrics["ppo/beta"] in (2 * beta, beta, beta / 2)
    before = snapshot()
    metrics = trainer.discriminator_updates(batch)
    assert moved(before) == {"discriminator"}
    assert 0.0 <= metrics["discriminator/expert_accuracy"] <= 1.0


def test_the_discriminator_pauses_while_its_accuracy_reaches_the_cap(demos):
    config = _config("algo.curriculum=false", "algo.discriminator_updates=4", "algo.discriminator_max_accuracy=0.9")
    spec, parts = _parts(config, demos)
    trainer = _trainer(config, parts, spec, demos)
    (batch,) = _batches(config, parts, demos, 1)
    params = parts.loss.discriminator_loss.discriminator.parameters

    def moved(before):
        return any(not torch.equal(a, b) for a, b in zip(before, params()))

    before = [p.detach().clone() for p in params()]
    metrics = trainer.discriminator_updates(batch)  # untrained: near chance, every update runs
    assert metrics["discriminator/skipped"] == 0.0 and moved(before)
    config.algo.discriminator_max_accuracy = None
    for _ in range(200):  # the untrained policy's frames are easy to tell from the demonstrations
        metrics = trainer.discriminator_updates(batch)
    accuracy = (metrics["discriminator/expert_accuracy"] + metrics["discriminator/policy_accuracy"]) / 2
    assert accuracy >= 0.95 and "discriminator/skipped" not in metrics
    config.algo.discriminator_max_accuracy = 0.75  # below the accuracy of every batch of the trained D
    before = [p.detach().clone() for p in params()]
    metrics = trainer.discriminator_updates(batch)
    assert metrics["discriminator/skipped"] == 1.0 and not moved(before)


@pytest.mark.parametrize("value", ["-0.1", "1.0"])
def test_an_action_dropping_probability_outside_its_range_is_rejected(value):
    with pytest.raises(ConfigError, match=rf"algo.action_dropping .*\[0, 1\), got {value}"):
        _config(f"algo.action_dropping={value}")


def test_training_envs_drop_actions_as_app_b_and_the_batch_keeps_the_policys_action(demos):
    config = _config("algo.action_dropping=0.5", "algo.num_envs=4", "algo.window=40")
    _, parts = _parts(config, demos)
    batches = _batches(config, parts, demos, 2)
    trainer = OnlineTrainer(config, parts, _probe_spec(config), demonstrations=None, factories=None, run_dir=None)
    frames, dropped_steps = 0, 0
    for batch in batches:
        nxt = batch["next"]
        action, executed, dropped = batch["action"], nxt["action_executed"], nxt["action_dropped"].squeeze(-1)
        first = batch["is_init"].squeeze(-1)
        assert not (dropped & first).any()  # an episode's first action is always executed
        assert torch.equal(executed[~dropped], action[~dropped])
        # a dropped step repeats the action executed one step before, in the same env and episode
        later = dropped[:, 1:] & ~first[:, 1:]
        assert torch.equal(executed[:, 1:][later], executed[:, :-1][later])
        frames += (~first).sum().item()
        dropped_steps += dropped.sum().item()
        assert trainer.batch_statistics(batch)["train/action_dropped"] == pytest.approx(dropped.float().mean().item())
    # 296 steps after the first of an episode, each dropped with probability 0.5: 0.5 +- 0.09 is 3.1 sigma
    assert abs(dropped_steps / frames - 0.5) < 0.09, (dropped_steps, frames)
    eval_env = make_online_eval_env(config, parts, num_envs=2, obs_mode="low_dim", seed=0)
    assert not any(isinstance(t, ActionDropping) for t in eval_env.transform)  # evaluation never drops
    eval_env.close()


def test_fine_tuning_with_action_dropping_starts_from_the_given_weights(demos, tmp_path):
    # App. B: a trained policy trained on with dropped actions (here with zero learning rates, so that
    # the fine-tuned run's weights must be exactly the ones it was given)
    first = train_online(_config("algo.total_frames=20", "eval.every_epochs=0", f"output_dir={tmp_path / 'a'}",
                                 f"dataset={demos.root}"), source=demos)
    weights = first.run_dir / "checkpoints" / "last.pt"
    frozen = ["algo.policy_lr=0", "algo.value_lr=0", "algo.discriminator_lr=0"]
    tuned = train_online(_config("algo.total_frames=40", "eval.every_epochs=0", f"output_dir={tmp_path / 'b'}",
                                 f"dataset={demos.root}", f"train.init_weights={weights}", "algo.action_dropping=0.5",
                                 *frozen), source=demos)
    before = load_checkpoint(weights)["model"]
    after = load_checkpoint(tuned.run_dir / "checkpoints" / "last.pt")["model"]
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before if "beta" not in k)  # statistics included
    assert all(0.0 < row["train/action_dropped"] < 1.0 for row in tuned.history)
    assert "train/action_dropped" not in first.history[0]


def test_without_action_dropping_the_training_envs_execute_every_action(demos):
    config = _config()
    _, parts = _parts(config, demos)
    env = make_training_env(config, parts, None, seed=0)
    assert not any(isinstance(t, ActionDropping) for t in env.transform)
    assert "action_dropped" not in env.rollout(3)["next"].keys()
    env.close()


@pytest.mark.parametrize("value", ["0.5", "1.01"])
def test_a_discriminator_accuracy_cap_outside_its_range_is_rejected(value):
    with pytest.raises(ConfigError, match=rf"algo.discriminator_max_accuracy must lie in \(0.5, 1\] or be none, got {value}"):
        _config(f"algo.discriminator_max_accuracy={value}")


def test_kl_beta_follows_the_distributed_ppo_rule():
    ppo = type("P", (), {"dtarg": 0.01, "beta": torch.tensor(1.0)})()
    assert adapt_kl_beta(ppo, 0.02) == 2.0  # above 1.5 dtarg: doubled
    assert adapt_kl_beta(ppo, 0.01) == 2.0  # inside [dtarg / 1.5, 1.5 dtarg]: kept
    assert adapt_kl_beta(ppo, 0.001) == 1.0  # below dtarg / 1.5: halved


def test_kl_beta_stays_within_its_bounds_and_recovers_from_the_floor():
    # without a floor, 150 halvings from 1 underflow float32 to exactly 0, where doubling is stuck
    ppo = type("P", (), {"dtarg": 0.01, "beta": torch.tensor(1.0)})()
    low, high = KL_BETA_BOUNDS
    for _ in range(200):
        adapt_kl_beta(ppo, 0.0)
    assert float(ppo.beta) == pytest.approx(low)
    doublings = 0
    while adapt_kl_beta(ppo, 1.0) < 1.0:
        doublings += 1
    assert doublings == 13  # 1e-4 * 2^14 > 1
    for _ in range(200):
        adapt_kl_beta(ppo, 1.0)
    assert float(ppo.beta) == pytest.approx(high)


def test_episode_tracker_joins_episodes_across_windows():
    tracker = EpisodeTracker(2)

    def window(task, stage, done):
        n = {
            "reward_task": torch.tensor(task, dtype=torch.float32).unsqueeze(-1),
            "reward_gail": torch.ones(2, 2, 1),
            "stage": torch.tensor(stage).unsqueeze(-1),
            "success": torch.tensor(stage).unsqueeze(-1) == 2,
            "done": torch.tensor(done).unsqueeze(-1),
        }
        return TensorDict({"next": TensorDict(n, [2, 2])}, [2, 2])

    assert tracker.update(window([[1, 2], [0, 0]], [[1, 2], [0, 0]], [[False, False], [False, True]])) == {
        "episode/task_return": 0.0, "episode/gail_return": 2.0, "episode/stage": 0.0, "episode/success": 0.0,
    }
    out = tracker.update(window([[3, 4], [5, 0]], [[0, 0], [1, 0]], [[True, False], [False, True]]))
    # env 0: 1 + 2 + 3 over three steps, stage 2 reached; env 1: its second episode, 5 + 0
    assert out == {"episode/task_return": 5.5, "episode/gail_return": 2.5, "episode/stage": 1.5, "episode/success": 0.5}


def test_stage_evaluation_counts_each_episode_up_to_its_first_end(demos):
    from tensordict.nn import TensorDictModule

    from manipagents.envs import DemoCurriculumReset

    reach = DemoCurriculumReset.from_dataset(demos, eps=0.0).clusters[1]
    curriculum = DemoCurriculumReset("Lift", {1: reach[:1]}, eps=0.0)  # every episode starts in reach of the cube
    still = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 7), [("observation", "object")], ["action"])

    def env():
        return make_env("Lift", 2, horizon=3, reward="staged", seed=0, curriculum=curriculum, terminate_on_success=False)

    # the rollout runs 5 steps, past the 3-step episodes: the restarted episodes must not count
    result, stages = evaluate_stages(env(), still, 3, horizon=5, seed=0)
    by_hand = env()
    by_hand.set_seed(0)
    first = by_hand.rollout(3, still)["next"]
    assert result.num_rollouts == 3 and result.mean_length == 3.0
    assert stages[:2].tolist() == first["stage"].squeeze(-1).amax(-1).tolist() and stages.min() >= 1
    returns = first["reward"].squeeze(-1).sum(-1)
    assert abs(result.mean_return - float(torch.cat([returns, returns[:1]]).mean())) < 1e-6
    assert stage_rates(stages, 2)["eval/stage_1_rate"] == 1.0


# --------------------------------------------------------------------------- input standardisation


def _first_layer_inputs(network, td):
    """What the first linear layer of `network`'s low-dim MLP receives on `td`."""
    (mlp,) = [m for m in network.modules() if isinstance(m, EncodedMLP)]
    first = next(m for m in mlp.mlp.modules() if isinstance(m, torch.nn.Linear))
    seen = []
    handle = first.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach()))
    with torch.no_grad():
        network(td)
    handle.remove()
    return seen[0].reshape(-1, first.in_features)


def _standardised_by_hand(raw: torch.Tensor, floor: float) -> torch.Tensor:
    return (raw - raw.mean(0)) / raw.std(0).clamp_min(floor)


def test_the_policy_and_the_value_see_inputs_standardised_by_the_demonstrations(demos):
    config = _config(f"dataset={demos.root}", "algo.input_scale_floor=0.05")
    spec, parts = _parts(config, demos)
    raw_policy, raw_value = copy.deepcopy(parts.policy), copy.deepcopy(parts.loss.ppo.critic_network)
    standardize_networks(config, parts, spec, demos)
    steps = demos.as_tensordict()
    observations = steps.select(*parts.policy.in_keys, strict=False)
    observations["is_init"] = torch.ones(steps.shape[0], 1, dtype=torch.bool)
    raw = _first_layer_inputs(raw_policy, observations.clone())
    assert (raw.std(0) < 0.1).sum() >= 10  # positions in metres: the raw inputs barely vary
    assert torch.allclose(_first_layer_inputs(parts.policy, observations), _standardised_by_hand(raw, 0.05), atol=1e-4)
    # the value's privileged state as the env emits it at each demonstration state (not the stored slice)
    env = Lift(extra_obs=("privileged",))
    privileged = torch.stack([
        torch.as_tensor(env.reset(options={"state": state.numpy()})[0]["privileged_state"]) for state in steps["state"]
    ]).float()
    states = TensorDict({("observation", "privileged_state"): privileged}, [len(privileged)])
    raw = _first_layer_inputs(raw_value, states.clone())
    value_in = _first_layer_inputs(parts.loss.ppo.critic_network, states)
    assert torch.allclose(value_in, _standardised_by_hand(raw, 0.05), atol=1e-3)


def test_the_discriminator_sees_inputs_standardised_with_its_own_floor(demos):
    config = _config(f"dataset={demos.root}", "algo.discriminator_scale_floor=0.05", "algo.input_scale_floor=0.3")
    spec, parts = _parts(config, demos)
    discriminator = parts.loss.discriminator_loss.discriminator
    standardize_networks(config, parts, spec, demos)
    raw = demos.as_tensordict().get(("observation", "object")).float()
    assert torch.allclose(discriminator.feature_scale, raw.std(0).clamp_min(0.05))
    assert (raw.std(0) < 0.05).any() and (raw.std(0) > 0.05).any()  # the floor binds on some features only


def test_a_reloaded_policy_acts_as_the_trained_one(demos, tmp_path):
    config = _config(f"dataset={demos.root}")
    spec, parts = _parts(config, demos)
    raw = copy.deepcopy(parts.policy)  # same weights, identity statistics
    standardize_networks(config, parts, spec, demos)
    trainer = OnlineTrainer(config, parts, spec, demonstrations=None, factories=None, run_dir=tmp_path)
    trainer.save(["last"])
    loaded = load_policy(tmp_path / "checkpoints" / "last.pt")

    def actions(policy):
        env = make_env("Lift", 2, horizon=5, seed=3)
        env.append_transform(parts.env_transforms[0].clone())
        with torch.no_grad():
            return env.rollout(5, policy)["action"]

    trained = actions(RolloutPolicy(parts.policy, deterministic=True))
    assert torch.equal(actions(loaded.policy), trained)
    assert not torch.allclose(actions(RolloutPolicy(raw, deterministic=True)), trained, atol=1e-3)


# --------------------------------------------------------------------------- bad input


def test_demonstrations_lacking_a_discriminator_key_name_it(demos):
    config = _config("algo.discriminator_keys=[observation.object,observation.privileged_state]")
    _, parts = _parts(config, demos)
    with pytest.raises(DatasetError, match=r"lack \['observation.privileged_state'\], read by the discriminator"):
        demonstration_buffer(config, parts, demos, seed=0)


def test_a_dataset_without_states_is_refused_when_the_curriculum_is_on(demos):
    stateless = copy.copy(demos)
    stateless.features = {name: f for name, f in demos.features.items() if name != "state"}
    with pytest.raises(DatasetError, match="no 'state' feature"):
        make_curriculum(_config(), stateless)
    assert make_curriculum(_config("algo.curriculum=false"), stateless) is None


def test_an_env_whose_actions_do_not_fit_the_policy_is_refused(demos):
    spec, _ = _parts(_config(), demos)
    env = make_env("Lift", seed=0)
    check_action_spec(env, spec)  # the control: the Lift env fits
    wider = type(spec)(obs_shapes=spec.obs_shapes, obs_dtypes=spec.obs_dtypes, action_dim=9)
    with pytest.raises(ValueError, match=r"takes 7-D actions .* built for 9-D actions"):
        check_action_spec(env, wider, "training env")
    env.close()


# --------------------------------------------------------------------------- end to end


def test_training_checkpoints_reports_and_resumes(demos, tmp_path, capsys):
    config = _config(
        "algo.total_frames=60", "eval.every_epochs=2", f"output_dir={tmp_path}", f"dataset={demos.root}",
        "train.checkpoint_every=1",
    )
    called = []  # (epoch, frames the trainer has collected, the batch's metrics) at every callback
    result = train_online(config, source=demos, callbacks=[lambda t, epoch, m: called.append((epoch, t.frames, dict(m)))])
    run = result.run_dir
    assert [(epoch, frames) for epoch, frames, _ in called] == [(1, 20), (2, 40), (3, 60)]
    # after the batch's updates, evaluation and logging: the logged rows are the callbacks' metrics
    assert [{"epoch": float(epoch), **metrics} for epoch, _, metrics in called] == result.history
    out = capsys.readouterr().out
    assert "best checkpoint: batch" in out and "success rate" in out
    assert [row["epoch"] for row in result.history] == [1.0, 2.0, 3.0]
    assert [row["frames"] for row in result.history] == [20.0, 40.0, 60.0]
    assert {"eval/success_rate", "train/gail_reward", "discriminator/expert_accuracy"} <= set(result.history[1])
    last = load_checkpoint(run / "checkpoints" / "last.pt")
    assert (last["epoch"], last["step"]) == (3, 60)
    assert (run / "checkpoints" / "best_success.pt").is_file() and (run / "report.txt").is_file()
    record = read_run_record(run)  # the run's provenance, as the offline trainer writes it
    assert record["config"]["algo"]["total_frames"] == 60 and record["dataset"]["path"] == str(demos.root)
    evaluated = {str(int(row["epoch"])): row["eval/success_rate"] for row in result.history if "eval/success_rate" in row}
    assert {epoch: e["success_rate"] for epoch, e in record["scores"]["evaluations"].items()} == evaluated
    loaded = load_policy(run / "checkpoints" / "last.pt")  # a checkpoint deploys without the demonstrations
    env = loaded.make_env(1)
    with torch.no_grad():
        assert env.rollout(3, loaded.policy)["action"].shape == (3, 7)
    env.close()

    epochs = []
    resumed = resume_online(run, overrides=["algo.total_frames=100"], source=demos,
                            callbacks=[lambda t, epoch, m: epochs.append(epoch)])
    assert epochs == [4, 5]
    assert [row["epoch"] for row in resumed.history] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert resumed.history[:3] == result.history
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 100
    assert read_run_record(run)["resumed"]
