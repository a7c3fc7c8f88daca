"""HBC and IRIS in the trainer: configs, builders and the presets of robomimic Tables 12 and 13.

Both train on ``"subgoal"`` windows (``[B, T]`` steps plus the observation ``H`` steps
after each window's start under ``("goal", "observation", ...)``) and roll out a
:class:`~manipagents.modules.hierarchical.HierarchicalPolicy`. IRIS's value is a BCQ
built by the registry's ``bcq`` builder from ``algo.value`` (a
:class:`~manipagents.trainers.config.BCQConfig`); its terms and optimisers carry a
``value_`` prefix. The subgoals are the low-dimensional observation entries (robomimic
runs HBC and IRIS on low-dim observations only).

>>> from manipagents.trainers import get_preset
>>> config = get_preset("iris/low_dim/mh")
>>> config.algo.value.critic_lr, config.algo.value.vae_kl_weight, config.algo.planner.kl_weight
(0.0001, 0.05, 0.0005)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from .algorithms import (
    AlgorithmParts,
    DataSpec,
    OptimizerGroup,
    _bc_loss_kwargs,
    adam,
    build_algorithm,
    encoder_kwargs,
    register_algorithm,
)
from .config import (
    ActorConfig,
    BCQConfig,
    BCRNNConfig,
    ConfigError,
    RNNConfig,
    TrainConfig,
    register_algorithm_config,
)
from .presets import DATASET_TYPES, _base, register_preset

__all__ = ["HBCConfig", "IRISConfig", "PlannerConfig", "build_hbc", "build_iris"]


@dataclass
class PlannerConfig:
    """The subgoal cVAE (the "Planner" rows of robomimic Tables 12 and 13).

    Attributes:
        lr: Adam learning rate.
        kl_weight: beta of the VAE (5e-4).
        latent_dim: latent size (16).
        hidden_dims: encoder, decoder and prior hidden sizes.
        prior: ``"gmm"`` (learned, observation-conditioned) or ``"normal"``.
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


def _hbc_actor() -> BCRNNConfig:
    return BCRNNConfig(
        lr=1e-3,
        actor=ActorConfig(head="deterministic", mlp_dims=()),
        rnn=RNNConfig(hidden_size=400, num_layers=2, seq_len=10, horizon=10),
    )


@dataclass
class HBCConfig:
    """HBC (robomimic App. C.1, Table 12).

    Attributes:
        mode: ``"separate"`` (the actor trains on dataset subgoals) or ``"cascade"`` (on
            planner samples).
        planner: the subgoal cVAE.
        actor: the goal-conditioned BC-RNN; ``rnn.seq_len`` is the training window
            length and ``rnn.horizon`` must equal ``planner.subgoal_horizon`` (the actor's
            state is reset with every new subgoal).
    """

    mode: Literal["separate", "cascade"] = "separate"
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    actor: BCRNNConfig = field(default_factory=_hbc_actor)


