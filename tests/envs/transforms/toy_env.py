"""A tiny TorchRL env whose observations reveal what the transforms did to them.

* ``("observation", "images", "agentview")`` uint8 ``[H, W, 3]``: channel 0 is the
  pixel's row, channel 1 its column, channel 2 the step index (mod 256), so a crop
  tells its own offsets and a held frame tells its age.
* ``("observation", "images", "robot0_eye_in_hand")`` uint8 ``[H, W, 3]``: black but
  for one white pixel at ``("observation", "dot")`` (row, column; float32 ``[2]``),
  drawn per episode at least ``dot_margin`` pixels away from the borders.
* ``("observation", "robot0_eef_pos")`` float32 ``[3]``: ``(offset + t, t, episode)``
  with ``offset`` drawn from the env's seeded generator at each reset.
* ``("observation", "received_action")`` float32 ``[action_dim]``: the action the env
  executed on the last step (zeros after a reset).

Episodes end (``terminated``) after ``horizon`` steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase


class ToyEnv(EnvBase):
    def __init__(
        self, horizon: int = 10, image_size: int = 12, action_dim: int = 7, dot_margin: int = 4
    ) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.horizon = horizon
        self.image_size = image_size
        self.dot_margin = dot_margin
        image_spec = Bounded(0, 255, shape=(image_size, image_size, 3), dtype=torch.uint8)
        self.observation_spec = Composite(
            observation=Composite(
                images=Composite(agentview=image_spec, robot0_eye_in_hand=image_spec.clone()),
                dot=Unbounded(shape=(2,), dtype=torch.float32),
                robot0_eef_pos=Unbounded(shape=(3,), dtype=torch.float32),
                received_action=Unbounded(shape=(action_dim,), dtype=torch.float32),
            )
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(action_dim,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self._generator = torch.Generator().manual_seed(0)
        self._t = 0
        self._episode = -1
        self._offset = 0.0
        self._dot = (dot_margin, dot_margin)

    def _observation(self, received_action: torch.Tensor) -> TensorDict:
        grid = torch.arange(self.image_size, dtype=torch.uint8)
        image = torch.stack(
            [
                grid[:, None].expand(self.image_size, self.image_size),
                grid[None, :].expand(self.image_size, self.image_size),
                torch.full((self.image_size, self.image_size), self._t % 256, dtype=torch.uint8),
            ],
            dim=-1,
        )
        wrist = torch.zeros(self.image_size, self.image_size, 3, dtype=torch.uint8)
        wrist[self._dot] = 255
        eef = torch.tensor([self._offset + self._t, self._t, self._episode], dtype=torch.float32)
        return TensorDict(
            {
                ("observation", "images", "agentview"): image,
                ("observation", "images", "robot0_eye_in_hand"): wrist,
                ("observation", "dot"): torch.tensor(self._dot, dtype=torch.float32),
                ("observation", "robot0_eef_pos"): eef,
                ("observation", "received_action"): received_action.clone(),
            },
            batch_size=[],
        )

    def _reset(self, tensordict: TensorDict | None = None, **kwargs) -> TensorDict:
        self._t = 0
        self._episode += 1
        self._offset = float(torch.randint(0, 1000, (), generator=self._generator))
        low, high = self.dot_margin, self.image_size - self.dot_margin
        self._dot = tuple(torch.randint(low, high, (2,), generator=self._generator).tolist())
        out = self._observation(torch.zeros(self.action_spec.shape))
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDict) -> TensorDict:
        self._t += 1
        out = self._observation(tensordict.get("action"))
        finished = torch.tensor([self._t >= self.horizon])
        out.set("reward", torch.zeros(1))
        out.set("done", finished)
        out.set("terminated", finished.clone())
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._generator = torch.Generator().manual_seed(0 if seed is None else seed)


IMAGE = ("observation", "images", "agentview")
WRIST = ("observation", "images", "robot0_eye_in_hand")
DOT = ("observation", "dot")
EEF = ("observation", "robot0_eef_pos")
RECEIVED = ("observation", "received_action")
