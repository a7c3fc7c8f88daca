"""Behavioural cloning: regression for deterministic actors, NLL for distributional ones.

robomimic App. C.1: `min_theta E_{(s, a) ~ D} ||pi_theta(s) - a||^2` for BC, and
`min_theta E_{(s, a) ~ D} [-log pi_theta(a | s)]` for BC with a Gaussian or GMM
policy (App. D.1, J).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives import LossModule

from manipagents.losses._utils import actor_distribution, cosine_distance, is_distributional
from manipagents.modules.heads import set_low_noise_eval
from manipagents.modules.policies import is_recurrent

__all__ = ["BCLoss", "LOSS_FUNCTIONS"]

LOSS_FUNCTIONS = ("nll", "l2", "l1", "smooth_l1")

_REGRESSION = {
    "l2": lambda prediction, target: F.mse_loss(prediction, target, reduction="none").mean(-1),
    "l1": lambda prediction, target: F.l1_loss(prediction, target, reduction="none").mean(-1),
    "smooth_l1": lambda prediction, target: F.smooth_l1_loss(prediction, target, reduction="none").mean(-1),
}


class BCLoss(LossModule):
    """Behavioural cloning loss for a feed-forward actor (robomimic App. C.1).

    * distributional actors (`loss_function="nll"`, the default for them):
      `loss_actor = -mean_i log pi(a_i | s_i)`, with the *trained* distribution even
      in `eval()` mode — low-noise evaluation (App. J) is switched off while the loss
      runs, so a validation NLL scores the learned standard deviations, not 1e-4;
    * deterministic actors (`"l2"` by default, or `"l1"` / `"smooth_l1"`):
      `loss_actor = mean_i main(pi(s_i), a_i) + l1_weight * mean_i smoothL1(pi(s_i), a_i)
      + cos_weight * mean_i (1 - cos(pi(s_i)[:3], a_i[:3]))`, robomimic's
      `loss.l2_weight` / `loss.l1_weight` (a smooth-L1 term, as in robomimic) /
      `loss.cos_weight` (on the end-effector translation, the first 3 action
      dimensions). `main` and the smooth-L1 term average over action dimensions.

    TorchRL's `BCLoss` is not reused: it runs a distributional actor twice per
    call (a forward pass and then `get_dist`), has no weighted L1 / cosine terms and
    no way to bypass low-noise evaluation. The actor is a regular submodule: the loss's
    parameters are the actor's. Recurrent actors go through
    [`BCRNNLoss`][manipagents.losses.BCRNNLoss].

    Returns a TensorDict with `loss_actor` and detached diagnostics:
    `log_likelihood` (NLL) or the unweighted regression terms (`l2`, `l1`,
    `smooth_l1`, `cosine`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import make_actor
        >>> actor = make_actor({("observation", "robot0_eef_pos"): (3,)}, 7, mlp_dims=(32,))
        >>> loss = BCLoss(actor)
        >>> data = TensorDict({("observation", "robot0_eef_pos"): torch.randn(16, 3),
        ...                    "action": torch.rand(16, 7) * 2 - 1}, [16])
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['log_likelihood', 'loss_actor']
        >>> out["loss_actor"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable entries.

        Attributes:
            action: the demonstrated action (and where a deterministic actor writes
                its prediction). Defaults to `"action"`.
        """

        action: NestedKey = "action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _accepts_recurrent = False

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        *,
        loss_function: Literal["nll", "l2", "l1", "smooth_l1"] | None = None,
        l1_weight: float = 0.0,
        cos_weight: float = 0.0,
    ) -> None:
        super().__init__()
        if is_recurrent(actor_network) and not self._accepts_recurrent:
            raise ValueError(f"{type(self).__name__} got a recurrent actor: use BCRNNLoss for [B, T] windows")
        distributional = is_distributional(actor_network)
        if loss_function is None:
            loss_function = "nll" if distributional else "l2"
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"unknown loss_function {loss_function!r}: expected one of {LOSS_FUNCTIONS}")
        if (loss_function == "nll") != distributional:
            kind = "a distributional" if distributional else "a deterministic"
            raise ValueError(
                f"loss_function={loss_function!r} does not fit {kind} actor: "
                "use 'nll' with Gaussian/GMM actors and 'l2', 'l1' or 'smooth_l1' with deterministic ones"
            )
        if loss_function == "nll" and (l1_weight or cos_weight):
            raise ValueError("l1_weight and cos_weight apply to deterministic actors only")
        self.actor_network = actor_network
        self.loss_function = loss_function
        self.l1_weight = float(l1_weight)
        self.cos_weight = float(cos_weight)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [self.tensor_keys.action, *self.actor_network.in_keys]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self) -> list[str]:
        if self.loss_function == "nll":
            return ["loss_actor", "log_likelihood"]
        extra = [name for name, weight in (("smooth_l1", self.l1_weight), ("cosine", self.cos_weight)) if weight]
        return list(dict.fromkeys(["loss_actor", self.loss_function, *extra]))

    def _prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The actor's input: a shallow copy, so the caller's data is not written to."""
        return tensordict.copy()

    def _reduce(self, value: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """Average a per-sample loss over the batch."""
        return value.mean()

    def _per_sample_terms(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The per-sample loss (batch shape) and the per-sample diagnostics."""
        key = self.tensor_keys.action
        target = tensordict.get(key, None)
        if target is None:
            raise KeyError(f"{type(self).__name__} needs the demonstrated action at {key!r}; found {sorted(map(str, tensordict.keys()))}")
        if self.loss_function == "nll":
            log_prob = actor_distribution(self.actor_network, tensordict).log_prob(target)
            return -log_prob, {"log_likelihood": log_prob}
        prediction = self.actor_network(tensordict.exclude(key)).get(key, None)
        if prediction is None:
            raise KeyError(f"the actor wrote no prediction at {key!r}: its out_keys must include the action key")
        terms = {self.loss_function: _REGRESSION[self.loss_function](prediction, target)}
        loss = terms[self.loss_function]
        if self.l1_weight:
            terms["smooth_l1"] = _REGRESSION["smooth_l1"](prediction, target)
            loss = loss + self.l1_weight * terms["smooth_l1"]
        if self.cos_weight:
            terms["cosine"] = cosine_distance(prediction[..., :3], target[..., :3])
            loss = loss + self.cos_weight * terms["cosine"]
        return loss, terms

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self._prepare(tensordict)
        with set_low_noise_eval(self.actor_network, False):
            loss, terms = self._per_sample_terms(tensordict)
        out = {"loss_actor": self._reduce(loss, tensordict)}
        out.update({name: self._reduce(value, tensordict).detach() for name, value in terms.items()})
        return TensorDict(out, batch_size=[])
