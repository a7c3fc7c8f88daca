"""Loss maths shared by the losses: masked reductions, regression terms, Bellman targets, transition keys."""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torch.nn import functional as F

__all__ = [
    "TransitionKeys",
    "bellman_target",
    "cosine_distance",
    "actor_distribution",
    "direct_distribution",
    "is_distributional",
    "masked_mean",
    "transition_in_keys",
]


def masked_mean(value: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of `value` over the entries where `mask` is True (all entries when `mask` is None).

    `mask` broadcasts against `value` after dropping trailing singleton dimensions
    (a `[B, T, 1]` mask applies to a `[B, T]` loss). Masked-out entries are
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
    """`1 - cos(prediction, target)` along the last dimension (robomimic's `cosine_loss`, per sample)."""
    return 1.0 - F.cosine_similarity(prediction, target, dim=-1)


def is_distributional(actor: nn.Module) -> bool:
    """Whether `actor` outputs an action distribution (a `ProbabilisticActor` or similar)."""
    return isinstance(actor, ProbabilisticTensorDictSequential)


def direct_distribution(actor: nn.Module) -> Callable[[TensorDictBase], torch.distributions.Distribution] | None:
    """`actor.get_dist` as direct calls of its networks, or None where the actor is not a plain chain.

    A feed-forward actor (a `ProbabilisticTensorDictSequential` of plain `TensorDictModule` s
    ending in its distribution module) gives the same distribution when its networks are
    called on the entries they read and the distribution is built from their outputs,
    without the TensorDict writes and context switches of `get_dist` (about 0.17 ms a
    call on CPU, measured on a tiny actor). Other actors (recurrent cores, other module
    types) return None: use `get_dist`.
    """
    if not isinstance(actor, ProbabilisticTensorDictSequential) or getattr(actor, "return_composite", False):
        return None
    *networks, head = actor.module
    if not isinstance(head, ProbabilisticTensorDictModule):
        return None
    steps: list[TensorDictModule] = []
    pending = list(networks)
    while pending:
        module = pending.pop(0)
        if type(module) is TensorDictSequential:
            pending[:0] = list(module.module)
        elif type(module) is TensorDictModule and getattr(module, "out_to_in_map", None) is None:
            steps.append(module)
        else:
            return None
    calls = [(step.module, list(step.in_keys), list(step.out_keys)) for step in steps]
    dist_keys = [key[-1] if isinstance(key, tuple) else key for key in head.dist_keys]
    dist_inputs = list(zip(dist_keys, head.in_keys))
    distribution_class, distribution_kwargs = head.distribution_class, dict(head.distribution_kwargs)

    def read(tensordict: TensorDictBase, written: dict, key) -> torch.Tensor:
        value = written[key] if key in written else tensordict.get(key, None)
        if value is None:
            raise KeyError(f"the actor reads {key!r}, which the batch does not hold")
        return value

    def get_dist(tensordict: TensorDictBase) -> torch.distributions.Distribution:
        written: dict = {}
        for module, in_keys, out_keys in calls:
            out = module(*(read(tensordict, written, key) for key in in_keys))
            written.update(zip(out_keys, out if isinstance(out, tuple) else (out,)))
        kwargs = {dist_key: written[key] if key in written else tensordict.get(key, None) for dist_key, key in dist_inputs}
        return distribution_class(**kwargs, **distribution_kwargs)

    return get_dist


_DIRECT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def actor_distribution(actor: nn.Module, tensordict: TensorDictBase, *, select: bool = False) -> torch.distributions.Distribution:
    """`actor.get_dist(tensordict)`, through `direct_distribution` where the actor allows it
    (worked out once per actor; a copy of the actor gets its own). `select=True` runs
    `get_dist` on `tensordict.select(*actor.in_keys)`, so that it writes nothing into
    `tensordict` (the direct path never writes)."""
    if actor not in _DIRECT:
        _DIRECT[actor] = direct_distribution(actor)
    get_dist = _DIRECT[actor]
    if get_dist is not None:
        return get_dist(tensordict)
    return actor.get_dist(tensordict.select(*actor.in_keys) if select else tensordict)


@dataclass
class TransitionKeys:
    """Batch entries read by the transition losses (BCQ, CQL); `reward`, `terminated`
    and `discount` live under `"next"`.

    Attributes:
        action: the dataset action. Defaults to `"action"`.
        reward: reward (n-step sum). Defaults to `"reward"`.
        terminated: cuts the bootstrap. Defaults to `"terminated"`.
        discount: per-sample discount (`gamma ** n`), optional. Defaults to `"discount"`.
    """

    action: NestedKey = "action"
    reward: NestedKey = "reward"
    terminated: NestedKey = "terminated"
    discount: NestedKey = "discount"


def transition_in_keys(keys: TransitionKeys, observation_keys: Sequence[NestedKey]) -> list[NestedKey]:
    """What a transition loss reads: the observations at `s` and under `"next"` at `s'`, the
    action, and the next reward and termination flag (the optional discount is left out)."""
    observations = list(dict.fromkeys(unravel_key(key) for key in observation_keys))
    nested = [("next", *((key,) if isinstance(key, str) else key)) for key in observations]
    return [*observations, unravel_key(keys.action), *nested, unravel_key(("next", keys.reward)), unravel_key(("next", keys.terminated))]


def bellman_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_value: torch.Tensor,
    discount: torch.Tensor | float,
    *,
    infinite_horizon: bool = False,
) -> torch.Tensor:
    """`y = r + (1 - terminated) * discount * V(s')` (all `[..., 1]`).

    `discount` is `gamma` or, for n-step returns, the per-sample `gamma ** n` (with `r`
    the discounted n-step reward sum). `infinite_horizon=True` treats a terminal state as
    absorbing with its reward repeated forever: the terminal reward becomes
    `r / (1 - discount)` (robomimic `BCQ.process_batch_for_training`).

    Examples:
        >>> import torch
        >>> bellman_target(torch.tensor([[1.0]]), torch.tensor([[False]]), torch.tensor([[2.0]]), 0.5)
        tensor([[2.]])
    """
    if not (reward.shape == terminated.shape == next_value.shape):
        raise ValueError(
            f"reward {tuple(reward.shape)}, terminated {tuple(terminated.shape)} and next value "
            f"{tuple(next_value.shape)} must have the same shape [..., 1]"
        )
    if isinstance(discount, torch.Tensor) and discount.shape != reward.shape:
        raise ValueError(f"discount {tuple(discount.shape)} must have the reward's shape {tuple(reward.shape)}")
    terminated = terminated.bool()
    if infinite_horizon:
        reward = torch.where(terminated, reward / (1.0 - discount), reward)
    return reward + (~terminated).to(reward.dtype) * discount * next_value
