"""Helpers shared by the losses: masked reductions and per-sample regression terms."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F

__all__ = ["TransitionKeys", "cosine_distance", "is_distributional", "masked_mean"]


def masked_mean(value: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``value`` over the entries where ``mask`` is True (all entries when ``mask`` is None).

    ``mask`` broadcasts against ``value`` after dropping trailing singleton dimensions
    (a ``[B, T, 1]`` mask applies to a ``[B, T]`` loss). Masked-out entries are
    selected away, not multiplied by zero, so non-finite values there do not leak into
    the result or its gradient. An all-False mask gives 0.
    """
    if mask is None:
        return value.mean()
    while mask.ndim > value.ndim and mask.shape[-1] == 1:
        mask = mask.squeeze(-1)
    mask = mask.reshape(mask.shape + (1,) * (value.ndim - mask.ndim)).expand_as(value)
    total = torch.where(mask, value, torch.zeros_like(value)).sum()
    return total / mask.sum().clamp_min(1)


def cosine_distance(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - cos(prediction, target)`` along the last dimension (robomimic's ``cosine_loss``, per sample)."""
    return 1.0 - F.cosine_similarity(prediction, target, dim=-1)


def is_distributional(actor: nn.Module) -> bool:
    """Whether ``actor`` outputs an action distribution (a ``ProbabilisticActor`` or similar)."""
    return isinstance(actor, ProbabilisticTensorDictSequential)


@dataclass
class TransitionKeys:
    """Batch entries read by the transition losses (BCQ, CQL); ``reward``, ``terminated``
    and ``discount`` live under ``"next"``.

    Attributes:
        action: the dataset action. Defaults to ``"action"``.
        reward: reward (n-step sum). Defaults to ``"reward"``.
        terminated: cuts the bootstrap. Defaults to ``"terminated"``.
        discount: per-sample discount (``gamma ** n``), optional. Defaults to ``"discount"``.
    """

    action: NestedKey = "action"
    reward: NestedKey = "reward"
    terminated: NestedKey = "terminated"
    discount: NestedKey = "discount"
