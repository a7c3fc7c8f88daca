"""PPO for a recurrent policy and a separate value (Zhu et al. 2018, Sec. III-A, III-B2, App. A).

Built from TorchRL's [`KLPENPPOLoss`][torchrl.objectives.KLPENPPOLoss] (the default: the
paper trains with distributed PPO, whose trust region is a KL penalty whose weight
`beta` adapts to the measured KL) or [`ClipPPOLoss`][torchrl.objectives.ClipPPOLoss],
and one of TorchRL's value estimators:

* `"td1"` ([`TD1Estimator`][torchrl.objectives.value.TD1Estimator]), the K-step return
  of App. A: on a collected window of `K` steps (`K = 50`),
  `G_t = sum_{i=t}^{K-1} gamma^{i-t} r_i + gamma^{K-t} V(s_K)` and
  `A_t = G_t - V(s_t)`; a terminated step cuts the sum (no bootstrap), a truncated one
  bootstraps from `V` of its own next state. Sec. III-B2 writes the bootstrap weight as
  `gamma^{K-1}`; we use the usual `gamma^K` (for a window start), the discount of the
  step after the `K`-th reward.
* `"gae"` ([`GAE`][torchrl.objectives.value.GAE]) with `lmbda`.

TorchRL's `KLPENPPOLoss` adapts `beta` at every call (doubled when the batch's mean KL
exceeds `1.5 dtarg`, halved below `dtarg / 1.5`), not once per collected batch as
distributed PPO does; with many small updates per batch it can shrink towards zero. So
build the loss with `increment = decrement = 1` and call `adapt_kl_beta` once per batch.

The LSTM is trained by truncated backpropagation through time over the same `[B, K]`
windows: the loss runs the actor in recurrent mode from the hidden state stored at each
window's first step (see [`make_ppo_policy`][manipagents.modules.make_ppo_policy]).
"""

from __future__ import annotations

from typing import Any, Literal

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import ClipPPOLoss, KLPENPPOLoss, PPOLoss, ValueEstimators

from manipagents.modules.policies import is_recurrent

__all__ = ["KL_BETA_BOUNDS", "PPO_LOSSES", "PPO_VALUE_ESTIMATORS", "adapt_kl_beta", "make_ppo_loss"]

PPO_LOSSES: dict[str, type[PPOLoss]] = {"klpen": KLPENPPOLoss, "clip": ClipPPOLoss}
PPO_VALUE_ESTIMATORS: dict[str, ValueEstimators] = {"td1": ValueEstimators.TD1, "gae": ValueEstimators.GAE}


def _check_windows(loss: PPOLoss, args: tuple[Any, ...]) -> None:
    """Forward pre-hook: a recurrent actor needs `[B, K]` windows, time last."""
    if args and isinstance(args[0], TensorDictBase) and args[0].batch_dims < 2:
        raise ValueError(
            f"the actor is recurrent, so the PPO loss needs [B, K] windows of consecutive steps (time last); got a "
            f"batch of shape {tuple(args[0].shape)}: pass the collector's [num_envs, K] batch, or whole windows of it"
        )


