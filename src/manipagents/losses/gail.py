"""GAIL discriminator loss, GAIL reward and the hybrid reward of Zhu et al. 2018 (Sec. III-B, Eq. 1, Eq. 2).

Everything works on the discriminator's logits `l = logit D(s[, a])`, never on its
probabilities: `log D = -softplus(-l)` and `log(1 - D) = -softplus(l)` stay finite and
keep their gradients where `sigmoid(l)` rounds to exactly 0 or 1 (|l| above about 17 in
float32).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch.distributions import Bernoulli
from torch.nn import functional as F
from torchrl.objectives import LossModule

from manipagents.modules.discriminator import Discriminator

__all__ = ["GAILDiscriminatorLoss", "HybridReward", "gail_reward"]


def gail_reward(logits: torch.Tensor, clip: float | None = 10.0) -> torch.Tensor:
    """`r_gail = min(-log(1 - D), clip) = min(softplus(logit), clip)` (Sec. III-B, clipped at 10).

    `-log(1 - sigmoid(l)) = softplus(l)` exactly; the softplus form is finite for any
    logit (it is `l` for large `l` and `exp(l)` for very negative `l`), where the
    probability form gives `inf` once `sigmoid(l)` rounds to 1.

    Args:
        logits: discriminator logits, any shape.
        clip: upper bound on the reward (10 in the paper); `None` for no bound.

    Examples:
        >>> import torch
        >>> gail_reward(torch.tensor([-50.0, 0.0, 50.0]))
        tensor([1.9287e-22, 6.9315e-01, 1.0000e+01])
    """
    if clip is not None and not clip > 0:
        raise ValueError(f"clip must be positive or None, got {clip}")
    reward = F.softplus(logits)
    return reward if clip is None else reward.clamp_max(clip)


class GAILDiscriminatorLoss(LossModule):
    """Binary cross-entropy of a logit discriminator, expert = 1, policy = 0 (Zhu et al. Eq. 1).

    With `l_E` the logits on expert samples and `l_pi` those on policy samples,

        loss_discriminator = mean BCE(l_E, 1) + mean BCE(l_pi, 0)
                           = mean softplus(-l_E) + mean softplus(l_pi),

    i.e. minus the objective `E_E[log D] + E_pi[log(1 - D)]` that D maximises in Eq. 1,
    computed by `binary_cross_entropy_with_logits`. Optional terms:

    * `loss_gradient_penalty = gradient_penalty_coeff * mean((||grad_x l(x_hat)||_2 - 1)^2)`
      on interpolates `x_hat = eps * x_E + (1 - eps) * x_pi`, one `eps ~ U(0, 1)` per
      sample pair, the gradient taken over all of the discriminator's inputs together
      (WGAN-GP, Gulrajani et al. 2017). The first `min(N_E, N_pi)` samples of each
      (flattened) batch are paired, so the two batches may differ in size.
    * `loss_entropy = -entropy_coeff * mean H(Bernoulli(sigmoid(l)))` over both batches:
      an entropy bonus that keeps D from becoming over-confident.

    All `loss_*` terms belong to the discriminator's optimiser (Adam, lr 1e-4, App. A):
    minimise their sum. The inputs are detached, so no gradient reaches a network that
    produced the batches (the policy). Detached diagnostics: `expert_accuracy`
    (fraction with `l_E > 0`), `policy_accuracy` (fraction with `l_pi < 0`),
    `expert_d_mean` and `policy_d_mean` (mean `D = sigmoid(l)`), and `entropy` when the
    entropy bonus is on.

    Input: one TensorDict holding the expert batch at `"expert"` and the policy batch
    at `"policy"` (`set_keys(expert=..., policy=...)` renames them), each with the
    discriminator's own keys, for instance
    `TensorDict(expert=demo_batch, policy=collector_batch, batch_size=[])`. Like
    TorchRL's `GAILLoss` it takes a single TensorDict, as every `LossModule` does; but
    where `GAILLoss` expects flat, renamed entries of one batch (`"observation"` and
    `"collector_observation"`, equal batch sizes), sub-TensorDicts let the two batches
    keep the keys the discriminator reads (nested observation keys included) and
    have different sizes and batch shapes (a `[B]` demonstration batch against a
    `[num_envs, T]` collector batch).

    Differences from TorchRL's `torchrl.objectives.GAILLoss` (which wants a network
    ending in a sigmoid and applies `BCELoss` to probabilities): for moderate logits the
    BCE terms are equal; once `sigmoid(l)` rounds to 0 or 1 its log terms are clamped at
    -100 and their gradient vanishes, so a confident, wrong discriminator stops
    learning, while the logit form keeps the exact value and a gradient of
    `sigmoid(l) - label`. Its gradient penalty mixes the inputs with one `eps` per
    element and differentiates the probability; ours uses one `eps` per sample and
    differentiates the logit (the WGAN-GP recipe, unaffected by the sigmoid's
    saturation).

    Args:
        discriminator: the `Discriminator` (or any TensorDict module writing a logit at
            the `logit` key).
        gradient_penalty_coeff: weight of the gradient penalty; 0 turns it off.
        entropy_coeff: weight of the entropy bonus; 0 turns it off.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import Discriminator
        >>> key = ("observation", "object")
        >>> loss = GAILDiscriminatorLoss(Discriminator({key: (10,)}), gradient_penalty_coeff=10.0)
        >>> batch = TensorDict(expert=TensorDict({key: torch.randn(32, 10)}, [32]),
        ...                    policy=TensorDict({key: torch.randn(4, 16, 10)}, [4, 16]), batch_size=[])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_discriminator', 'loss_gradient_penalty']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable entries.

        Attributes:
            expert: the sub-TensorDict of expert (demonstration) samples. Defaults to `"expert"`.
            policy: the sub-TensorDict of policy samples. Defaults to `"policy"`.
            logit: where the discriminator writes its logit. Defaults to `"disc_logit"`.
        """

        expert: NestedKey = "expert"
        policy: NestedKey = "policy"
        logit: NestedKey = "disc_logit"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        discriminator: Discriminator | TensorDictModuleBase,
        *,
        gradient_penalty_coeff: float = 0.0,
        entropy_coeff: float = 0.0,
    ) -> None:
        super().__init__()
        for name, value in (("gradient_penalty_coeff", gradient_penalty_coeff), ("entropy_coeff", entropy_coeff)):
            if not value >= 0:
                raise ValueError(f"{name} must be non-negative, got {value}")
        self.discriminator = discriminator
        self.gradient_penalty_coeff = float(gradient_penalty_coeff)
        self.entropy_coeff = float(entropy_coeff)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [
            unravel_key((batch, key))
            for batch in (self.tensor_keys.expert, self.tensor_keys.policy)
            for key in self.discriminator.in_keys
        ]

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_discriminator"]
        if self.gradient_penalty_coeff:
            keys.append("loss_gradient_penalty")
        if self.entropy_coeff:
            keys.append("loss_entropy")
        keys += ["expert_accuracy", "policy_accuracy", "expert_d_mean", "policy_d_mean"]
        if self.entropy_coeff:
            keys.append("entropy")
        return keys

    def _inputs(self, tensordict: TensorDictBase, name: str) -> TensorDictBase:
        """The discriminator's inputs of one batch, detached and flattened to `[N]`."""
        key = getattr(self.tensor_keys, name)
        batch = tensordict.get(key, None)
        if not isinstance(batch, TensorDictBase):
            raise KeyError(
                f"GAILDiscriminatorLoss needs the {name} batch as a sub-TensorDict at {key!r}; "
                f"found keys {sorted(tensordict.keys(), key=str)}"
            )
        missing = [k for k in self.discriminator.in_keys if k not in batch.keys(include_nested=True)]
        if missing:
            present = sorted(batch.keys(include_nested=True, leaves_only=True), key=str)
            raise KeyError(f"the {name} batch lacks {missing}, read by the discriminator; it holds {present}")
        return batch.select(*self.discriminator.in_keys).detach().reshape(-1)

    def _logits(self, inputs: TensorDictBase) -> torch.Tensor:
        return self.discriminator(inputs).get(self.tensor_keys.logit)

    def gradient_penalty(self, expert: TensorDictBase, policy: TensorDictBase) -> torch.Tensor:
        """`mean((||grad_x l(x_hat)||_2 - 1)^2)` on per-sample interpolates of the paired samples."""
        n = min(expert.numel(), policy.numel())
        expert, policy = expert[:n], policy[:n]
        eps = torch.rand(n, 1, device=expert.device)
        mixed = TensorDict({}, [n], device=expert.device)
        for key in self.discriminator.in_keys:
            x_e, x_p = expert.get(key), policy.get(key)
            weight = eps.reshape(n, *([1] * (x_e.ndim - 1))).to(x_e.dtype)
            mixed.set(key, (weight * x_e + (1 - weight) * x_p).requires_grad_(True))
        leaves = [mixed.get(key) for key in self.discriminator.in_keys]
        grads = torch.autograd.grad(self._logits(mixed).sum(), leaves, create_graph=True)
        norm = torch.cat([g.reshape(n, -1) for g in grads], dim=-1).norm(dim=-1)
        return (norm - 1).pow(2).mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        expert = self._inputs(tensordict, "expert")
        policy = self._inputs(tensordict, "policy")
        logit_e, logit_p = self._logits(expert), self._logits(policy)
        bce = F.binary_cross_entropy_with_logits
        out = {"loss_discriminator": bce(logit_e, torch.ones_like(logit_e)) + bce(logit_p, torch.zeros_like(logit_p))}
        if self.gradient_penalty_coeff:
            out["loss_gradient_penalty"] = self.gradient_penalty_coeff * self.gradient_penalty(expert, policy)
        if self.entropy_coeff:
            entropy = Bernoulli(logits=torch.cat([logit_e, logit_p])).entropy().mean()
            out["loss_entropy"] = -self.entropy_coeff * entropy
            out["entropy"] = entropy.detach()
        logit_e, logit_p = logit_e.detach(), logit_p.detach()
        out.update(
            expert_accuracy=(logit_e > 0).float().mean(),
            policy_accuracy=(logit_p < 0).float().mean(),
            expert_d_mean=torch.sigmoid(logit_e).mean(),
            policy_d_mean=torch.sigmoid(logit_p).mean(),
        )
        return TensorDict(out, batch_size=[])


