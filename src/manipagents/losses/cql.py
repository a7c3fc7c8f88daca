"""Conservative Q-learning with the Lagrange dual (robomimic App. C.3, Tables 14, 15, 20; Kumar et al. 2020)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives import LossModule
from torchrl.objectives.utils import distance_loss

from manipagents.losses._utils import TransitionKeys
from manipagents.modules.critics import QEnsemble, bellman_target, evaluation_mode
from manipagents.modules.encoders import ObservationEncoder
from manipagents.modules.heads import _mlp

__all__ = ["CQLLoss", "CQLPolicy", "TanhGaussianHead", "make_tanh_gaussian_actor"]


class TanhGaussianHead(nn.Module):
    """``features → (loc, scale)`` of a tanh-Gaussian (robomimic ``GaussianActorNetwork``, CQL settings).

    ``loc`` is clamped to ``mean_limits`` (-9, 9); ``scale = exp(raw).clamp(*std_limits)``
    with ``std_limits`` (0.007, 7.5); the output layer is initialised uniformly in
    ``[-init_last_layer, init_last_layer]`` (0.001).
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
        self.mlp = _mlp(in_features, 2 * action_dim, hidden_dims)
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
    """CQL's actor (Tables 14, 15: MLP (300, 400)): ObservationEncoder → :class:`TanhGaussianHead` → TanhNormal.

    Samples by default; ``CQLPolicy(actor)`` acts with ``tanh(loc)``.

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
    """CQL rollout policy: the actor's deterministic action (``tanh(loc)`` for a tanh-Gaussian), no gradients."""

    def __init__(self, actor: TensorDictModuleBase) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(tensordict)


