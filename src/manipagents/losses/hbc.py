"""Hierarchical Behavioural Cloning (robomimic App. C.1, Table 12; Mandlekar et al. 2020).

HBC learns a high-level subgoal planner and a low-level goal-conditioned policy from
`[B, T]` windows whose `("goal", ...)` entry holds the observation `H` steps
after the window's first step (clamped at the episode's last frame): the
`"subgoal"` samples of [`make_replay_buffer`][manipagents.data.make_replay_buffer].

* planner (a [`SubgoalPlanner`][manipagents.modules.hierarchical.SubgoalPlanner], a cVAE with a
  learned GMM prior) on the window's first step:
  `L_planner = mean_b [rec(s_{t+H}, s_t) + beta * KL(q(z | s_{t+H}, s_t) || p(z | s_t))]`;
* actor (a goal-conditioned BC-RNN) on the whole window:
  `L_actor = sum_{b,t} m_bt ||pi^L(s_{b,<=t}, sg_b) - a_bt||^2 / sum_{b,t} m_bt`
  ([`BCRNNLoss`][manipagents.losses.BCRNNLoss] with the goal among its inputs).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from manipagents.losses.bc_rnn import BCRNNLoss
from manipagents.modules.critics import evaluation_mode
from manipagents.modules.hierarchical import SubgoalPlanner

__all__ = ["HBC_MODES", "HBCLoss"]

HBC_MODES = ("separate", "cascade")


class HBCLoss(LossModule):
    """HBC: subgoal-planner cVAE and goal-conditioned recurrent actor, trained side by side.

    With `s_t` the first step of each `[B, T]` window and `sg = s_{t+H}` its
    `("goal", ...)` entry:

    $$
    L_{planner} = \\mathrm{mean}_b \\big[\\mathrm{rec}(\\hat{sg}, sg) + \\beta\\,
        \\mathrm{KL}(q(z \\mid sg, s_t) \\,\\|\\, p(z \\mid s_t))\\big], \\qquad
    L_{actor} = \\frac{\\sum_{b,t} m_{bt}\\, \\ell(\\pi^L(s_{b,\\le t}, g_b), a_{bt})}{\\sum_{b,t} m_{bt}}
    $$

    where `rec` is the planner's per-entry mean squared error (robomimic's
    reconstruction loss), `beta = kl_weight` (5e-4), `m` the window's validity
    mask and `l` the actor's BC loss (MSE for the deterministic head of Table 12).
    The planner reconstructs the low-dimensional observation entries of the subgoal
    (`SubgoalPlanner.subgoal_keys`), which are also the actor's goal.

    The actor's goal `g` is, with `mode="separate"` (the paper's, default), the
    dataset subgoal `sg`; with `mode="cascade"`, one subgoal sampled from the
    planner's prior at `s_t` (no gradient into the planner, planner in `eval()`), so
    the actor learns to follow the planner's own proposals (robomimic `algo.mode`).

    The terms, each owned by its own optimiser (the terms reach disjoint parameters):

    * `loss_planner` — optimiser over `loss.planner.parameters()` (lr 1e-3);
    * `loss_actor` — optimiser over `loss.actor_network.parameters()` (lr 1e-3).

    Detached diagnostics: `planner_reconstruction_loss`, `planner_kl_loss`,
    `planner_encoder_variance` and the actor's BC diagnostics (e.g. `l2`). The
    rollout policy is [`HierarchicalPolicy`][manipagents.modules.hierarchical.HierarchicalPolicy]
    with the planner itself as proposer.

    Args:
        planner: the subgoal cVAE.
        actor_loss: the actor's [`BCRNNLoss`][manipagents.losses.BCRNNLoss] over a
            goal-conditioned recurrent actor reading `("goal", *key)` for every subgoal
            entry, e.g. `BCRNNLoss(make_actor(obs_shapes, 7, head="deterministic",
            mlp_dims=(), rnn={"hidden_size": 400}, goal_shapes=subgoal_shapes))` (its loss
            function, weights and padding rule are the actor term's).
        kl_weight: `beta` (5e-4).
        mode: `"separate"` or `"cascade"` (see above).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.losses import BCRNNLoss
        >>> from manipagents.modules import make_actor
        >>> from manipagents.modules.hierarchical import SubgoalPlanner
        >>> shapes = {("observation", "pos"): (3,)}
        >>> planner = SubgoalPlanner(shapes, shapes, latent_dim=4, hidden_dims=(32,), num_modes=3)
        >>> actor = make_actor(shapes, 7, head="deterministic", mlp_dims=(), rnn={"hidden_size": 16},
        ...                    goal_shapes=shapes)
        >>> loss = HBCLoss(planner, BCRNNLoss(actor))
        >>> batch = TensorDict({("observation", "pos"): torch.randn(4, 10, 3),
        ...                     ("goal", "observation", "pos"): torch.randn(4, 1, 3).expand(4, 10, 3),
        ...                     "action": torch.rand(4, 10, 7) * 2 - 1,
        ...                     "mask": torch.ones(4, 10, dtype=torch.bool)}, [4, 10])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_planner']
        >>> (out["loss_planner"] + out["loss_actor"]).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Batch entries read by the loss.

        Attributes:
            action: the demonstrated action. Defaults to `"action"`.
            mask: True on the valid window steps. Defaults to `"mask"`.
            goal: the subgoal observation entries (`goal / "observation" / ...`).
                Defaults to `"goal"`.
        """

        action: NestedKey = "action"
        mask: NestedKey = "mask"
        goal: NestedKey = "goal"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        planner: SubgoalPlanner,
        actor_loss: BCRNNLoss,
        *,
        kl_weight: float = 5e-4,
        mode: Literal["separate", "cascade"] = "separate",
    ) -> None:
        super().__init__()
        if mode not in HBC_MODES:
            raise ValueError(f"unknown mode {mode!r}: expected one of {HBC_MODES}")
        if not isinstance(actor_loss, BCRNNLoss):
            raise TypeError(f"actor_loss must be a BCRNNLoss over the goal-conditioned actor, got {type(actor_loss).__name__}")
        self.planner = planner
        self.actor_loss = actor_loss
        self.kl_weight = kl_weight
        self.mode = mode

    @property
    def actor_network(self) -> TensorDictModuleBase:
        return self.actor_loss.actor_network

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """`set_keys` forwards `action` and `mask` to the actor's BC-RNN loss."""
        self.actor_loss.set_keys(**{k: v for k, v in kwargs.items() if k in ("action", "mask")})

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [*self.actor_loss.in_keys, *self.planner.in_keys]
        keys += [(self.tensor_keys.goal, *key) for key in self.planner.subgoal_keys]
        return list(dict.fromkeys(keys))

    @property
    def out_keys(self) -> list[str]:
        """The loss terms and diagnostics returned."""
        planner = [f"planner_{name}" for name in ("reconstruction_loss", "kl_loss", "encoder_variance")]
        return ["loss_planner", *planner, *self.actor_loss.out_keys]

    def _check_window(self, tensordict: TensorDictBase) -> None:
        if tensordict.batch_dims < 2:
            raise ValueError(
                f"{type(self).__name__} expects [B, T] subgoal windows (make_replay_buffer(..., 'subgoal')), "
                f"got a TensorDict of batch size {tuple(tensordict.batch_size)}"
            )
        if tensordict.get(self.tensor_keys.goal, None) is None:
            raise KeyError(
                f"{type(self).__name__} needs the subgoal entry {self.tensor_keys.goal!r} "
                "(sample kind 'subgoal' writes it); found keys "
                f"{sorted(map(str, tensordict.keys()))}"
            )

    def planner_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """`loss_planner` on the windows' first steps, and its diagnostics."""
        first = tensordict[..., 0]
        terms = self.planner.loss_terms(first.get(self.tensor_keys.goal), first).apply(torch.mean, batch_size=[])
        loss = terms["reconstruction_loss"] + self.kl_weight * terms["kl_loss"]
        return loss, {f"planner_{key}": value.detach() for key, value in terms.items()}

    def actor_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The actor's windows: the dataset subgoal (`"separate"`) or a planner sample (`"cascade"`) as goal."""
        if self.mode == "separate":
            return tensordict
        first = tensordict[..., 0]
        with torch.no_grad(), evaluation_mode(self.planner):
            proposal = self.planner.unflatten(self.planner.propose(first))
        batch = tensordict.copy()
        window = tensordict.shape[-1]
        for key, value in proposal.items(True, True):
            batch.set((self.tensor_keys.goal, *key), value.unsqueeze(-2).expand(*value.shape[:-1], window, value.shape[-1]))
        return batch

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        self._check_window(tensordict)
        loss_planner, planner_info = self.planner_loss(tensordict)
        actor_out = self.actor_loss(self.actor_batch(tensordict))
        out = {"loss_planner": loss_planner, **planner_info}
        out.update(actor_out.items())
        return TensorDict(out, batch_size=[])
