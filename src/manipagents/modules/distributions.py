"""Gaussian mixture action distribution (robomimic App. D.1 and J).

`p(a) = sum_k pi_k N(a; mu_k, diag(sigma_k^2))` with `pi = softmax(logits)`:
`MixtureSameFamily(Categorical(logits), Independent(Normal(mu, sigma), 1))`. Its
log-density is evaluated in closed form as one fused expression,

`log p(a) = logsumexp_k [ log pi_k - sum_d ( (a_d - mu_kd)^2 / (2 sigma_kd^2) + log sigma_kd ) ] - D/2 log(2 pi)`.

The unimodal Gaussian policy uses TorchRL's `IndependentNormal`
(`Independent(Normal(loc, scale), 1)` with `deterministic_sample = loc`).
"""

from __future__ import annotations

import math
from functools import cached_property

import torch
from torch import distributions as D

__all__ = ["GMM"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class GMM(D.MixtureSameFamily):
    """Mixture of `K` diagonal Gaussians over `D`-dim actions.

    Args:
        loc: mode means `[..., K, D]`.
        scale: mode standard deviations `[..., K, D]` (positive).
        logits: unnormalised mixture logits `[..., K]`.

    `deterministic_sample` is the mean of the most likely mode, which is what
    `ProbabilisticActor` returns under `InteractionType.DETERMINISTIC`;
    `sample()` draws a mode from the mixture, then an action from that mode.

    Examples:
        >>> import torch
        >>> dist = GMM(torch.tensor([[-0.5], [0.5]]), torch.full((2, 1), 0.1), torch.tensor([0.0, 1.0]))
        >>> dist.deterministic_sample
        tensor([0.5000])
        >>> dist.log_prob(torch.tensor([0.5])).shape
        torch.Size([])
    """

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, logits: torch.Tensor) -> None:
        if loc.shape != scale.shape or loc.shape[:-1] != logits.shape:
            raise ValueError(
                f"GMM expects loc and scale [..., K, D] and logits [..., K]; got loc {tuple(loc.shape)}, "
                f"scale {tuple(scale.shape)}, logits {tuple(logits.shape)}"
            )
        self.loc = loc
        self.scale = scale
        self.logits = logits
        # MixtureSameFamily's state; its two component distributions are built on first use
        # (a loss reads only `log_prob`, which needs neither)
        self._num_component = logits.shape[-1]
        self._event_ndims = 1
        D.Distribution.__init__(self, batch_shape=logits.shape[:-1], event_shape=loc.shape[-1:], validate_args=False)

    @cached_property
    def log_weights(self) -> torch.Tensor:
        """`log pi_k`: normalised mixture log-weights `[..., K]`."""
        return self.logits - self.logits.logsumexp(dim=-1, keepdim=True)

    @cached_property
    def _mixture_distribution(self) -> D.Categorical:
        return D.Categorical(logits=self.logits, validate_args=False)

    @cached_property
    def _component_distribution(self) -> D.Independent:
        return D.Independent(D.Normal(self.loc, self.scale, validate_args=False), 1, validate_args=False)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        z = (value.unsqueeze(-2) - self.loc) / self.scale
        component = -(0.5 * z.square() + self.scale.log()).sum(-1)
        return torch.logsumexp(component + self.log_weights, dim=-1) - self.loc.shape[-1] * _HALF_LOG_2PI

    @property
    def deterministic_sample(self) -> torch.Tensor:
        best = self.log_weights.argmax(-1)
        index = best[..., None, None].expand(*best.shape, 1, self.loc.shape[-1])
        return self.loc.gather(-2, index).squeeze(-2)
