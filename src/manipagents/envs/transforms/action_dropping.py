"""Random action dropping: repeat the last executed action (Zhu et al. 2018, App. B.A)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, expand_as_right, unravel_key
from torchrl.data import Categorical, Composite

from manipagents.envs.transforms._random import RandomTransform, uniform

__all__ = ["ActionDropping"]


class ActionDropping(RandomTransform):
    """Execute each policy action with probability `1 - p`, else repeat the last executed one.

    Zhu et al. (2018), App. B.A: "each action emitted by the agent has a 50% chance
    of being executed immediately in which case the action is flagged as the last
    executed action. If the current action is not executed, the last executed
    action will then be executed." With `d_t ~ Bernoulli(p)` drawn independently
    per sub-environment and step,

    `executed_t = last_t if d_t else action_t`,  `last_{t+1} = executed_t`.

    The first step after a reset has no executed action yet: it always executes
    the policy action (`d_0 = False`), which then becomes the last executed one.

    The policy's action stays under `action_key`; the action that reached the
    env is recorded under `("next", executed_key)` and whether the policy action
    was dropped under `("next", dropped_key)` (`bool [*batch, 1]`). After
    `step_mdp` the root `executed_key` is the last executed action, i.e. the
    transform's state, next to the new policy action. Actions are handled in the
    action space seen at the transform's place in the chain (the policy's own when
    no action transform comes after it).

    Args:
        p: probability of dropping an action.
        action_key: the policy's action.
        executed_key: where the executed action is recorded.
        dropped_key: where the drop flag is recorded.
        state_key: namespace of the stream state and first-step flag.
        seed: seeds the generator of the per-episode streams; `None` uses torch's global one.

    Examples:
        >>> dropping = ActionDropping(p=0.5)
        >>> dropping.executed_key, dropping.dropped_key
        ('action_executed', 'action_dropped')
    """

    def __init__(
        self,
        p: float = 0.5,
        action_key: NestedKey = "action",
        executed_key: NestedKey = "action_executed",
        dropped_key: NestedKey = "action_dropped",
        *,
        state_key: NestedKey = "action_dropping",
        seed: int | None = None,
    ) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"ActionDropping: p must be in [0, 1], got {p}.")
        super().__init__(state_key=state_key, seed=seed)
        self.p = float(p)
        self.action_key = unravel_key(action_key)
        self.executed_key = unravel_key(executed_key)
        self.dropped_key = unravel_key(dropped_key)
        self.first_step_key = (*self.state_key, "first_step")

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Replace the action sent to the env by the last executed one where it is dropped.

        Works on TorchRL's shallow copy of the step input: the executed action and the
        drop flag are also stashed there for `_step`, the caller's data is untouched.
        """
        action = tensordict.get(self.action_key)
        u, _ = uniform(tensordict.get(self.rng_key), 1)
        dropped = (u < self.p) & ~tensordict.get(self.first_step_key)
        executed = torch.where(
            expand_as_right(dropped[..., 0], action), tensordict.get(self.executed_key), action
        )
        tensordict.set(self.action_key, executed)
        tensordict.set(self.executed_key, executed)
        tensordict.set(self.dropped_key, dropped)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        _, state = uniform(tensordict.get(self.rng_key), 1)
        next_tensordict.set(self.rng_key, state)
        next_tensordict.set(self.executed_key, tensordict.get(self.executed_key))
        next_tensordict.set(self.dropped_key, tensordict.get(self.dropped_key))
        next_tensordict.set(self.first_step_key, torch.zeros_like(tensordict.get(self.first_step_key)))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        device = tensordict_reset.device
        spec = self.parent.full_action_spec[self.action_key]
        tensordict_reset.set(self.rng_key, self._fresh_streams(tensordict, tensordict_reset))
        tensordict_reset.set(self.executed_key, spec.zero())
        tensordict_reset.set(self.dropped_key, torch.zeros((*batch, 1), dtype=torch.bool, device=device))
        tensordict_reset.set(self.first_step_key, torch.ones((*batch, 1), dtype=torch.bool, device=device))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "ActionDropping changes the actions sent to an env; append it to an env, not to a replay buffer."
        )

    def _state_specs(self, observation_spec: Composite) -> dict:
        flag = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
        )
        return {
            **super()._state_specs(observation_spec),
            self.executed_key: self.parent.full_action_spec[self.action_key].clone(),
            self.dropped_key: flag,
            self.first_step_key: flag.clone(),
        }

    def __repr__(self) -> str:
        return (
            f"ActionDropping(p={self.p}, action_key={self.action_key!r}, executed_key={self.executed_key!r})"
        )
