"""CQL's actor: a tanh-squashed Gaussian policy, and the rollout policy that acts with its mean.

* `TanhGaussianHead` — `features → (loc, scale)` with robomimic's CQL settings;
* `make_tanh_gaussian_actor` — `ObservationEncoder` → `TanhGaussianHead` → `TanhNormal`
  (robomimic Tables 14, 15: MLP (300, 400));
* `CQLPolicy` — the actor's deterministic action (`tanh(loc)`), without gradients.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal

from manipagents.modules.encoders import ObservationEncoder
from manipagents.modules.heads import make_mlp

__all__ = ["CQLPolicy", "TanhGaussianHead", "make_tanh_gaussian_actor"]


class TanhGaussianHead(nn.Module):
    """`features → (loc, scale)` of a tanh-Gaussian (robomimic `GaussianActorNetwork`, CQL settings).

    `loc` is clamped to `mean_limits` (-9, 9); `scale = exp(raw).clamp(*std_limits)`
    with `std_limits` (0.007, 7.5); the output layer is initialised uniformly in
    `[-init_last_layer, init_last_layer]` (0.001).
    """

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        hidden_dims: Sequence[int] = (300, 400),
        *,
        mean_limits: tuple[float, float] = (-9.0, 9.0),
        std_limits: tuple[float, float] = (0.007, 7.5),
        init_last_layer: float = 1e-3,
    ) -> None:
        super().__init__()
        self.mlp = make_mlp(in_features, 2 * action_dim, hidden_dims)
        last = self.mlp[-1]
        nn.init.uniform_(last.weight, -init_last_layer, init_last_layer)
        nn.init.uniform_(last.bias, -init_last_layer, init_last_layer)
        self.action_dim = action_dim
        self.mean_limits = mean_limits
        self.std_limits = std_limits

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, log_scale = self.mlp(features).split(self.action_dim, dim=-1)
        return loc.clamp(*self.mean_limits), log_scale.exp().clamp(*self.std_limits)


def make_tanh_gaussian_actor(
    obs_shapes: Mapping[NestedKey, Sequence[int]],
    action_dim: int,
    hidden_dims: Sequence[int] = (300, 400),
    *,
    action_key: NestedKey = "action",
    **encoder_kwargs: Any,
) -> ProbabilisticActor:
    """CQL's actor (Tables 14, 15: MLP (300, 400)): ObservationEncoder → `TanhGaussianHead` → TanhNormal.

    Samples by default; `CQLPolicy(actor)` acts with `tanh(loc)`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_tanh_gaussian_actor({("observation", "state"): (3,)}, 2, hidden_dims=(16,))
        >>> td = TensorDict({("observation", "state"): torch.zeros(4, 3)}, [4])
        >>> actor(td)["action"].shape
        torch.Size([4, 2])
    """
    encoder = ObservationEncoder(obs_shapes, **encoder_kwargs)
    head = TanhGaussianHead(encoder.out_dim, action_dim, hidden_dims)
    module = TensorDictSequential(
        TensorDictModule(encoder, in_keys=list(encoder.in_keys), out_keys=["embedding"]),
        TensorDictModule(head, in_keys=["embedding"], out_keys=["loc", "scale"]),
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=Bounded(-1.0, 1.0, shape=(action_dim,)),
        distribution_class=TanhNormal,
        default_interaction_type=InteractionType.RANDOM,
    )


class CQLPolicy(TensorDictModuleBase):
    """CQL rollout policy: the actor's deterministic action (`tanh(loc)` for a tanh-Gaussian), no gradients."""

    def __init__(self, actor: TensorDictModuleBase) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(tensordict)
