"""BC / BC-GMM (robomimic App. C.1, Tables 6-7): its config, its builder and its presets.

Single steps, one Adam on the actor; a deterministic head regresses the action (MSE, plus
optional smooth-L1 and cosine terms), a Gaussian or GMM head maximises its likelihood.

>>> from manipagents.trainers import get_preset
>>> algo = get_preset("bc/low_dim/mg").algo
>>> algo.lr, algo.actor.head
(0.001, 'deterministic')
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..builders import ActorConfig, bc_actor, optimizer_group
from ..config import ConfigError, TrainConfig
from ..parts import Algorithm, AlgorithmParts, DataSpec
from ..presets import preset_config, table_presets

__all__ = ["ALGORITHM", "BCConfig", "bc_loss_options", "build_bc"]


@dataclass
class BCConfig:
    """BC / BC-GMM (robomimic App. C.1, Tables 6-7).

    Attributes:
        lr: Adam learning rate.
        weight_decay: L2 regularisation of Adam.
        max_grad_norm: gradient-norm clipping (None: no clipping, robomimic's default).
        actor: the policy network.
        l1_weight / cos_weight: weights of the smooth-L1 and cosine terms added to the
            MSE of deterministic heads (robomimic `algo.loss`).
    """

    lr: float = 1e-4
    weight_decay: float = 0.0
    max_grad_norm: float | None = None
    actor: ActorConfig = field(default_factory=ActorConfig)
    l1_weight: float = 0.0
    cos_weight: float = 0.0


def bc_loss_options(algo: BCConfig) -> dict[str, Any]:
    """The BC loss arguments of `algo`: MSE plus the weighted terms for a deterministic head, NLL otherwise."""
    if algo.actor.head != "deterministic":
        if algo.l1_weight or algo.cos_weight:
            raise ConfigError("algo.l1_weight / algo.cos_weight apply to algo.actor.head=deterministic only")
        return {}
    return {"loss_function": "l2", "l1_weight": algo.l1_weight, "cos_weight": algo.cos_weight}


def build_bc(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """BC / BC-GMM: single steps, one Adam on the actor."""
    from manipagents.losses import BCLoss

    algo: BCConfig = config.algo
    actor = bc_actor(config, spec, algo.actor)
    return AlgorithmParts(
        loss=BCLoss(actor, **bc_loss_options(algo)),
        optimizers=[
            optimizer_group("policy", actor, algo.lr, ("loss_actor",), weight_decay=algo.weight_decay, max_grad_norm=algo.max_grad_norm)
        ],
        policy=actor,
        sample_kind="step",
    )


def bc_preset(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Tables 6 (low-dim) and 7 (image): MLP [1024, 1024], GMM with 5 modes, LR 1e-4;
    MG: no GMM, and LR 1e-3 for low-dim."""
    mg = dataset_type == "mg"
    algo = BCConfig(
        lr=1e-3 if mg and obs_mode == "low_dim" else 1e-4,
        actor=ActorConfig(head="deterministic" if mg else "gmm", mlp_dims=(1024, 1024), num_modes=5),
    )
    return preset_config("bc", obs_mode, dataset_type, algo)


ALGORITHM = Algorithm("bc", BCConfig, build_bc, table_presets("bc", bc_preset))
