"""HBC (robomimic App. C.1, Table 12): its config, its builder and its presets.

A subgoal cVAE (the planner) and a goal-conditioned BC-RNN (the actor), one Adam each,
trained on `"subgoal"` windows (`[B, T]` steps plus the observation `H` steps after each
window's start under `("goal", "observation", ...)`); the rollout follows one prior
subgoal sample for `H` steps at a time. The subgoals are the low-dimensional observation
entries (robomimic runs HBC and IRIS on low-dim observations only).

>>> from manipagents.trainers import get_preset
>>> algo = get_preset("hbc/low_dim/mg").algo
>>> algo.planner.kl_weight, algo.actor.rnn.hidden_size
(0.0005, 100)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from ..builders import ActorConfig, RNNConfig, bc_actor, encoder_kwargs, optimizer_group
from ..config import ConfigError, TrainConfig
from ..parts import Algorithm, AlgorithmParts, DataSpec, OptimizerGroup
from ..presets import DATASET_TYPES, preset_config, table_presets
from .bc_rnn import BCRNNConfig, bc_rnn_loss

__all__ = [
    "ALGORITHM",
    "HBCConfig",
    "PlannerConfig",
    "build_hbc",
    "hierarchy",
    "hierarchy_groups",
    "subgoal_sampler_kwargs",
    "subgoal_shapes",
]


@dataclass
class PlannerConfig:
    """The subgoal cVAE (the "Planner" rows of robomimic Tables 12 and 13).

    Attributes:
        lr: Adam learning rate.
        kl_weight: beta of the VAE (5e-4).
        latent_dim: latent size (16).
        hidden_dims: encoder, decoder and prior hidden sizes.
        prior: `"gmm"` (learned, observation-conditioned) or `"normal"`.
        num_modes: GMM modes.
        learn_mode_weights: learn the GMM weights.
        subgoal_horizon: H, the subgoal's distance in steps; also the rollout's
            subgoal-refresh interval.
        weight_decay: L2 regularisation of Adam.
        max_grad_norm: gradient-norm clipping (None: none).
    """

    lr: float = 1e-3
    kl_weight: float = 5e-4
    latent_dim: int = 16
    hidden_dims: tuple[int, ...] = (1024, 1024)
    prior: Literal["normal", "gmm"] = "gmm"
    num_modes: int = 10
    learn_mode_weights: bool = True
    subgoal_horizon: int = 10
    weight_decay: float = 0.0
    max_grad_norm: float | None = None


def _table_12_actor() -> BCRNNConfig:
    return BCRNNConfig(
        lr=1e-3,
        actor=ActorConfig(head="deterministic", mlp_dims=()),
        rnn=RNNConfig(hidden_size=400, num_layers=2, seq_len=10, horizon=10),
    )


@dataclass
class HBCConfig:
    """HBC (robomimic App. C.1, Table 12).

    Attributes:
        mode: `"separate"` (the actor trains on dataset subgoals) or `"cascade"` (on
            planner samples).
        planner: the subgoal cVAE.
        actor: the goal-conditioned BC-RNN; `rnn.seq_len` is the training window
            length and `rnn.horizon` must equal `planner.subgoal_horizon` (the actor's
            state is reset with every new subgoal).
    """

    mode: Literal["separate", "cascade"] = "separate"
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    actor: BCRNNConfig = field(default_factory=_table_12_actor)


def subgoal_shapes(spec: DataSpec) -> dict[Any, tuple[int, ...]]:
    """The low-dimensional observation entries, which the planner proposes as subgoals."""
    shapes = {key: shape for key, shape in spec.obs_shapes.items() if len(shape) == 1}
    if not shapes:
        raise ConfigError(
            f"HBC and IRIS plan subgoals over low-dimensional observations, and {sorted(map(str, spec.obs_shapes))} "
            "has none: set observation.keys to include some"
        )
    return shapes


def hierarchy(config: TrainConfig, spec: DataSpec) -> tuple[Any, Any]:
    """The subgoal planner of `config.algo.planner` and the actor's `BCRNNLoss` over the goal-conditioned actor."""
    from manipagents.modules import SubgoalPlanner

    algo: HBCConfig = config.algo
    planner_cfg, actor_cfg = algo.planner, algo.actor
    if actor_cfg.rnn.horizon != planner_cfg.subgoal_horizon:
        raise ConfigError(
            f"algo.actor.rnn.horizon={actor_cfg.rnn.horizon} differs from algo.planner.subgoal_horizon="
            f"{planner_cfg.subgoal_horizon}: the rollout resets the actor with every new subgoal, set both"
        )
    subgoals = subgoal_shapes(spec)
    planner = SubgoalPlanner(
        subgoals,
        dict(spec.obs_shapes),
        latent_dim=planner_cfg.latent_dim,
        hidden_dims=planner_cfg.hidden_dims,
        prior=planner_cfg.prior,
        num_modes=planner_cfg.num_modes,
        learn_mode_weights=planner_cfg.learn_mode_weights,
        **encoder_kwargs(config),
    )
    actor = bc_actor(config, spec, actor_cfg.actor, rnn=actor_cfg.rnn, goal_shapes=subgoals)
    return planner, bc_rnn_loss(actor, actor_cfg)