class HybridReward(TensorDictModuleBase):
    """`r = lam * r_gail(s_t[, a_t]) + (1 - lam) * r_task` (Zhu et al. Eq. 2), written into a batch of transitions.

    Reads the transition's own state `s_t` (and `a_t` when the discriminator reads
    actions) at the root of the batch, the entries the discriminator names, and the
    task reward at `("next", "reward")`; writes

    * `("next", "reward_task")`: the task reward (a copy of the env's reward),
    * `("next", "reward_gail")`: `gail_reward(l(s_t[, a_t]), clip)`,
    * `("next", "reward")`: the hybrid reward, which the value estimators read.

    `s_t`, not `s_{t+1}`: the paper's reward is `r_gail(s_t, a_t) = -log(1 - D(s_t, a_t))`,
    the demonstrations pair each stored state with the action taken from it (the state
    before the action), and TorchRL's GAIL example scores the root of the collector
    batch the same way; so D always compares like with like. The reward is computed
    under `torch.no_grad()` and never back-propagates into D. With `lam = 0` (RL only)
    the discriminator is not evaluated (it may be `None`) and `reward_gail` is zero;
    `lam = 1` is GAIL only.

    A module rather than an env transform: it scores a whole collected batch at once
    with the current discriminator in the learner's process, so it composes as
    `Collector(..., postproc=HybridReward(disc))`, as a replay buffer's `transform`
    (rewards recomputed at sampling time with the latest D), or called on a batch
    after each discriminator update. When `("next", "reward_task")` is already
    present it is used as the task reward, so scoring a batch again (a newer D, a
    replay buffer sampling a stored batch twice) never mixes a previous hybrid
    reward into the task term.

    Args:
        discriminator: the `Discriminator` (or any TensorDict module writing a logit
            at `logit_key`); may be `None` only with `lam = 0`.
        lam: the mixing weight in [0, 1] (0.5 in the paper).
        clip: clip of the GAIL reward (10).
        logit_key: where the discriminator writes its logit. Defaults to `"disc_logit"`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import Discriminator
        >>> key = ("observation", "object")
        >>> reward = HybridReward(Discriminator({key: (10,)}), lam=0.5)
        >>> batch = TensorDict({key: torch.randn(4, 8, 10), ("next", "reward"): torch.ones(4, 8, 1)}, [4, 8])
        >>> batch = reward(batch)
        >>> r = batch["next"]
        >>> torch.allclose(r["reward"], 0.5 * r["reward_gail"] + 0.5 * r["reward_task"])
        True
    """

    def __init__(
        self,
        discriminator: Discriminator | TensorDictModuleBase | None,
        lam: float = 0.5,
        *,
        clip: float | None = 10.0,
        logit_key: NestedKey = "disc_logit",
    ) -> None:
        super().__init__()
        if not 0.0 <= lam <= 1.0:
            raise ValueError(f"lam must lie in [0, 1] (Eq. 2), got {lam}")
        if discriminator is None and lam > 0:
            raise ValueError(f"lam = {lam} weights the GAIL reward, so a discriminator is needed")
        self.discriminator = discriminator
        self.lam = float(lam)
        self.clip = clip
        self.logit_key = logit_key
        disc_keys = [] if discriminator is None else list(discriminator.in_keys)
        self.in_keys = [*disc_keys, ("next", "reward")]
        self.out_keys = [("next", "reward_task"), ("next", "reward_gail"), ("next", "reward")]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        task = tensordict.get(("next", "reward_task"), None)
        if task is None:
            task = tensordict.get(("next", "reward"), None)
            if task is None:
                raise KeyError("HybridReward needs the task reward at ('next', 'reward'); the batch has none")
            task = task.clone()
        if self.lam > 0:
            try:
                logits = self.discriminator(tensordict.copy()).get(self.logit_key)
            except KeyError as err:
                raise KeyError(f"HybridReward: {err.args[0]}") from err
            gail = gail_reward(logits, self.clip).to(task.dtype).reshape(task.shape)
        else:
            gail = torch.zeros_like(task)
        tensordict.set(("next", "reward_task"), task)
        tensordict.set(("next", "reward_gail"), gail)
        tensordict.set(("next", "reward"), self.lam * gail + (1.0 - self.lam) * task)
        return tensordict
