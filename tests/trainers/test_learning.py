"""Learning end to end: BC-RNN-GMM solves Lift from proficient demonstrations, BCQ from
machine-generated rollouts of mostly failing policies."""

from __future__ import annotations

import pytest

from manipagents.envs.collect import collect_dataset
from manipagents.trainers import TrainConfig, apply_overrides, get_preset, train
from manipagents.trainers.evaluation import RolloutPolicy, evaluate
from manipagents.trainers.offline import make_eval_env


def _lift_config(tmp_path, preset: str, recipe: str, overrides: list[str]) -> TrainConfig:
    """``preset`` on 100 freshly collected Lift episodes of ``recipe``, 60 epochs of 50 steps."""
    dataset = collect_dataset("Lift", recipe, 100, "low_dim", tmp_path / recipe, workers=2, seed=0, show_progress=False)
    common = [f"dataset={dataset}", f"dataset_cache={tmp_path / 'cache'}", f"output_dir={tmp_path / 'runs'}",
              "train.num_epochs=60", "train.steps_per_epoch=50", "logging.progress=false"]
    return apply_overrides(get_preset(preset), common + overrides)


@pytest.mark.slow
def test_bc_rnn_gmm_learns_lift_from_proficient_demonstrations(tmp_path):
    # The bc_rnn/low_dim/ph preset (Table 8) on a CI budget: 3,000 steps instead of
    # 200,000, so a smaller LSTM, a 10x learning rate and a 0.01 floor on the GMM scales
    # (robomimic found 1e-2 and 1e-4 equivalent at full length; at this length the
    # 1e-4 floor spends the steps on the near-constant action dimensions), and acting
    # with the most likely mode.
    config = _lift_config(
        tmp_path,
        "bc_rnn/low_dim/ph",
        "ph",
        [
            "train.batch_size=64",
            "algo.lr=1e-3",
            "algo.rnn.hidden_size=128",
            "algo.actor.min_std=0.01",
            "eval.every_epochs=30",
            "eval.rollouts=20",
            "eval.num_envs=10",
            "eval.horizon=120",
            "eval.deterministic=true",
        ],
    )
    assert config.algo.actor.head == "gmm" and config.algo.actor.num_modes == 5 and config.algo.rnn.seq_len == 10
    result = train(config)
    assert result.selection.epochs()["last"] == 60
    best = result.selection.rows()[0]
    assert best["checkpoint"] == "best_success"
    assert best["success_rate"] >= 0.8, result.selection.table()
    assert (result.run_dir / "learning_curves.png").is_file()


@pytest.mark.slow
def test_bcq_learns_lift_from_machine_generated_data(tmp_path):
    from manipagents.modules.critics import ArgmaxQPolicy

    # The bcq/low_dim/mg preset (Table 10's MG column) for 3,000 steps instead of 200,000,
    # with the perturbation actor in the critic's target only: acting through it costs our
    # policies most of their successes (its tanh saturates at +-0.05 in six of the seven
    # action dimensions, a near state-independent push along the critic's extrapolation), while
    # training the critic without it leaves the ranking uninformative
    # (docs/robomimic-study.md). The data: 100 fixed-length rollouts of five policies of
    # graded competence, 34 of which ever succeed; 14% of the transitions are rewarded.
    config = _lift_config(
        tmp_path, "bcq/low_dim/mg", "mg", ["env=Lift", "algo.rollout_perturbation=false", "eval.every_epochs=0", "eval.horizon=200"]
    )
    algo = config.algo
    assert algo.perturbation and algo.vae_kl_weight == 0.5 and algo.critic_lr == 1e-3 and algo.tau == 5e-3
    trainers = []
    train(config, callbacks=[lambda trainer, epoch, metrics: trainers.append(trainer)])
    trainer = trainers[-1]
    assert trainer.parts.policy.perturbation is None and trainer.parts.loss.has_actor

    # 50 rollouts of the last weights. What succeeds is the critic's choice among the
    # sampler's 100 proposals: the same networks acting on a single proposal (behaviour
    # cloning through the VAE) do not.
    policy = trainer.parts.policy
    env = make_eval_env(config, trainer.parts, num_envs=10, obs_mode="low_dim", seed=0)
    rates = {}
    for candidates in (100, 1):
        rollout = ArgmaxQPolicy(policy.sampler, policy.critic, num_samples=candidates).eval()
        result = evaluate(env, RolloutPolicy(rollout, normalizer=trainer.normalizer), 50, max_steps=200, seed=7)
        rates[candidates] = result.success_rate
    env.close()
    assert rates[100] >= 0.3, rates
    assert rates[100] >= rates[1] + 0.25, rates
