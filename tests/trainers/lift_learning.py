"""The pieces of the Lift learning tests: datasets, a run, and the success rate of its final
weights or of a control over many rollouts.

A learning test scores the final weights with 50 rollouts instead of the best of a few
20-rollout evaluations: a best-of-evaluations threshold rewards a lucky evaluation of a
policy that swings between evaluations, and 50 rollouts of one policy put the binomial
standard deviation of its success rate at most 0.07.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase

from manipagents.envs.collect import collect_dataset
from manipagents.trainers import TrainConfig, apply_overrides, get_preset, train
from manipagents.trainers.evaluation import RolloutPolicy, evaluate
from manipagents.trainers.offline import OfflineTrainer, build_parts, make_eval_env
from manipagents.trainers.run_setup import seed_everything

EVAL_ROLLOUTS = 50
CONTROL_ROLLOUTS = 20  # a control that must fail: at most 2 successes of 20 for a 0.1 bar
EVAL_SEED = 7


def lift_dataset(root: Path, recipe: str, episodes: int = 100) -> Path:
    """`episodes` scripted Lift episodes of `recipe`, low-dim, collected with seed 0 under `root`."""
    return collect_dataset("Lift", recipe, episodes, "low_dim", root / recipe, workers=2, seed=0, show_progress=False)


def lift_config(dataset: Path, out: Path, preset: str, overrides: list[str], *, seed: int = 0) -> TrainConfig:
    """`preset` on `dataset` with `overrides`, training only (no periodic rollouts: the test scores the final weights)."""
    common = [
        f"dataset={dataset}",
        f"dataset_cache={out / 'cache'}",
        f"output_dir={out / 'runs'}",
        f"seed={seed}",
        "env=Lift",
        "eval.every_epochs=0",
        "logging.progress=false",
        "logging.plot=false",
    ]
    return apply_overrides(get_preset(preset), common + overrides)


def train_to_the_end(config: TrainConfig) -> OfflineTrainer:
    """Train `config`; return the trainer holding the final weights."""
    trainers: list[OfflineTrainer] = []
    train(config, callbacks=[lambda trainer, epoch, metrics: trainers.append(trainer)])
    assert trainers and trainers[-1].epoch == config.train.num_epochs
    return trainers[-1]


def untrained_policy(trainer: OfflineTrainer) -> TensorDictModuleBase:
    """The rollout policy of the same networks as `trainer`'s, at their initial weights (the run's seed)."""
    from manipagents.data import load_lerobot

    seed_everything(trainer.config.seed)
    return build_parts(trainer.config, trainer.spec, load_lerobot(trainer.config.dataset), torch.device("cpu")).policy


def success_rate(trainer: OfflineTrainer, policy: TensorDictModuleBase | None = None, *, rollouts: int = EVAL_ROLLOUTS) -> float:
    """Success rate of `policy` (default: the trained rollout policy) over `rollouts` Lift rollouts
    from fixed initial states, acting as `eval.deterministic` says."""
    config = trainer.config
    policy = trainer.parts.policy if policy is None else policy
    env = make_eval_env(config, trainer.parts, num_envs=10, obs_mode="low_dim", seed=0)
    policy.eval()
    try:
        rollout = RolloutPolicy(policy, normalizer=trainer.normalizer, deterministic=config.eval.deterministic)
        result = evaluate(env, rollout, rollouts, max_steps=trainer.horizon, seed=EVAL_SEED)
    finally:
        env.close()
        policy.train()
    return result.success_rate


def scores(trainer: OfflineTrainer, **controls: Any) -> dict[str, float]:
    """`{"trained": ..., name: ...}`: the success rate of the final weights (50 rollouts) and of
    each control policy (20 rollouts)."""
    controls = {name: success_rate(trainer, policy, rollouts=CONTROL_ROLLOUTS) for name, policy in controls.items()}
    return {"trained": success_rate(trainer), **controls}


def trained_and_untrained(config: TrainConfig) -> dict[str, float]:
    """Train `config`; the success rates of its final weights and, as the control that must
    fail, of the same networks at their initial weights."""
    trainer = train_to_the_end(config)
    return scores(trainer, untrained=untrained_policy(trainer))
