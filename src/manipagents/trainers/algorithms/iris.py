"""IRIS (robomimic App. C.4, Table 13): its config, its builder and its presets.

HBC's planner and goal-conditioned actor plus a BCQ value over the subgoal entries, trained
on each window's first transition; the rollout follows the best of N planner subgoals. The
value is built by BCQ's builder from `algo.value` (a `BCQConfig`); its terms and
optimisers carry a `value_` prefix.

>>> from manipagents.trainers import get_preset
>>> config = get_preset("iris/low_dim/mh")
>>> config.algo.value.critic_lr, config.algo.value.vae_kl_weight, config.algo.planner.kl_weight
(0.0001, 0.05, 0.0005)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..config import ConfigError, TrainConfig
from ..parts import Algorithm, AlgorithmParts, DataSpec, OptimizerGroup
from ..presets import DATASET_TYPES, preset_config, table_presets
from .bcq import BCQConfig, build_bcq
from .hbc import HBCConfig, hierarchy, hierarchy_groups, subgoal_sampler_kwargs, subgoal_shapes

__all__ = ["ALGORITHM", "IRISConfig", "build_iris"]


def _table_13_value() -> BCQConfig:
    return BCQConfig(
        critic_lr=1e-3,
        action_sampler_lr=1e-4,
        actor_lr=1e-3,
        vae_kl_weight=0.5,
        vae_latent_dim=16,
        tau=5e-4,
        num_action_samples=10,
        num_eval_action_samples=100,
    )


@dataclass
class IRISConfig(HBCConfig):
    """IRIS (robomimic App. C.4, Table 13): HBC plus a BCQ value scoring the planner's subgoals.

    Attributes:
        num_subgoals: N, subgoals sampled and scored at every refresh (100).
        value: the BCQ value; `num_eval_action_samples` actions score each subgoal
            (`V(sg) = max_a Q_1(sg, a)`), `n_step` must be 1.
    """

    num_subgoals: int = 100
    value: BCQConfig = field(default_factory=_table_13_value)


def build_iris(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """IRIS: HBC's planner and actor plus a BCQ value over the subgoal entries; the rollout
    follows the best of N subgoals."""
    from manipagents.losses import IRISLoss
    from manipagents.modules import HierarchicalPolicy, ValueGuidedPlanner

    algo: IRISConfig = config.algo
    if algo.value.n_step != 1:
        raise ConfigError(
            f"algo.value.n_step={algo.value.n_step}: IRIS trains its value on the 1-step transitions its "
            "subgoal windows start with; set algo.value.n_step=1"
        )
    planner, actor_loss = hierarchy(config, spec)
    value_spec = dataclasses.replace(spec, obs_shapes=subgoal_shapes(spec))
    value = build_bcq(dataclasses.replace(config, algorithm="bcq", algo=algo.value), value_spec, source)
    loss = IRISLoss(planner, actor_loss, value.loss, kl_weight=algo.planner.kl_weight, mode=algo.mode)
    value_groups = [
        OptimizerGroup(f"value_{group.name}", group.optimizer, tuple(map(IRISLoss.value_term, group.loss_keys)), group.max_grad_norm)
        for group in value.optimizers
    ]
    scorer = loss.state_value(algo.value.num_eval_action_samples)
    high_level = ValueGuidedPlanner(planner, scorer, num_subgoals=algo.num_subgoals)
    policy = HierarchicalPolicy(loss.actor_network, high_level, subgoal_horizon=algo.planner.subgoal_horizon)
    return AlgorithmParts(
        loss=loss,
        optimizers=[*hierarchy_groups(config, loss), *value_groups],
        policy=policy,
        sample_kind="subgoal",
        sampler_kwargs=subgoal_sampler_kwargs(config),
        validation_keys=("loss_planner", "loss_actor", *map(IRISLoss.value_term, value.validation_keys)),
        updaters=value.updaters,
        env_transforms=[policy.make_tensordict_primer()],
    )


def iris_preset(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Table 13: HBC's planner and actor; value LR 1e-3 and KL 0.5 (MH: 1e-4 and 0.05),
    action-sampler LR 1e-4, [10, 100] action samples, tau 5e-4; MG: perturbation actor and
    tau 5e-3 (D.2)."""
    mh, mg = dataset_type == "mh", dataset_type == "mg"
    value = dataclasses.replace(
        _table_13_value(),
        critic_lr=1e-4 if mh else 1e-3,
        vae_kl_weight=0.05 if mh else 0.5,
        perturbation=mg,
        tau=5e-3 if mg else 5e-4,
    )
    return preset_config("iris", obs_mode, dataset_type, IRISConfig(value=value))


ALGORITHM = Algorithm("iris", IRISConfig, build_iris, table_presets("iris", iris_preset, ("low_dim",), DATASET_TYPES))