def make_ppo_loss(
    actor: TensorDictModuleBase,
    critic: TensorDictModuleBase,
    *,
    loss: Literal["klpen", "clip"] = "klpen",
    estimator: Literal["td1", "gae"] = "td1",
    gamma: float = 0.99,
    lmbda: float = 0.95,
    loss_critic_type: str = "l2",
    entropy_coeff: float = 0.0,
    **loss_kwargs: Any,
) -> PPOLoss:
    """TorchRL's PPO loss for `actor` / `critic` with the chosen value estimator.

    `loss_objective` (plus `loss_entropy` when `entropy_coeff > 0`) trains the actor and
    `loss_critic` (`critic_coeff * ||V(s_t) - G_t||^2` by default) trains the critic;
    they share no parameters, so one optimiser with two parameter groups (App. A: Adam,
    lr `1e-4` for the policy, `1e-3` for the value) or two optimisers on the sum both
    work. The advantage is computed by the estimator when the input has none; call
    `loss.value_estimator(batch)` once per collected batch, under `torch.no_grad()`, to
    keep it fixed over the updates. With a recurrent actor the loss checks that it is
    given `[B, K]` windows.

    Args:
        actor: a `ProbabilisticActor` writing its distribution parameters and
            `"sample_log_prob"`, e.g. [`make_ppo_policy`][manipagents.modules.make_ppo_policy].
        critic: a `ValueOperator` writing `"state_value"`, e.g.
            [`make_privileged_value`][manipagents.modules.make_privileged_value].
        loss: `"klpen"` (adaptive KL penalty) or `"clip"` (clipped ratio).
        estimator: `"td1"` (K-step returns over the window) or `"gae"`.
        gamma: discount.
        lmbda: GAE's lambda (`estimator="gae"` only).
        loss_critic_type: `"l2"`, `"l1"` or `"smooth_l1"`.
        entropy_coeff: weight of the entropy bonus; `0` (the paper names none) turns it off.
        **loss_kwargs: further options of the TorchRL loss (`dtarg`, `beta`, `increment`,
            `decrement` for `"klpen"`; `clip_epsilon` for `"clip"`; `critic_coeff`,
            `normalize_advantage`, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import make_ppo_policy, make_privileged_value
        >>> policy = make_ppo_policy({("observation", "robot0_eef_pos"): (3,)}, 2, lstm_hidden=8)
        >>> value = make_privileged_value(5)
        >>> loss = make_ppo_loss(policy, value)
        >>> def obs(): return {("observation", "robot0_eef_pos"): torch.randn(4, 6, 3),
        ...                    ("observation", "privileged_state"): torch.randn(4, 6, 5)}
        >>> done = torch.zeros(4, 6, 1, dtype=torch.bool)
        >>> window = TensorDict({**obs(), "is_init": done.clone(), "next": TensorDict({**obs(),
        ...     "reward": torch.randn(4, 6, 1), "done": done, "terminated": done}, [4, 6])}, [4, 6])
        >>> with torch.no_grad():
        ...     window = policy(window)  # loc, scale, action, sample_log_prob (a collector writes them step by step)
        >>> out = loss(window)
        >>> (out["loss_objective"] + out["loss_critic"]).backward()
        >>> sorted(key for key in out.keys() if key.startswith("loss_"))
        ['loss_critic', 'loss_objective']
    """
    if loss not in PPO_LOSSES:
        raise ValueError(f"unknown PPO loss {loss!r}: expected one of {sorted(PPO_LOSSES)}")
    if estimator not in PPO_VALUE_ESTIMATORS:
        raise ValueError(f"unknown value estimator {estimator!r}: expected one of {sorted(PPO_VALUE_ESTIMATORS)}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if entropy_coeff < 0:
        raise ValueError(f"entropy_coeff must be non-negative, got {entropy_coeff}")
    ppo = PPO_LOSSES[loss](
        actor,
        critic,
        loss_critic_type=loss_critic_type,
        entropy_bonus=entropy_coeff > 0,
        entropy_coeff=entropy_coeff,
        **loss_kwargs,
    )
    hyperparams: dict[str, float] = {"gamma": gamma}
    if estimator == "gae":
        hyperparams["lmbda"] = lmbda
    ppo.make_value_estimator(PPO_VALUE_ESTIMATORS[estimator], **hyperparams)
    if is_recurrent(actor):
        ppo.register_forward_pre_hook(_check_windows)
    return ppo


#: the range `adapt_kl_beta` keeps `beta` in
KL_BETA_BOUNDS = (1e-4, 1e4)


def adapt_kl_beta(ppo: Any, kl: float, bounds: tuple[float, float] = KL_BETA_BOUNDS) -> float:
    """Distributed PPO's rule, once per batch: `beta *= 2` if `kl > 1.5 dtarg`, `beta /= 2` if `kl < dtarg / 1.5`,
    kept within `bounds`.

    The bounds are ours. Without them a policy whose updates stay below the target for most
    of a couple of hundred batches halves `beta` into float underflow: measured on the low-dim
    Lift preset, `beta` fell from 4,096 to exactly 0 within 175 batches (halved in 166), where
    doubling can no longer raise it, and from 400 batches later the KL averaged 4-14x the
    target with no penalty left. From the floor `beta` is back above 1 within 14 doublings.

    Returns the new `beta`.
    """
    if kl > 1.5 * ppo.dtarg:
        ppo.beta.data *= 2.0
    elif kl < ppo.dtarg / 1.5:
        ppo.beta.data /= 2.0
    ppo.beta.data.clamp_(*bounds)
    return float(ppo.beta)
