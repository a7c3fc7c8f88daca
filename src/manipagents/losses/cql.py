"""Conservative Q-learning with the Lagrange dual (robomimic App. C.3, Tables 14, 15, 20; Kumar et al. 2020)."""

from __future__ import annotations

import math
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives import LossModule
from torchrl.objectives.utils import distance_loss

from manipagents.losses._utils import TransitionKeys, actor_distribution, bellman_target, transition_in_keys
from manipagents.modules.critics import QEnsemble, evaluation_mode

__all__ = ["CQLLoss"]


class CQLLoss(LossModule):
    """CQL(H) with a SAC actor, twin critics and the Lagrange dual on the conservative weight.

    Critics (`j = 1..N`, dataset `(s, a, r, s')`, `pi` the actor). The conservative
    term of critic `j` takes a log-sum-exp over `3M` actions per state
    (`M = num_random`, 10): `M` uniform in `[-1, 1]^|A|` with log-density
    `log(0.5^|A|)`, `M` from `pi(.|s)` and `M` from `pi(.|s')`, **all evaluated
    at** `s` and importance-corrected by their (detached) log-densities:

    $$
    C_j = w\Big(\mathbb{E}_s \log \sum_{k=1}^{3M} \exp\big(Q_j(s, a_k) - \log \mu_k(a_k)\big)
          - \mathbb{E}_{(s,a)} Q_j(s, a)\Big)
    $$

    (`w = min_q_weight`; like robomimic and Kumar et al.'s code, the sum is not divided
    by `3M`). With `alpha' = clamp(exp(log alpha'), 0, max_alpha_prime)` and
    `tau = lagrange_threshold` (5):

    * `loss_qvalue = sum_j [mean((Q_j(s, a) - y)^2) + alpha'.detach() * (C_j - tau)]`
      with the deterministic backup `y = r + (1 - d) gamma min_j Q'_j(s', a')`,
      `a' ~ pi(.|s')` (`- alpha log pi(a'|s')` added when `deterministic_backup=False`).
      Optimiser over `loss.qvalue_network_params`, lr 1e-3 (1e-4 image).
    * `loss_alpha_prime = -alpha' * mean_j(C_j.detach() - tau)`: reaches only
      `loss.log_alpha_prime`; its optimiser uses the critic lr (robomimic).
    * `loss_actor = mean(alpha.detach() * log pi(a~|s) - min_j Q_j(s, a~))` with
      `a~ ~ pi(.|s)` reparameterised and the critics' parameters detached; for the
      first `bc_start_steps` training calls `min_j Q_j` is replaced by
      `log pi(a|s)` of the dataset action. Optimiser over
      `loss.actor_network_params`, lr 3e-4 (1e-4 image).
    * `loss_alpha = -mean(log alpha * (log pi(a~|s) + H_target).detach())`,
      `H_target = -|A|` for `target_entropy="auto"` (robomimic's `"default"`): reaches
      only `loss.log_alpha`; its optimiser uses the policy lr (robomimic).

    As in robomimic 0.3.0 (`algo/cql.py`), `target_entropy=None` switches the entropy
    tuning off: `alpha` stays at `alpha_init` (robomimic: 1), `log_alpha` is a buffer
    and there is no `loss_alpha`. A `lagrange_threshold` of `None` or below 0 switches
    the dual off (robomimic's `target_q_gap`): `alpha'` is the constant `cql_weight`,
    `tau = 0` and there is no `loss_alpha_prime`. Target critics follow
    `SoftUpdate(loss, tau=5e-3)` and are evaluated in `eval()` mode (robomimic). Batch
    size 1024 low-dim, 8 image (Tables 14, 15). The rollout policy is
    [`CQLPolicy`][manipagents.modules.CQLPolicy]. Bootstrapping, n-step discounts and
    `infinite_horizon` are handled as in [`BCQLoss`][manipagents.losses.BCQLoss]. Each term
    has its own method: `actor_loss`, `alpha_loss`, `qvalue_loss` and `alpha_prime_loss`
    (as TorchRL's `CQLLoss`); `in_keys` / `out_keys` list what the loss reads and returns.

    Unlike TorchRL 0.14.1's `CQLLoss`, the log-sum-exp runs over the `3M` actions of
    a state (not over 3 values per sampled action), the `pi(.|s')` actions are scored
    at `s` (not `s'`), `alpha'` scales the critics' conservative term and
    `loss_alpha_prime` does not reach the critics.

    Args:
        actor_network: stochastic actor with `get_dist(td)` (tanh-Gaussian:
            [`make_tanh_gaussian_actor`][manipagents.modules.make_tanh_gaussian_actor]).
        qvalue_network: the critic ensemble.
        gamma: discount (0.99) when the batch has no `("next", "discount")`.
        num_random: `M`, actions per proposal distribution (10).
        target_entropy: `H_target`: `"auto"` for `-|A|`, a number, or `None` for a fixed
            `alpha` (no entropy tuning).
        alpha_init: initial entropy weight, the constant one with `target_entropy=None` (1).
        lagrange_threshold: `tau` (5); `None` or a negative value for a fixed `cql_weight`.
        cql_weight: fixed `alpha'` without Lagrange.
        alpha_prime_init: initial `alpha'` with Lagrange (1).
        max_alpha_prime: upper clamp of `alpha'` (1e6, robomimic).
        min_q_weight: `w` (1).
        deterministic_backup: drop the entropy term from the target (True).
        bc_start_steps: training calls that use the BC actor objective (0).
        infinite_horizon: scale terminal rewards by `1 / (1 - discount)`.
        loss_function: critic regression loss, `"l2"` (robomimic) or `"smooth_l1"`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from manipagents.modules import make_qvalue_ensemble, make_tanh_gaussian_actor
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
        target_entropy: float | Literal["auto"] | None = "auto",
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
        if target_entropy not in ("auto", None) and (
            isinstance(target_entropy, bool) or not isinstance(target_entropy, (int, float))
        ):
            raise ValueError(
                f"target_entropy must be 'auto', a number or None (fixed alpha), got {target_entropy!r}"
            )
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        self.automatic_entropy_tuning = target_entropy is not None
        if self.automatic_entropy_tuning:
            self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))
        else:
            self.register_buffer("log_alpha", torch.tensor(math.log(alpha_init)))
        self.with_lagrange = lagrange_threshold is not None and lagrange_threshold >= 0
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

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """The batch entries read: observations, action, and under `"next"` observations, reward, terminated."""
        observations = [*self.actor_network.in_keys, *self.qvalue_network.in_keys]
        return transition_in_keys(self.tensor_keys, observations)

    @property
    def out_keys(self) -> list[str]:
        """The loss terms and diagnostics returned."""
        terms = [
            "loss_actor",
            "loss_qvalue",
            *(["loss_alpha"] if self.automatic_entropy_tuning else []),
            *(["loss_alpha_prime"] if self.with_lagrange else []),
        ]
        return [*terms, "alpha", "alpha_prime", "entropy", "conservative_term", "q_data", "q_target"]

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"CQLLoss needs the batch entry {key}; found keys {list(tensordict.keys(True, True))}")
        return value

    @property
    def alpha_prime(self) -> torch.Tensor:
        """`alpha' = clamp(exp(log alpha'), 0, max_alpha_prime)`, or the fixed `cql_weight`."""
        if not self.with_lagrange:
            return torch.tensor(self.cql_weight, device=self.log_alpha.device)
        return self.log_alpha_prime.exp().clamp(0.0, self.max_alpha_prime)

    def _distribution(self, observation: TensorDictBase) -> torch.distributions.Distribution:
        with set_exploration_type(ExplorationType.RANDOM):
            return actor_distribution(self.actor_network, observation, select=True)

    @torch.no_grad()
    def _proposal_actions(
        self,
        current: torch.distributions.Distribution,
        following: torch.distributions.Distribution,
        action: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The `3M` actions `[*B, 3M, A]` scored at `s` and their log-densities `[*B, 3M]` (detached).

        Order: `M` uniform in `[-1, 1]^A`, `M` from `pi(.|s)`, `M` from `pi(.|s')`.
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
        """`C_j` per critic, `[N]`.

        From `Q_j(s, a_k)` `[N, *B, 3M, 1]`, the proposals' log-densities `[*B, 3M]`
        and `Q_j(s, a)` on the dataset actions `[N, *B, 1]`.
        """
        logsumexp = torch.logsumexp(q_proposals.squeeze(-1) - log_densities, dim=-1)
        return self.min_q_weight * (logsumexp.flatten(1).mean(1) - q_data.flatten(1).mean(1))

    def target_entropy_value(self, action_dim: int) -> float:
        """`H_target`: `-|A|` for `target_entropy="auto"` (entropy tuning only)."""
        if not self.automatic_entropy_tuning:
            raise RuntimeError("target_entropy=None: alpha is fixed, there is no entropy target")
        return -float(action_dim) if self.target_entropy == "auto" else float(self.target_entropy)

    def actor_loss(
        self, tensordict: TensorDictBase, current: torch.distributions.Distribution
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`loss_actor` and `log pi(a~|s)` of its reparameterised sample `a~ ~ pi(.|s)`.

        The critics are evaluated with detached parameters; during the first
        `bc_start_steps` training calls `min_j Q_j` is replaced by `log pi(a|s)` of the
        dataset action.
        """
        alpha = self.log_alpha.detach().exp()
        sampled, log_prob = rsample_and_log_prob(current)
        if self.training and self.bc_start_steps > 0 and self.num_updates < self.bc_start_steps:
            baseline = current.log_prob(self._get(tensordict, self.tensor_keys.action))
        else:
            q = self.qvalue_network(tensordict, sampled, params=self.qvalue_network_params, detached=True)
            baseline = q.min(0).values.squeeze(-1)
        return (alpha * log_prob - baseline).mean(), log_prob

    def alpha_loss(self, log_prob: torch.Tensor, action_dim: int) -> torch.Tensor:
        """`loss_alpha = -mean(log alpha * (log pi(a~|s) + H_target).detach())`."""
        return -(self.log_alpha * (log_prob.detach() + self.target_entropy_value(action_dim))).mean()

    @torch.no_grad()
    def target_value(self, tensordict: TensorDictBase, following: torch.distributions.Distribution) -> torch.Tensor:
        """`y = r + (1 - d) gamma min_j Q'_j(s', a')`, `a' ~ pi(.|s')` (`- alpha log pi(a'|s')` inside
        the min without the deterministic backup), `[*B, 1]`."""
        next_td = self._get(tensordict, "next")
        next_action, next_log_prob = rsample_and_log_prob(following)
        with evaluation_mode(self.qvalue_network):
            next_value = self.qvalue_network(next_td, next_action, params=self.target_qvalue_network_params)
        next_value = next_value.min(0).values
        if not self.deterministic_backup:
            next_value = next_value - self.log_alpha.exp() * next_log_prob.unsqueeze(-1)
        return bellman_target(
            self._get(tensordict, ("next", self.tensor_keys.reward)),
            self._get(tensordict, ("next", self.tensor_keys.terminated)),
            next_value,
            tensordict.get(("next", self.tensor_keys.discount), self.gamma),
            infinite_horizon=self.infinite_horizon,
        )

    def qvalue_loss(
        self,
        tensordict: TensorDictBase,
        current: torch.distributions.Distribution,
        following: torch.distributions.Distribution,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """`loss_qvalue`, the conservative terms `C_j` `[N]` and the critics' diagnostics."""
        action = self._get(tensordict, self.tensor_keys.action)
        target = self.target_value(tensordict, following)
        proposals, log_densities = self._proposal_actions(current, following, action)
        q_all = self.qvalue_network(tensordict, torch.cat([action.unsqueeze(-2), proposals], dim=-2))
        q_data, q_proposals = q_all[..., 0, :], q_all[..., 1:, :]
        td_loss = distance_loss(q_data, target.expand_as(q_data), self.loss_function).flatten(1).mean(1)
        conservative = self.conservative_term(q_proposals, log_densities, q_data)
        loss = (td_loss + self.alpha_prime.detach() * (conservative - self.threshold)).sum()
        info = {"conservative_term": conservative.detach().mean(), "q_data": q_data.detach().mean(), "q_target": target.mean()}
        return loss, conservative, info

    def alpha_prime_loss(self, conservative: torch.Tensor) -> torch.Tensor:
        """`loss_alpha_prime = -alpha' * mean_j(C_j.detach() - tau)` (Lagrange only)."""
        return -(self.alpha_prime * (conservative.detach() - self.threshold)).mean()

    @property
    def threshold(self) -> float:
        """`tau` of the Lagrange dual (0 without it, as robomimic's `target_q_gap`)."""
        return self.lagrange_threshold if self.with_lagrange else 0.0

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        action_dim = self._get(tensordict, self.tensor_keys.action).shape[-1]
        current = self._distribution(tensordict)
        with torch.no_grad():
            following = self._distribution(self._get(tensordict, "next"))
        loss_actor, log_prob = self.actor_loss(tensordict, current)
        loss_qvalue, conservative, qvalue_info = self.qvalue_loss(tensordict, current, following)
        out = {
            "loss_actor": loss_actor,
            "loss_qvalue": loss_qvalue,
            "alpha": self.log_alpha.detach().exp(),
            "alpha_prime": self.alpha_prime.detach(),
            "entropy": -log_prob.detach().mean(),
            **qvalue_info,
        }
        if self.automatic_entropy_tuning:
            out["loss_alpha"] = self.alpha_loss(log_prob, action_dim)
        if self.with_lagrange:
            out["loss_alpha_prime"] = self.alpha_prime_loss(conservative)
        if self.training:
            self.num_updates += 1
        return TensorDict(out, batch_size=[])