def hierarchy_groups(config: TrainConfig, loss: Any) -> list[OptimizerGroup]:
    """One Adam on the planner (`loss_planner`), one on the actor (`loss_actor`)."""
    planner, actor = config.algo.planner, config.algo.actor
    return [
        optimizer_group("planner", loss.planner, planner.lr, ("loss_planner",), weight_decay=planner.weight_decay, max_grad_norm=planner.max_grad_norm),
        optimizer_group("actor", loss.actor_network, actor.lr, ("loss_actor",), weight_decay=actor.weight_decay, max_grad_norm=actor.max_grad_norm),
    ]


def subgoal_sampler_kwargs(config: TrainConfig) -> dict[str, Any]:
    """Windows of `actor.rnn.seq_len` steps with the subgoal `planner.subgoal_horizon` steps ahead."""
    return {"seq_len": config.algo.actor.rnn.seq_len, "goal_horizon": config.algo.planner.subgoal_horizon}


def build_hbc(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """HBC: planner cVAE and goal-conditioned BC-RNN, one optimiser each; the rollout follows
    one prior subgoal sample for H steps at a time."""
    from manipagents.losses import HBCLoss
    from manipagents.modules import HierarchicalPolicy

    algo: HBCConfig = config.algo
    planner, actor_loss = hierarchy(config, spec)
    loss = HBCLoss(planner, actor_loss, kl_weight=algo.planner.kl_weight, mode=algo.mode)
    policy = HierarchicalPolicy(loss.actor_network, planner, subgoal_horizon=algo.planner.subgoal_horizon)
    return AlgorithmParts(
        loss=loss,
        optimizers=hierarchy_groups(config, loss),
        policy=policy,
        sample_kind="subgoal",
        sampler_kwargs=subgoal_sampler_kwargs(config),
        validation_keys=("loss_planner", "loss_actor"),
        env_transforms=[policy.make_tensordict_primer()],
    )


def hbc_preset(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Table 12: planner LR 1e-3, VAE KL 5e-4, GMM prior, latent 16, [1024, 1024]; actor LR
    1e-3, RNN 400, no MLP; MG: RNN 100 and MLP [1024, 1024]."""
    actor = _table_12_actor()
    if dataset_type == "mg":
        actor = dataclasses.replace(
            actor,
            actor=dataclasses.replace(actor.actor, mlp_dims=(1024, 1024)),
            rnn=dataclasses.replace(actor.rnn, hidden_size=100),
        )
    return preset_config("hbc", obs_mode, dataset_type, HBCConfig(actor=actor))


ALGORITHM = Algorithm("hbc", HBCConfig, build_hbc, table_presets("hbc", hbc_preset, ("low_dim",), DATASET_TYPES))
