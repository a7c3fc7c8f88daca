"""Pieces the algorithm builders share: optimiser groups, encoder options, the BC actor, the bootstrap flag.

Each algorithm file under `manipagents/trainers/algorithms/` builds its parts from these,
so that every optimiser is the same Adam, every encoder reads the same
`observation` options and every BC-family actor (feed-forward, recurrent,
goal-conditioned) comes from one builder.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from .config import TrainConfig
from .parts import DataSpec, OptimizerGroup

__all__ = [
    "ActorConfig",
    "RNNConfig",
    "adam",
    "bc_actor",
    "bootstrap_flag",
    "encoder_kwargs",
    "optimizer_group",
    "trainable_parameters",
]


@dataclass
class ActorConfig:
    """The policy network after the observation encoder (robomimic App. D.1, J).

    Attributes:
        head: `"gmm"`, `"gaussian"` or `"deterministic"` (robomimic's "no-gmm").
        mlp_dims: hidden layers of the MLP (ReLU).
        num_modes: GMM modes K.
        min_std: floor added to the softplus scales.
        low_noise_eval: replace the GMM scales by 1e-4 at rollout time (App. J).
    """

    head: Literal["gmm", "gaussian", "deterministic"] = "gmm"
    mlp_dims: tuple[int, ...] = (1024, 1024)
    num_modes: int = 5
    min_std: float = 1e-4
    low_noise_eval: bool = True


@dataclass
class RNNConfig:
    """The recurrent core of BC-RNN-style policies (robomimic App. C.1, Tables 8-9).

    Attributes:
        kind: `"lstm"` or `"gru"`.
        hidden_size: hidden units per layer.
        num_layers: stacked layers.
        seq_len: training window length T.
        horizon: rollout steps between two hidden-state resets.
    """

    kind: Literal["lstm", "gru"] = "lstm"
    hidden_size: int = 400
    num_layers: int = 2
    seq_len: int = 10
    horizon: int = 10


def encoder_kwargs(config: TrainConfig) -> dict[str, Any]:
    """Observation-encoder options of `config.observation` (robomimic App. D.1)."""
    obs = config.observation
    return {
        "image_core": obs.image_core,
        "image_feature_dim": obs.image_feature_dim,
        "num_keypoints": obs.num_keypoints,
        "learnable_temperature": obs.learnable_temperature,
        "crop_size": obs.crop_size,
        "image_pool": obs.image_pool,
    }


def trainable_parameters(owner: nn.Module | TensorDictBase | Iterable[nn.Parameter]) -> list[nn.Parameter]:
    """The parameters of a module, of a loss's `TensorDictParams` (its buffers left out), or a list as is."""
    if isinstance(owner, TensorDictBase):
        return [p for p in owner.values(True, True) if isinstance(p, nn.Parameter)]
    if isinstance(owner, nn.Module):
        return list(owner.parameters())
    return list(owner)


def adam(params: Iterable[nn.Parameter], lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """Adam as robomimic uses it (L2 regularisation as `weight_decay`).

    The fused implementation updates each parameter in one pass over memory (the
    update is the same up to float rounding, ~1e-9); it is several times faster than
    the per-tensor loop on CPU, where Adam is memory-bound.
    """
    return torch.optim.Adam(list(params), lr=lr, weight_decay=weight_decay, fused=True)


def optimizer_group(
    name: str,
    owner: nn.Module | TensorDictBase | Iterable[nn.Parameter],
    lr: float,
    loss_keys: tuple[str, ...],
    *,
    weight_decay: float = 0.0,
    max_grad_norm: float | None = None,
) -> OptimizerGroup:
    """An `OptimizerGroup` named `name`: Adam over the parameters of `owner` (a module, a loss's
    parameters such as `loss.qvalue_network_params`, or a list) applying the terms `loss_keys`."""
    return OptimizerGroup(name, adam(trainable_parameters(owner), lr, weight_decay), loss_keys, max_grad_norm)


def bc_actor(
    config: TrainConfig,
    spec: DataSpec,
    actor: ActorConfig,
    *,
    rnn: RNNConfig | None = None,
    goal_shapes: Mapping[NestedKey, tuple[int, ...]] | None = None,
):
    """The BC-family actor of `actor` over `spec`'s observations: feed-forward, recurrent with
    `rnn`, and goal-conditioned on `goal_shapes` (read under `("goal", ...)`, HBC's low level)."""
    from manipagents.modules import make_actor

    return make_actor(
        dict(spec.obs_shapes),
        spec.action_dim,
        head=actor.head,
        mlp_dims=tuple(actor.mlp_dims),
        rnn=None if rnn is None else {"hidden_size": rnn.hidden_size, "num_layers": rnn.num_layers, "kind": rnn.kind},
        num_modes=actor.num_modes,
        min_std=actor.min_std,
        low_noise_eval=actor.low_noise_eval,
        goal_shapes=goal_shapes,
        encoder_kwargs=encoder_kwargs(config),
    )


def bootstrap_flag(source: Any) -> str:
    """The `"next"` entry that cuts a transition loss's bootstrap: `"terminated"` when the
    dataset stores it, else `"done"` (robomimic's `dones`); `"done"` without a dataset."""
    if source is not None and ("next", "terminated") in source.as_tensordict().keys(True, True):
        return "terminated"
    return "done"
