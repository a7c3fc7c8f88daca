"""Behavioural cloning of a recurrent policy on `[B, T]` windows (BC-RNN, robomimic App. C.1).

The recurrent actor is unrolled over each window of `T` consecutive steps from a
zero state, `(pi_t, h_{t+1}) = pi_theta(s_t, h_t)`, and the per-step BC loss is
averaged over the valid steps:

`L = sum_{b,t} m_bt l(pi_theta(. | s_{b,<=t}), a_bt) / sum_{b,t} m_bt`,

with `m` the window's validity mask (False on the padded steps that repeat an
episode's edge frame). robomimic averages over all `B * T` steps, padding included
(`count_padding=True`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from manipagents.losses._utils import masked_mean
from manipagents.losses.bc import BCLoss

__all__ = ["BCRNNLoss"]


class BCRNNLoss(BCLoss):
    """[`BCLoss`][manipagents.losses.BCLoss] on `[B, T]` windows through a recurrent actor.

    The actor runs in TorchRL's recurrent mode (which `LossModule.forward` enters):
    each window starts from zero state and restarts wherever `"is_init"` is set;
    windows without an `"is_init"` entry are treated as one sequence each. Steps
    whose `mask` entry is False are left out of every average unless
    `count_padding=True` (robomimic's behaviour: every step counts). Low-noise
    evaluation is off while the loss runs, as for `BCLoss`.

    Args:
        actor_network: a recurrent (or feed-forward) actor, e.g.
            `make_actor(..., rnn={"hidden_size": 400})`.
        loss_function, l1_weight, cos_weight: as in `BCLoss`.
        count_padding: average over all `B * T` steps, padded ones included.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import make_actor
        >>> actor = make_actor({("observation", "robot0_eef_pos"): (3,)}, 7, mlp_dims=(),
        ...                    rnn={"hidden_size": 16})
        >>> loss = BCRNNLoss(actor)
        >>> mask = torch.ones(4, 10, dtype=torch.bool)
        >>> mask[:, 8:] = False  # the last two steps repeat the episode's final frame
        >>> data = TensorDict({("observation", "robot0_eef_pos"): torch.randn(4, 10, 3),
        ...                    "action": torch.rand(4, 10, 7) * 2 - 1, "mask": mask}, [4, 10])
        >>> loss(data)["loss_actor"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable entries.

        Attributes:
            action: the demonstrated action (and where a deterministic actor writes
                its prediction). Defaults to `"action"`.
            mask: boolean `[B, T]` (or `[B, T, 1]`) entry, True on valid steps.
                Defaults to `"mask"`.
        """

        action: NestedKey = "action"
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _accepts_recurrent = True

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        *,
        loss_function: Literal["nll", "l2", "l1", "smooth_l1"] | None = None,
        l1_weight: float = 0.0,
        cos_weight: float = 0.0,
        count_padding: bool = False,
    ) -> None:
        super().__init__(actor_network, loss_function=loss_function, l1_weight=l1_weight, cos_weight=cos_weight)
        self.count_padding = count_padding

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = super().in_keys
        return keys if self.count_padding else [*keys, self.tensor_keys.mask]

    def _prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims < 2:
            raise ValueError(
                f"{type(self).__name__} expects [B, T] windows, got a TensorDict of batch size "
                f"{tuple(tensordict.batch_size)}"
            )
        tensordict = tensordict.copy()
        if "is_init" not in tensordict.keys():
            device = tensordict.device or next(iter(tensordict.values(True, True))).device
            is_init = torch.zeros(*tensordict.shape, 1, dtype=torch.bool, device=device)
            is_init[..., 0, :] = True
            tensordict.set("is_init", is_init)
        return tensordict

    def _reduce(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        if self.count_padding:
            return value.mean()
        mask = tensordict.get(self.tensor_keys.mask, None)
        if mask is None:
            raise KeyError(
                f"{type(self).__name__}: no validity mask at {self.tensor_keys.mask!r} "
                "(set_keys(mask=...) to name it, or count_padding=True to average over every step)"
            )
        return masked_mean(value, mask)
