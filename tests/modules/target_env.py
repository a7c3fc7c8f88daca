"""A batched, short-horizon TorchRL environment for actor-critic tests: reach a fixed action target.

Each of `num_envs` episodes lasts `horizon` steps; the reward is
`-||clip(a, -1, 1) - target||^2`. The policy observes noise under
`("observation", "robot0_eef_pos")`; the privileged state `("observation",
"privileged_state")` holds the elapsed fraction of the episode and more noise.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

OBS_KEY = ("observation", "robot0_eef_pos")
STATE_KEY = ("observation", "privileged_state")


class TargetEnv(EnvBase):
    def __init__(
        self,
        num_envs: int = 8,
        *,
        horizon: int = 4,
        target: Sequence[float] = (0.6, -0.6),
        obs_dim: int = 3,
        state_dim: int = 4,
        seed: int = 0,
    ) -> None:
        super().__init__(batch_size=torch.Size([num_envs]))
        self.horizon, self.obs_dim, self.state_dim = horizon, obs_dim, state_dim
        self.target = torch.tensor(list(target), dtype=torch.float32)
        n = num_envs
        self.observation_spec = Composite(
            observation=Composite(
                robot0_eef_pos=Unbounded(shape=(n, obs_dim)),
                privileged_state=Unbounded(shape=(n, state_dim)),
                shape=(n,),
            ),
            shape=(n,),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, len(target)))
        self.reward_spec = Unbounded(shape=(n, 1))
        self.steps = torch.zeros(n, dtype=torch.long)
        self.rng = torch.Generator().manual_seed(seed)

    def _observation(self) -> dict:
        n = self.batch_size[0]
        elapsed = (self.steps.float() / self.horizon).unsqueeze(-1)
        return {
            OBS_KEY: torch.randn(n, self.obs_dim, generator=self.rng),
            STATE_KEY: torch.cat([elapsed, torch.randn(n, self.state_dim - 1, generator=self.rng)], -1),
        }

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.steps.zero_()
        else:
            self.steps[reset.view(-1)] = 0
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict({**self._observation(), "done": done, "terminated": done.clone()}, self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").clamp(-1.0, 1.0)
        reward = -(action - self.target).pow(2).sum(-1, keepdim=True)
        self.steps += 1
        done = (self.steps >= self.horizon).unsqueeze(-1)
        return TensorDict(
            {**self._observation(), "reward": reward, "done": done, "terminated": done.clone()}, self.batch_size
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else seed)
