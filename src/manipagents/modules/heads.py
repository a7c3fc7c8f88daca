"""Action heads: features → actions or action-distribution parameters (robomimic App. D.1, J).

Each head is an MLP (ReLU hidden layers, robomimic App. D.1) whose last linear layer
produces raw outputs, followed by the head's parametrisation:

* :class:`DeterministicHead` — ``a = tanh(raw)``;
* :class:`GaussianHead` — ``mu = tanh(raw_mu)``, ``sigma = softplus(raw_sigma) + min_std``;
* :class:`GMMHead` — ``K`` modes with ``mu_k = tanh(raw_mu_k)``,
  ``sigma_k = softplus(raw_sigma_k) + min_std`` and mixture logits.

Low-noise evaluation (robomimic App. J): in ``eval()`` mode a stochastic head with
``low_noise_eval=True`` replaces every standard deviation by ``1e-4``, so that
sampling picks a mode and returns (almost exactly) its mean. Losses must score data
under the *trained* distribution, so they run the actor inside
:func:`set_low_noise_eval` ``(actor, False)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.modules import MLP

__all__ = ["DeterministicHead", "GaussianHead", "GMMHead", "LOW_NOISE_STD", "set_low_noise_eval"]

LOW_NOISE_STD = 1e-4


class ReLU(nn.ReLU):
    """``max(x, 0)``, overwriting ``x`` (its linear layer's fresh output) where that is free.

    In place, the ReLU saves an allocation per layer: on CPU about 0.3 ms per 1000x400
    activation, a quarter of a critic's forward on BCQ's 10-sample target. It runs in
    place when no gradient flows through ``x`` (targets, rollouts) or when ``x`` is a
    graph tensor of its own; on a view (what a linear layer returns for ``[B, K, D]``
    inputs) autograd would re-base the view and copy through ``as_strided`` in the
    backward (CQL's critics on 1024 x 31 actions took 1.25x as long), so there it
    allocates.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not x.requires_grad or (x.grad_fn is not None and not x._is_view()):
            return torch.relu_(x)
        return torch.relu(x)


def _mlp(in_features: int, out_features: int, hidden_dims: Sequence[int]) -> MLP:
    """ReLU MLP with a linear output (robomimic App. D.1)."""
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden_dims),
        activation_class=ReLU,
    )


class DeterministicHead(nn.Module):
    """``features → tanh(MLP(features))``, an action in ``[-1, 1]^action_dim``."""

    out_keys = ("action",)

    def __init__(self, in_features: int, action_dim: int, hidden_dims: Sequence[int] = ()) -> None:
        super().__init__()
        self.mlp = _mlp(in_features, action_dim, hidden_dims)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(features))


class _StochasticHead(nn.Module):
    """Shared parametrisation of the Gaussian and GMM heads."""

    def __init__(self, min_std: float, low_noise_eval: bool) -> None:
        super().__init__()
        if min_std < 0:
            raise ValueError(f"min_std must be non-negative, got {min_std}")
        self.min_std = min_std
        self.low_noise_eval = low_noise_eval

    def _scale(self, raw: torch.Tensor) -> torch.Tensor:
        if self.low_noise_eval and not self.training:
            return torch.full_like(raw, LOW_NOISE_STD)
        return F.softplus(raw) + self.min_std


class GaussianHead(_StochasticHead):
    """``features → (loc, scale)`` of a diagonal Gaussian with tanh-squashed mean."""

    out_keys = ("loc", "scale")

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        hidden_dims: Sequence[int] = (),
        *,
        min_std: float = 1e-4,
        low_noise_eval: bool = True,
    ) -> None:
        super().__init__(min_std, low_noise_eval)
        self.action_dim = action_dim
        self.mlp = _mlp(in_features, 2 * action_dim, hidden_dims)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw_loc, raw_scale = self.mlp(features).split(self.action_dim, dim=-1)
        return torch.tanh(raw_loc), self._scale(raw_scale)


class GMMHead(_StochasticHead):
    """``features → (loc [..., K, D], scale [..., K, D], logits [..., K])`` of a Gaussian mixture."""

    out_keys = ("loc", "scale", "logits")

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        hidden_dims: Sequence[int] = (),
        *,
        num_modes: int = 5,
        min_std: float = 1e-4,
        low_noise_eval: bool = True,
    ) -> None:
        super().__init__(min_std, low_noise_eval)
        if num_modes < 1:
            raise ValueError(f"num_modes must be at least 1, got {num_modes}")
        self.action_dim = action_dim
        self.num_modes = num_modes
        self.mlp = _mlp(in_features, num_modes * (2 * action_dim + 1), hidden_dims)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        k, d = self.num_modes, self.action_dim
        raw_loc, raw_scale, logits = self.mlp(features).split((k * d, k * d, k), dim=-1)
        lead = features.shape[:-1]
        loc = torch.tanh(raw_loc).reshape(*lead, k, d)
        return loc, self._scale(raw_scale).reshape(*lead, k, d), logits


@contextmanager
def set_low_noise_eval(module: nn.Module, enabled: bool) -> Iterator[None]:
    """Temporarily switch low-noise evaluation on or off for every stochastic head in ``module``."""
    heads = [m for m in module.modules() if isinstance(m, _StochasticHead)]
    previous = [head.low_noise_eval for head in heads]
    for head in heads:
        head.low_noise_eval = enabled
    try:
        yield
    finally:
        for head, value in zip(heads, previous):
            head.low_noise_eval = value