def _iris_value() -> BCQConfig:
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
        value: the BCQ value; ``num_eval_action_samples`` actions score each subgoal
            (``V(sg) = max_a Q_1(sg, a)``), ``n_step`` must be 1.
    """

    num_subgoals: int = 100
    value: BCQConfig = field(default_factory=_iris_value)


register_algorithm_config("hbc", HBCConfig)
register_algorithm_config("iris", IRISConfig)


def _subgoal_shapes(spec: DataSpec) -> dict[Any, tuple[int, ...]]:
    shapes = {key: shape for key, shape in spec.obs_shapes.items() if len(shape) == 1}
    if not shapes:
        raise ConfigError(
            f"HBC and IRIS plan subgoals over low-dimensional observations, and {sorted(map(str, spec.obs_shapes))} "
            "has none: set observation.keys to include some"
        )
    return shapes


def _hierarchy(config: TrainConfig, spec: DataSpec) -> tuple[Any, Any]:
    """The subgoal planner and the goal-conditioned actor of ``config.algo``."""
    from manipagents.modules import make_actor
    from manipagents.modules.hierarchical import SubgoalPlanner

    algo: HBCConfig = config.algo
    planner_cfg, actor_cfg = algo.planner, algo.actor
    if actor_cfg.rnn.horizon != planner_cfg.subgoal_horizon:
        raise ConfigError(
            f"algo.actor.rnn.horizon={actor_cfg.rnn.horizon} differs from algo.planner.subgoal_horizon="
            f"{planner_cfg.subgoal_horizon}: the rollout resets the actor with every new subgoal, set both"
        )
    subgoals, enc = _subgoal_shapes(spec), encoder_kwargs(config)
    planner = SubgoalPlanner(
        subgoals,
        dict(spec.obs_shapes),
        latent_dim=planner_cfg.latent_dim,
        hidden_dims=planner_cfg.hidden_dims,
        prior=planner_cfg.prior,
        num_modes=planner_cfg.num_modes,
        learn_mode_weights=planner_cfg.learn_mode_weights,
        **enc,
    )
    head, rnn = actor_cfg.actor, actor_cfg.rnn
    actor = make_actor(
        dict(spec.obs_shapes),
        spec.action_dim,
        head=head.head,
        mlp_dims=tuple(head.mlp_dims),
        rnn={"hidden_size": rnn.hidden_size, "num_layers": rnn.num_layers, "kind": rnn.kind},
        num_modes=head.num_modes,
        min_std=head.min_std,
        low_noise_eval=head.low_noise_eval,
        goal_shapes=subgoals,
        encoder_kwargs=enc,
    )
    return planner, actor


def _hierarchy_groups(config: TrainConfig, loss: Any) -> list[OptimizerGroup]:
    planner_cfg, actor_cfg = config.algo.planner, config.algo.actor
    return [
        OptimizerGroup(
            "planner",
            adam(loss.planner.parameters(), planner_cfg.lr, planner_cfg.weight_decay),
            ("loss_planner",),
            planner_cfg.max_grad_norm,
        ),
        OptimizerGroup(
            "actor",
            adam(loss.actor_network.parameters(), actor_cfg.lr, actor_cfg.weight_decay),
            ("loss_actor",),
            actor_cfg.max_grad_norm,
        ),
    ]


def _hierarchy_kwargs(config: TrainConfig) -> dict[str, Any]:
    algo: HBCConfig = config.algo
    return {
        "kl_weight": algo.planner.kl_weight,
        "mode": algo.mode,
        "count_padding": algo.actor.count_padding,
        **_bc_loss_kwargs(algo.actor),
    }


def _sampler_kwargs(config: TrainConfig) -> dict[str, Any]:
    return {"seq_len": config.algo.actor.rnn.seq_len, "goal_horizon": config.algo.planner.subgoal_horizon}


@register_algorithm("hbc")
def build_hbc(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """HBC (robomimic App. C.1, Table 12): planner cVAE and goal-conditioned BC-RNN, one
    optimiser each; the rollout follows one prior subgoal sample for H steps at a time."""
    from manipagents.losses.hbc import HBCLoss
    from manipagents.modules.hierarchical import HierarchicalPolicy

    planner, actor = _hierarchy(config, spec)
    loss = HBCLoss(planner, actor, **_hierarchy_kwargs(config))
    policy = HierarchicalPolicy(actor, planner, subgoal_horizon=config.algo.planner.subgoal_horizon)
    return AlgorithmParts(
        loss=loss,
        optimizers=_hierarchy_groups(config, loss),
        policy=policy,
        sample_kind="subgoal",
        sample_keys=[*spec.obs_shapes, "action"],
        sampler_kwargs=_sampler_kwargs(config),
        validation_keys=("loss_planner", "loss_actor"),
        env_transforms=[policy.make_tensordict_primer()],
    )


@register_algorithm("iris")
def build_iris(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """IRIS (robomimic App. C.4, Table 13): HBC plus a BCQ value over the subgoal entries,
    trained on each window's first transition; the rollout follows the best of N subgoals."""
    from manipagents.losses.iris import IRISLoss
    from manipagents.modules.hierarchical import HierarchicalPolicy, ValueGuidedPlanner

    algo: IRISConfig = config.algo
    if algo.value.n_step != 1:
        raise ConfigError(
            f"algo.value.n_step={algo.value.n_step}: IRIS trains its value on the 1-step transitions its "
            "subgoal windows start with; set algo.value.n_step=1"
        )
    planner, actor = _hierarchy(config, spec)
    value_spec = dataclasses.replace(spec, obs_shapes=_subgoal_shapes(spec))
    value = build_algorithm(dataclasses.replace(config, algorithm="bcq", algo=algo.value), value_spec, source)
    loss = IRISLoss(planner, actor, value.loss, **_hierarchy_kwargs(config))
    value_groups = [
        OptimizerGroup(
            f"value_{group.name}", group.optimizer, tuple(map(IRISLoss.value_term, group.loss_keys)), group.max_grad_norm
        )
        for group in value.optimizers
    ]
    high_level = ValueGuidedPlanner(
        planner, loss.state_value(algo.value.num_eval_action_samples), num_subgoals=algo.num_subgoals
    )
    policy = HierarchicalPolicy(actor, high_level, subgoal_horizon=algo.planner.subgoal_horizon)
    keys = loss.value_loss.tensor_keys
    value_validation = tuple(IRISLoss.value_term(k) for k in value.validation_keys)
    return AlgorithmParts(
        loss=loss,
        optimizers=[*_hierarchy_groups(config, loss), *value_groups],
        policy=policy,
        sample_kind="subgoal",
        sample_keys=[*spec.obs_shapes, "action", ("next", keys.reward), ("next", keys.terminated)],
        sampler_kwargs=_sampler_kwargs(config),
        validation_keys=("loss_planner", "loss_actor", *value_validation),
        updaters=value.updaters,
        env_transforms=[policy.make_tensordict_primer()],
    )