class CQLLoss(LossModule):
    """CQL(H) with a SAC actor, twin critics and the Lagrange dual on the conservative weight.

    Critics (``j = 1..N``, dataset ``(s, a, r, s')``, ``pi`` the actor). The conservative
    term of critic ``j`` takes a log-sum-exp over ``3M`` actions per state
    (``M = num_random``, 10): ``M`` uniform in ``[-1, 1]^|A|`` with log-density
    ``log(0.5^|A|)``, ``M`` from ``pi(.|s)`` and ``M`` from ``pi(.|s')``, **all evaluated
    at** ``s`` and importance-corrected by their (detached) log-densities:

    .. math::

        C_j = w\\Big(\\mathbb{E}_s \\log \\sum_{k=1}^{3M} \\exp\\big(Q_j(s, a_k) - \\log \\mu_k(a_k)\\big)
              - \\mathbb{E}_{(s,a)} Q_j(s, a)\\Big)

    (``w = min_q_weight``; like robomimic and Kumar et al.'s code, the sum is not divided
    by ``3M``). With ``alpha' = clamp(exp(log alpha'), 0, max_alpha_prime)`` and
    ``tau = lagrange_threshold`` (5):

    * ``loss_qvalue = sum_j [mean((Q_j(s, a) - y)^2) + alpha'.detach() * (C_j - tau)]``
      with the deterministic backup ``y = r + (1 - d) gamma min_j Q'_j(s', a')``,
      ``a' ~ pi(.|s')`` (``- alpha log pi(a'|s')`` added when ``deterministic_backup=False``).
      Optimiser over ``loss.qvalue_network_params``, lr 1e-3 (1e-4 image).
    * ``loss_alpha_prime = -alpha' * mean_j(C_j.detach() - tau)``: reaches only
      ``loss.log_alpha_prime``; its optimiser uses the critic lr (robomimic).
    * ``loss_actor = mean(alpha.detach() * log pi(a~|s) - min_j Q_j(s, a~))`` with
      ``a~ ~ pi(.|s)`` reparameterised and the critics' parameters detached; for the
      first ``bc_start_steps`` training calls ``min_j Q_j`` is replaced by
      ``log pi(a|s)`` of the dataset action. Optimiser over
      ``loss.actor_network_params``, lr 3e-4 (1e-4 image).
    * ``loss_alpha = -mean(log alpha * (log pi(a~|s) + H_target).detach())``,
      ``H_target = -|A|``: reaches only ``loss.log_alpha``; its optimiser uses the policy
      lr (robomimic).

    Without Lagrange (``lagrange_threshold=None``) ``alpha'`` is the constant
    ``cql_weight``, ``tau = 0`` and there is no ``loss_alpha_prime``. Target critics
    follow ``SoftUpdate(loss, tau=5e-3)`` and are evaluated in ``eval()`` mode
    (robomimic). Batch size 1024 low-dim, 8 image (Tables 14, 15). The rollout policy is
    :class:`CQLPolicy`. Bootstrapping, n-step discounts and ``infinite_horizon`` are
    handled as in :class:`~manipagents.losses.bcq.BCQLoss`.

    Unlike TorchRL 0.14.1's ``CQLLoss``, the log-sum-exp runs over the ``3M`` actions of
    a state (not over 3 values per sampled action), the ``pi(.|s')`` actions are scored
    at ``s`` (not ``s'``), ``alpha'`` scales the critics' conservative term and
    ``loss_alpha_prime`` does not reach the critics.

    Args:
        actor_network: stochastic actor with ``get_dist(td)`` (tanh-Gaussian:
            :func:`make_tanh_gaussian_actor`).
        qvalue_network: the critic ensemble.
        gamma: discount (0.99) when the batch has no ``("next", "discount")``.
        num_random: ``M``, actions per proposal distribution (10).
        target_entropy: ``H_target``; ``"auto"`` for ``-|A|``.
        alpha_init: initial entropy weight (1).
        lagrange_threshold: ``tau`` (5); ``None`` for a fixed ``cql_weight``.
        cql_weight: fixed ``alpha'`` without Lagrange.
        alpha_prime_init: initial ``alpha'`` with Lagrange (1).
        max_alpha_prime: upper clamp of ``alpha'`` (1e6, robomimic).
        min_q_weight: ``w`` (1).
        deterministic_backup: drop the entropy term from the target (True).
        bc_start_steps: training calls that use the BC actor objective (0).
        infinite_horizon: scale terminal rewards by ``1 / (1 - discount)``.
        loss_function: critic regression loss, ``"l2"`` (robomimic) or ``"smooth_l1"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from manipagents.modules.critics import make_qvalue_ensemble
        >>> shapes = {("observation", "state"): (3,)}
        >>> loss = CQLLoss(make_tanh_gaussian_actor(shapes, 2, hidden_dims=(16,)),
        ...                make_qvalue_ensemble(shapes, 2, hidden_dims=(16,)))
        >>> updater = SoftUpdate(loss, tau=5e-3)
        >>> batch = TensorDict({
        ...     ("observation", "state"): torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1,
        ...     ("next", "observation", "state"): torch.randn(8, 3), ("next", "reward"): torch.rand(8, 1),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool)}, [8])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_alpha_prime', 'loss_qvalue']
        >>> sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    """

    _AcceptedKeys = TransitionKeys

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    actor_network: ProbabilisticActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    qvalue_network: QEnsemble
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        qvalue_network: QEnsemble,
        *,
        gamma: float = 0.99,
        num_random: int = 10,
        target_entropy: float | str = "auto",
        alpha_init: float = 1.0,
        lagrange_threshold: float | None = 5.0,
        cql_weight: float = 1.0,
        alpha_prime_init: float = 1.0,
        max_alpha_prime: float = 1e6,
        min_q_weight: float = 1.0,
        deterministic_backup: bool = True,
        bc_start_steps: int = 0,
        infinite_horizon: bool = False,
        loss_function: str = "l2",
    ) -> None:
        super().__init__()
        if num_random < 1:
            raise ValueError(f"num_random must be at least 1, got {num_random}")
        if target_entropy != "auto" and not isinstance(target_entropy, (int, float)):
            raise ValueError(f"target_entropy must be 'auto' or a number, got {target_entropy!r}")
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))
        self.with_lagrange = lagrange_threshold is not None
        if self.with_lagrange:
            self.log_alpha_prime = nn.Parameter(torch.tensor(math.log(alpha_prime_init)))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.gamma = gamma
        self.num_random = num_random
        self.target_entropy = target_entropy
        self.lagrange_threshold = lagrange_threshold
        self.cql_weight = cql_weight
        self.max_alpha_prime = max_alpha_prime
        self.min_q_weight = min_q_weight
        self.deterministic_backup = deterministic_backup
        self.bc_start_steps = bc_start_steps
        self.infinite_horizon = infinite_horizon
        self.loss_function = loss_function

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"CQLLoss needs the batch entry {key}; found keys {list(tensordict.keys(True, True))}")
        return value

    @property
    def alpha_prime(self) -> torch.Tensor:
        """``alpha' = clamp(exp(log alpha'), 0, max_alpha_prime)``, or the fixed ``cql_weight``."""
        if not self.with_lagrange:
            return torch.tensor(self.cql_weight, device=self.log_alpha.device)
        return self.log_alpha_prime.exp().clamp(0.0, self.max_alpha_prime)

    def _distribution(self, observation: TensorDictBase) -> torch.distributions.Distribution:
        with set_exploration_type(ExplorationType.RANDOM):
            return self.actor_network.get_dist(observation.select(*self.actor_network.in_keys))

    @torch.no_grad()
    def _proposal_actions(
        self,
        current: torch.distributions.Distribution,
        following: torch.distributions.Distribution,
        action: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``3M`` actions ``[*B, 3M, A]`` scored at ``s`` and their log-densities ``[*B, 3M]`` (detached).

        Order: ``M`` uniform in ``[-1, 1]^A``, ``M`` from ``pi(.|s)``, ``M`` from ``pi(.|s')``.
        """
        m, action_dim = self.num_random, action.shape[-1]
        uniform = torch.rand(*action.shape[:-1], m, action_dim, dtype=action.dtype, device=action.device) * 2 - 1
        uniform_log_density = uniform.new_full(uniform.shape[:-1], action_dim * math.log(0.5))
        proposals, log_densities = [uniform], [uniform_log_density]
        for dist in (current, following):
            sample, log_prob = rsample_and_log_prob(dist, (m,))
            proposals.append(sample.movedim(0, -2))
            log_densities.append(log_prob.movedim(0, -1))
        return torch.cat(proposals, dim=-2), torch.cat(log_densities, dim=-1)

    def conservative_term(
        self, q_proposals: torch.Tensor, log_densities: torch.Tensor, q_data: torch.Tensor
    ) -> torch.Tensor:
        """``C_j`` per critic, ``[N]``.

        From ``Q_j(s, a_k)`` ``[N, *B, 3M, 1]``, the proposals' log-densities ``[*B, 3M]``
        and ``Q_j(s, a)`` on the dataset actions ``[N, *B, 1]``.
        """
        logsumexp = torch.logsumexp(q_proposals.squeeze(-1) - log_densities, dim=-1)
        return self.min_q_weight * (logsumexp.flatten(1).mean(1) - q_data.flatten(1).mean(1))

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        action = self._get(tensordict, self.tensor_keys.action)
        next_td = self._get(tensordict, "next")
        action_dim = action.shape[-1]
        target_entropy = -float(action_dim) if self.target_entropy == "auto" else float(self.target_entropy)
        alpha = self.log_alpha.detach().exp()

        current = self._distribution(tensordict)
        with torch.no_grad():
            following = self._distribution(next_td)

        # actor and entropy weight
        sampled, log_prob = rsample_and_log_prob(current)
        if self.training and self.num_updates < self.bc_start_steps:
            baseline = current.log_prob(action)
        else:
            detached = self.qvalue_network_params.detach()
            baseline = self.qvalue_network(tensordict, sampled, params=detached).min(0).values.squeeze(-1)
        loss_actor = (alpha * log_prob - baseline).mean()
        loss_alpha = -(self.log_alpha * (log_prob.detach() + target_entropy)).mean()

        # critics: TD regression towards the (deterministic) backup
        with torch.no_grad():
            next_action, next_log_prob = rsample_and_log_prob(following)
            with evaluation_mode(self.qvalue_network):
                next_value = self.qvalue_network(next_td, next_action, params=self.target_qvalue_network_params)
            next_value = next_value.min(0).values
            if not self.deterministic_backup:
                next_value = next_value - alpha * next_log_prob.unsqueeze(-1)
            target = bellman_target(
                self._get(tensordict, ("next", self.tensor_keys.reward)),
                self._get(tensordict, ("next", self.tensor_keys.terminated)),
                next_value,
                tensordict.get(("next", self.tensor_keys.discount), self.gamma),
                infinite_horizon=self.infinite_horizon,
            )
        proposals, log_densities = self._proposal_actions(current, following, action)
        q_all = self.qvalue_network(tensordict, torch.cat([action.unsqueeze(-2), proposals], dim=-2))
        q_data, q_proposals = q_all[..., 0, :], q_all[..., 1:, :]
        td_loss = distance_loss(q_data, target.expand_as(q_data), self.loss_function).flatten(1).mean(1)
        conservative = self.conservative_term(q_proposals, log_densities, q_data)
        threshold = self.lagrange_threshold if self.with_lagrange else 0.0
        alpha_prime = self.alpha_prime
        loss_qvalue = (td_loss + alpha_prime.detach() * (conservative - threshold)).sum()

        out = {
            "loss_actor": loss_actor,
            "loss_qvalue": loss_qvalue,
            "loss_alpha": loss_alpha,
            "alpha": alpha,
            "alpha_prime": alpha_prime.detach(),
            "entropy": -log_prob.detach().mean(),
            "conservative_term": conservative.detach().mean(),
            "q_data": q_data.detach().mean(),
            "q_target": target.mean(),
        }
        if self.with_lagrange:
            out["loss_alpha_prime"] = -(alpha_prime * (conservative.detach() - threshold)).mean()
        if self.training:
            self.num_updates += 1
        return TensorDict(out, batch_size=[])
