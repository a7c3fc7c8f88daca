"""CQL with the Lagrange dual (robomimic App. C.3, Tables 14-15): its config, its builder and its presets.

A tanh-Gaussian actor, a critic ensemble, the automatic entropy weight and the Lagrange
multiplier, one Adam each; the actor's mean at rollout.

>>> from manipagents.trainers import get_preset
>>> config = get_preset("cql/image/ph")
>>> config.algo.critic_lr, config.train.batch_size
(0.0001, 8)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from torchrl.objectives import SoftUpdate

from ..builders import bootstrap_flag, encoder_kwargs, optimizer_group
from ..config import TrainConfig
from ..parts import Algorithm, AlgorithmParts, DataSpec
from ..presets import preset_config, table_presets

__all__ = ["ALGORITHM", "CQLConfig", "build_cql"]


@dataclass
class CQLConfig:
    """CQL with the Lagrange dual (robomimic App. C.3, Tables 14-15).

    Attributes:
        critic_lr: Q-network learning rate (also the Lagrange multiplier's).
        actor_lr: policy learning rate (also the entropy weight's).
        critic_dims / actor_dims: MLP hidden sizes.
        num_critics: critics in the ensemble.
        deterministic_backup: drop the entropy term from the target.
        bc_start_steps: gradient steps with the BC actor objective first.
        lagrange_threshold: tau of the Lagrange variant (None or negative: no dual, the fixed
            `cql_weight`, as robomimic's `target_q_gap`).
        cql_weight: the conservative weight without Lagrange.
        num_random: actions per proposal distribution in the log-sum-exp (3x in total).
        target_entropy: entropy target of the tuned weight alpha: `"auto"` for `-|A|`
            (robomimic's `"default"`), a number, or None for a fixed alpha = 1 (robomimic's
            `None`: no entropy tuning).
        tau: target-network soft-update rate.
        gamma: discount.
        n_step: n-step returns.
        infinite_horizon: treat terminal states as absorbing.
        max_grad_norm: gradient-norm clipping of every network (None: none).
    """

    critic_lr: float = 1e-3
    actor_lr: float = 3e-4
    critic_dims: tuple[int, ...] = (300, 400)
    actor_dims: tuple[int, ...] = (300, 400)
    num_critics: int = 2
    deterministic_backup: bool = True
    bc_start_steps: int = 0
    lagrange_threshold: float | None = 5.0
    cql_weight: float = 1.0
    num_random: int = 10
    target_entropy: float | Literal["auto"] | None = "auto"
    tau: float = 5e-3
    gamma: float = 0.99
    n_step: int = 1
    infinite_horizon: bool = False
    max_grad_norm: float | None = None


def build_cql(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """CQL-Lagrange: actor, critics and, when tuned, the entropy weight and the conservative weight, one Adam each."""
    from manipagents.losses import CQLLoss
    from manipagents.modules import CQLPolicy, make_qvalue_ensemble, make_tanh_gaussian_actor

    algo: CQLConfig = config.algo
    shapes, encoder = dict(spec.obs_shapes), encoder_kwargs(config)
    actor = make_tanh_gaussian_actor(shapes, spec.action_dim, algo.actor_dims, **encoder)
    critic = make_qvalue_ensemble(shapes, spec.action_dim, num_critics=algo.num_critics, hidden_dims=algo.critic_dims, **encoder)
    loss = CQLLoss(
        actor,
        critic,
        gamma=algo.gamma,
        num_random=algo.num_random,
        target_entropy=algo.target_entropy,
        lagrange_threshold=algo.lagrange_threshold,
        cql_weight=algo.cql_weight,
        deterministic_backup=algo.deterministic_backup,
        bc_start_steps=algo.bc_start_steps,
        infinite_horizon=algo.infinite_horizon,
    )
    loss.set_keys(terminated=bootstrap_flag(source))
    clip = algo.max_grad_norm
    optimizers = [
        optimizer_group("actor", loss.actor_network_params, algo.actor_lr, ("loss_actor",), max_grad_norm=clip),
        optimizer_group("critic", loss.qvalue_network_params, algo.critic_lr, ("loss_qvalue",), max_grad_norm=clip),
    ]
    if loss.automatic_entropy_tuning:
        optimizers.append(optimizer_group("alpha", [loss.log_alpha], algo.actor_lr, ("loss_alpha",)))
    if loss.with_lagrange:
        optimizers.append(optimizer_group("alpha_prime", [loss.log_alpha_prime], algo.critic_lr, ("loss_alpha_prime",)))
    return AlgorithmParts(
        loss=loss,
        optimizers=optimizers,
        policy=CQLPolicy(actor),
        sample_kind="transition",
        sampler_kwargs={"n_step": algo.n_step, "gamma": algo.gamma},
        validation_keys=("loss_qvalue",),
        updaters=[SoftUpdate(loss, tau=algo.tau)],
    )


def cql_preset(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Tables 14 (low-dim) and 15 (image): Q LR 1e-3 / policy LR 3e-4 (image: 1e-4 both),
    deterministic backup, Lagrange with tau=5, actor [300, 400], batch 1024 (image: 8); the
    tables leave the entropy weight at robomimic's default, tuned towards `-|A|`."""
    image = obs_mode == "image"
    algo = CQLConfig(
        critic_lr=1e-4 if image else 1e-3,
        actor_lr=1e-4 if image else 3e-4,
        actor_dims=(300, 400),
        critic_dims=(300, 400),
        deterministic_backup=True,
        bc_start_steps=0,
        lagrange_threshold=5.0,
        target_entropy="auto",
    )
    return preset_config("cql", obs_mode, dataset_type, algo, batch_size=8 if image else 1024)


ALGORITHM = Algorithm("cql", CQLConfig, build_cql, table_presets("cql", cql_preset))
