"""Implicit Reinforcement without Interaction at Scale (robomimic App. C.4, Table 13; Mandlekar et al. 2020).

IRIS is HBC ([`HBCLoss`][manipagents.losses.HBCLoss]) whose high level also learns a BCQ
value ([`BCQLoss`][manipagents.losses.BCQLoss]) from the dataset's transitions; at rollout
time the planner proposes `N` subgoals and the one of highest value
`V(sg) = max_a Q_1(sg, a)` is followed
([`ValueGuidedPlanner`][manipagents.modules.hierarchical.ValueGuidedPlanner]).
"""

from __future__ import annotations

from typing import Literal

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key

from manipagents.data.keys import key_tuple
from manipagents.losses.bc_rnn import BCRNNLoss

from manipagents.losses.bcq import BCQLoss
from manipagents.losses.hbc import HBCLoss
from manipagents.modules.hierarchical import BCQStateValue, SubgoalPlanner

__all__ = ["IRISLoss"]


class IRISLoss(HBCLoss):
    """HBC's planner and actor terms plus a BCQ value trained on the windows' first transitions.

    One batch serves all three networks: `[B, T]` subgoal windows (`T >= 2`, sample
    kind `"subgoal"`). The planner and actor terms are `HBCLoss`'s. The value
    is trained on the transition each window starts with,

    `(s_t, a_t, r_t, d_t, s_{t+1}) = (obs[:, 0], action[:, 0], reward[:, 0], terminated[:, 0], obs[:, 1])`,

    which is the dataset's own transition: the second window step is the next frame,
    and at an episode's last frame the window repeats that frame, which is also what the
    dataset stores as its next observation there (the bootstrap is cut by
    `terminated` when the episode ended in the task's terminal state). The transitions
    are thus drawn uniformly over the frames, as a `"transition"` sampler would; the
    value uses 1-step returns (robomimic IRIS: `n_step = 1`).

    Terms, each owned by its own optimiser:

    * `loss_planner` (planner, lr 1e-3) and `loss_actor` (actor, lr 1e-3), as in HBC;
    * `loss_value_action_sampler` — the BCQ action-sampler VAE (lr 1e-4, KL weight 0.5;
      0.05 for MH), over `loss.value_loss.action_sampler_params`;
    * `loss_value_qvalue` — the 2 critics (lr 1e-3; 1e-4 for MH), over
      `loss.value_loss.qvalue_network_params`;
    * `loss_value_actor` — only with a perturbation actor (MG), over
      `loss.value_loss.actor_network_params` (lr 1e-3).

    The value's targets follow `SoftUpdate(loss.value_loss, tau)` (5e-4; 5e-3 for MG).
    The value's diagnostics are prefixed with `value_` (`value_q_target`, ...).
    `state_value` builds the subgoal scorer of the rollout policy.

    Args:
        planner, actor_loss, kl_weight, mode: as in [`HBCLoss`][manipagents.losses.HBCLoss].
        value_loss: the BCQ loss of the value (VAE action sampler, 2 critics, optional
            perturbation actor) over the same observation entries as the subgoals.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from manipagents.modules import VAE, make_actor, make_qvalue_ensemble
        >>> from manipagents.losses import BCQLoss, BCRNNLoss
        >>> from manipagents.modules.hierarchical import SubgoalPlanner
        >>> shapes = {("observation", "pos"): (3,)}
        >>> planner = SubgoalPlanner(shapes, shapes, latent_dim=4, hidden_dims=(32,), num_modes=3)
        >>> actor = make_actor(shapes, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": 16},
        ...                    goal_shapes=shapes)
        >>> value = BCQLoss(VAE(2, shapes, latent_dim=4, encoder_dims=(16,), decoder_dims=(16,), output_squash="tanh"),
        ...                 make_qvalue_ensemble(shapes, 2, hidden_dims=(16,)), kl_weight=0.5)
        >>> loss = IRISLoss(planner, BCRNNLoss(actor), value)
        >>> updater = SoftUpdate(loss.value_loss, tau=5e-4)
        >>> batch = TensorDict({("observation", "pos"): torch.randn(4, 10, 3),
        ...                     ("goal", "observation", "pos"): torch.randn(4, 1, 3).expand(4, 10, 3),
        ...                     "action": torch.rand(4, 10, 2) * 2 - 1, "mask": torch.ones(4, 10, dtype=torch.bool),
        ...                     ("next", "reward"): torch.zeros(4, 10, 1),
        ...                     ("next", "terminated"): torch.zeros(4, 10, 1, dtype=torch.bool)}, [4, 10])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_planner', 'loss_value_action_sampler', 'loss_value_qvalue']
        >>> sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
        >>> loss.state_value(num_action_samples=10)(TensorDict({("observation", "pos"): torch.zeros(4, 3)}, [4])).shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        planner: SubgoalPlanner,
        actor_loss: BCRNNLoss,
        value_loss: BCQLoss,
        *,
        kl_weight: float = 5e-4,
        mode: Literal["separate", "cascade"] = "separate",
    ) -> None:
        super().__init__(planner, actor_loss, kl_weight=kl_weight, mode=mode)
        if not isinstance(value_loss, BCQLoss):
            raise TypeError(f"value_loss must be a BCQLoss, got {type(value_loss).__name__}")
        subgoal_keys = set(planner.subgoal_keys)
        unread = [key for key in value_loss.qvalue_network.in_keys if key_tuple(key) not in subgoal_keys]
        if unread:
            raise ValueError(
                f"the value reads {unread}, which subgoals do not hold ({planner.subgoal_keys}): "
                "IRIS scores subgoals with it"
            )
        self.value_loss = value_loss

    def _value_entries(self) -> list[NestedKey]:
        keys = self.value_loss.tensor_keys
        return [keys.action, unravel_key(("next", keys.reward)), unravel_key(("next", keys.terminated))]

    @property
    def in_keys(self) -> list[NestedKey]:
        """HBC's entries plus the action, reward and terminated flag of the value's transitions."""
        return list(dict.fromkeys([*super().in_keys, *self._value_entries()]))

    @property
    def out_keys(self) -> list[str]:
        """HBC's terms and diagnostics plus the value's, renamed by `value_term`."""
        return [*super().out_keys, *map(self.value_term, self.value_loss.out_keys)]

    def value_transitions(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The `[B]` transitions the windows start with (see the class docstring)."""
        if tensordict.shape[-1] < 2:
            raise ValueError(
                f"IRISLoss derives the value's transitions from windows of at least 2 steps, got {tensordict.shape[-1]}"
            )
        keys = self.value_loss.tensor_keys
        first = tensordict[..., 0]
        entries = ["observation", keys.action, ("next", keys.reward), ("next", keys.terminated)]
        missing = [key for key in entries if first.get(key, None) is None]
        if missing:
            raise KeyError(
                f"IRISLoss needs the window entries {missing} for the value's transitions; found "
                f"{sorted(map(str, tensordict.keys(True, True)))}"
            )
        transitions = first.select(*entries)
        transitions.set(("next", "observation"), tensordict[..., 1].get("observation"))
        return transitions

    def state_value(self, num_action_samples: int = 100) -> BCQStateValue:
        """`V(s) = max_a Q_1(s, a)` over `num_action_samples` sampled (and perturbed) actions, sharing this loss's networks."""
        value = self.value_loss
        return BCQStateValue(
            value.action_sampler,
            value.qvalue_network,
            value.actor_network if value.has_actor else None,
            num_action_samples=num_action_samples,
        )

    @staticmethod
    def value_term(name: str) -> str:
        """Where a `BCQLoss` entry appears in this loss's output: `loss_qvalue` → `loss_value_qvalue`,
        `q_target` → `value_q_target`."""
        return f"loss_value_{name.removeprefix('loss_')}" if name.startswith("loss_") else f"value_{name}"

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = super().forward(tensordict)
        for key, term in self.value_loss(self.value_transitions(tensordict)).items():
            out.set(self.value_term(key), term)
        return out