# --------------------------------------------------------------------------- presets


def _hbc(dataset_type: str) -> TrainConfig:
    """Table 12: planner LR 1e-3, VAE KL 5e-4, GMM prior, latent 16, [1024, 1024]; actor LR
    1e-3, RNN 400, no MLP; MG: RNN 100 and MLP [1024, 1024]."""
    actor = _hbc_actor()
    if dataset_type == "mg":
        actor = dataclasses.replace(
            actor,
            actor=dataclasses.replace(actor.actor, mlp_dims=(1024, 1024)),
            rnn=dataclasses.replace(actor.rnn, hidden_size=100),
        )
    return _base("hbc", "low_dim", dataset_type, HBCConfig(actor=actor))


def _iris(dataset_type: str) -> TrainConfig:
    """Table 13: HBC's planner and actor; value LR 1e-3 and KL 0.5 (MH: 1e-4 and 0.05),
    action-sampler LR 1e-4, [10, 100] action samples, tau 5e-4; MG: perturbation actor and
    tau 5e-3 (D.2)."""
    mh, mg = dataset_type == "mh", dataset_type == "mg"
    value = dataclasses.replace(
        _iris_value(),
        critic_lr=1e-4 if mh else 1e-3,
        vae_kl_weight=0.05 if mh else 0.5,
        perturbation=mg,
        tau=5e-3 if mg else 5e-4,
    )
    return _base("iris", "low_dim", dataset_type, IRISConfig(value=value))


for _dataset_type in DATASET_TYPES:
    for _algorithm, _factory in (("hbc", _hbc), ("iris", _iris)):
        register_preset(f"{_algorithm}/low_dim/{_dataset_type}", lambda f=_factory, d=_dataset_type: f(d))
