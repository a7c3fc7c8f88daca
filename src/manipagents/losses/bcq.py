"""Batch-Constrained Q-learning (robomimic App. C.2, Tables 10, 11, 18, 19; Fujimoto et al. 2019)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import distance_loss

from manipagents.losses._utils import TransitionKeys, bellman_target, transition_in_keys
from manipagents.modules.critics import PerturbationActor, PolicySampler, QEnsemble, evaluation_mode
from manipagents.modules.vae import VAE

__all__ = ["BCQLoss"]


class BCQLoss(LossModule):
    """BCQ with a generative action sampler, a critic ensemble and an optional perturbation actor.

    With `a_1..a_K` drawn from the sampler at `s'` (`K = num_action_samples = 10`)
    and, when a perturbation actor is given, replaced by `xi'(s', a_i)` (target actor):

    $$
    y = r + (1 - d)\\,\\gamma\\,\\max_i \\big[\\lambda \\min_j Q'_j(s', a_i)
        + (1 - \\lambda) \\max_j Q'_j(s', a_i)\\big]
    $$

    with `lambda = ensemble_weight = 0.75` and `Q'_j` the target critics. The terms,
    each owned by its own optimiser:

    * `loss_action_sampler` — VAE sampler: `mean(||x_hat - a||^2) + kl_weight * KL`
      (reconstruction averaged over action dims, KL summed over latent dims); GMM
      sampler ([`PolicySampler`][manipagents.modules.critics.PolicySampler], Table 19):
      `-mean(log pi(a | s))`. Optimiser over `loss.action_sampler_params`, lr ASLR
      (1e-4; 1e-3 for MG).
    * `loss_qvalue` — `sum_j mean((Q_j(s, a) - y)^2)`. Optimiser over
      `loss.qvalue_network_params`, lr CLR (1e-4; 1e-3 for MG and image PH).
    * `loss_actor` (only with a perturbation actor, on for MG low-dim data) —
      `-mean(Q_1(s, xi(s, a)))` for `a` drawn from the sampler at `s`. Optimiser
      over `loss.actor_network_params` (1e-3, robomimic).

    Each term reaches only its own network: the target is computed without gradients,
    sampled actions are detached and the actor's critic is evaluated with detached
    parameters. As in robomimic, action proposals are drawn with the sampler in
    `eval()` mode (a GMM sampler with low-noise evaluation then returns mode means)
    and the target networks are evaluated in `eval()` mode. Target critics (and the target actor) follow
    `SoftUpdate(loss, tau=5e-4)` (5e-3 for MG). The rollout policy is
    [`ArgmaxQPolicy`][manipagents.modules.critics.ArgmaxQPolicy] (100 candidates).

    The bootstrap is cut by `("next", "terminated")`. For n-step returns the batch
    carries the discounted reward sum in `("next", "reward")` and the per-sample
    discount `gamma ** n` in `("next", "discount")` (`gamma` when that entry is
    absent). `infinite_horizon=True` divides terminal rewards by `1 - discount`
    (robomimic `algo.infinite_horizon`).

    Args:
        action_sampler: [`VAE`][manipagents.modules.vae.VAE] over actions (latent 14,
            `output_squash="tanh"`; GMM prior for MH) or a
            [`PolicySampler`][manipagents.modules.critics.PolicySampler].
        qvalue_network: the critic ensemble (2 critics).
        perturbation_actor: optional [`PerturbationActor`][manipagents.modules.critics.PerturbationActor].
        kl_weight: VAE KL weight (0.05 PH; 0.5 MH and MG).
        ensemble_weight: `lambda` of the min/max mix (0.75).
        num_action_samples: sampler draws per next state for the target (10).
        gamma: discount (0.99), used when the batch has no discount entry.
        infinite_horizon: scale terminal rewards by `1 / (1 - discount)`.
        loss_function: critic regression loss, `"l2"` (robomimic) or `"smooth_l1"`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from manipagents.modules.critics import make_qvalue_ensemble
        >>> from manipagents.modules.vae import VAE
        >>> shapes = {("observation", "state"): (3,)}
        >>> vae = VAE(2, shapes, latent_dim=4, encoder_dims=(16,), decoder_dims=(16,), output_squash="tanh")
        >>> loss = BCQLoss(vae, make_qvalue_ensemble(shapes, 2, hidden_dims=(16,)), kl_weight=0.05)
        >>> updater = SoftUpdate(loss, tau=5e-4)
        >>> batch = TensorDict({
        ...     ("observation", "state"): torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1,
        ...     ("next", "observation", "state"): torch.randn(8, 3), ("next", "reward"): torch.rand(8, 1),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool)}, [8])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action_sampler', 'loss_qvalue']
        >>> (out["loss_action_sampler"] + out["loss_qvalue"]).backward()
    """

    _AcceptedKeys = TransitionKeys

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    action_sampler: VAE | PolicySampler
    action_sampler_params: TensorDictParams
    target_action_sampler_params: TensorDictParams
    qvalue_network: QEnsemble
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams
    actor_network: PerturbationActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        action_sampler: VAE | PolicySampler,
        qvalue_network: QEnsemble,
        perturbation_actor: PerturbationActor | None = None,
        *,
        kl_weight: float = 0.05,
        ensemble_weight: float = 0.75,
        num_action_samples: int = 10,
        gamma: float = 0.99,
        infinite_horizon: bool = False,
        loss_function: str = "l2",
    ) -> None:
        super().__init__()
        if not isinstance(action_sampler, (VAE, PolicySampler)):
            raise TypeError(f"action_sampler must be a VAE or a PolicySampler, got {type(action_sampler).__name__}")
        if not 0.0 <= ensemble_weight <= 1.0:
            raise ValueError(f"ensemble_weight must lie in [0, 1], got {ensemble_weight}")
        if num_action_samples < 1:
            raise ValueError(f"num_action_samples must be at least 1, got {num_action_samples}")
        self.convert_to_functional(action_sampler, "action_sampler")
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        self.has_actor = perturbation_actor is not None
        if self.has_actor:
            self.convert_to_functional(perturbation_actor, "actor_network", create_target_params=True)
        self.kl_weight = kl_weight
        self.ensemble_weight = ensemble_weight
        self.num_action_samples = num_action_samples
        self.gamma = gamma
        self.infinite_horizon = infinite_horizon
        self.loss_function = loss_function

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """The batch entries read: observations, action, and under `"next"` observations, reward, terminated."""
        networks = [self.action_sampler, self.qvalue_network, *([self.actor_network] if self.has_actor else [])]
        return transition_in_keys(self.tensor_keys, [key for network in networks for key in network.in_keys])

    @property
    def out_keys(self) -> list[str]:
        """The loss terms and diagnostics returned."""
        sampler = ["reconstruction_loss", "kl_loss", "encoder_variance"] if isinstance(self.action_sampler, VAE) else []
        return ["loss_action_sampler", "loss_qvalue", *(["loss_actor"] if self.has_actor else []), *sampler, "q_target", "q_pred"]

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"BCQLoss needs the batch entry {key}; found keys {list(tensordict.keys(True, True))}")
        return value

    def action_sampler_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """`loss_action_sampler` and its diagnostics."""
        action = self._get(tensordict, self.tensor_keys.action)
        if isinstance(self.action_sampler, VAE):
            terms = {key: value.mean() for key, value in self.action_sampler.loss_terms(action, tensordict).items()}
            loss = terms["reconstruction_loss"] + self.kl_weight * terms["kl_loss"]
            return loss, {key: value.detach() for key, value in terms.items()}
        return -self.action_sampler.log_prob(tensordict, action).mean(), {}

    @torch.no_grad()
    def target_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """`y` of the class docstring, `[*B, 1]`."""
        next_td = self._get(tensordict, "next")
        actor = self.actor_network if self.has_actor else None
        with evaluation_mode(self.action_sampler, self.qvalue_network, actor):
            candidates = self.action_sampler.sample(next_td, self.num_action_samples)
            if self.has_actor:
                with self.target_actor_network_params.to_module(self.actor_network):
                    candidates = self.actor_network(next_td, candidates)
            values = self.qvalue_network(next_td, candidates, params=self.target_qvalue_network_params)  # [N, *B, K, 1]
        lam = self.ensemble_weight
        mixed = lam * values.min(0).values + (1.0 - lam) * values.max(0).values
        reward = self._get(tensordict, ("next", self.tensor_keys.reward))
        terminated = self._get(tensordict, ("next", self.tensor_keys.terminated))
        discount = tensordict.get(("next", self.tensor_keys.discount), self.gamma)
        return bellman_target(
            reward, terminated, mixed.max(-2).values, discount, infinite_horizon=self.infinite_horizon
        )

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """`loss_qvalue` and its diagnostics."""
        target = self.target_value(tensordict)
        q_pred = self.qvalue_network(tensordict, self._get(tensordict, self.tensor_keys.action))  # [N, *B, 1]
        td_loss = distance_loss(q_pred, target.expand_as(q_pred), self.loss_function)
        loss = td_loss.flatten(1).mean(1).sum()
        return loss, {"q_target": target.mean(), "q_pred": q_pred.detach().mean()}

    def actor_loss(self, tensordict: TensorDictBase) -> torch.Tensor:
        """`loss_actor = -mean(Q_1(s, xi(s, a)))`, `a` drawn from the sampler (detached)."""
        with torch.no_grad(), evaluation_mode(self.action_sampler):
            sampled = self.action_sampler.sample(tensordict, 1).squeeze(-2)
        perturbed = self.actor_network(tensordict, sampled)
        q = self.qvalue_network(tensordict, perturbed, member=0, params=self.qvalue_network_params, detached=True)
        return -q.mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        loss_sampler, sampler_info = self.action_sampler_loss(tensordict)
        loss_qvalue, qvalue_info = self.qvalue_loss(tensordict)
        out = {"loss_action_sampler": loss_sampler, "loss_qvalue": loss_qvalue, **sampler_info, **qvalue_info}
        if self.has_actor:
            out["loss_actor"] = self.actor_loss(tensordict)
        return TensorDict(out, batch_size=[])
