"""Observation sample-and-hold at lower rates than the controller (Zhu et al. 2018, App. B)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, expand_as_right, unravel_key
from torchrl.data import Composite

from manipagents.envs.transforms._random import RandomTransform, int_spec

__all__ = ["FrameDelay"]


class FrameDelay(RandomTransform):
    """Refresh each observation key only every `period` env steps and hold it in between.

    Zhu et al. (2018), App. B observe pixels at 5 Hz and proprioception at 10 Hz
    under a 20 Hz controller: `FrameDelay({image_key: 4, proprio_key: 2})`. With
    phase `r` the value of `key` emitted at step `t` of an episode is the
    environment's value at step `s(t) = max{s ≤ t : s = 0 or (s + r) mod period = 0}`:
    the reset observation is always fresh, then the key refreshes every `period`
    steps. `r = 0` unless `random_phase=True`, which draws `r ~ U{0..period-1}`
    per key, per sub-environment and per episode.

    The transform keeps, in the TensorDict, a countdown to the next refresh per key
    (`(*state_key, "countdown")`, `int64 [*batch, n_keys]`) and its own copy of
    each held value under `(*state_key, *key)`, so any transform placed after it
    (crops, noise) sees the held raw value and not its own earlier output. Those
    copies are part of every collected step: exclude `state_key` before storing
    rollouts if memory matters.

    Args:
        periods: `{observation key: period in env steps}` (`period >= 1`; 1 = no hold).
        random_phase: draw a random phase per key, sub-environment and episode.
        state_key: namespace of the countdowns and held copies.
        seed: seeds the generator of the random phases; `None` uses torch's global one.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> # env = TransformedEnv(base_env, FrameDelay({("observation", "images", "agentview"): 4,
        >>> #                                            ("observation", "robot0_eef_pos"): 2}))
        >>> delay = FrameDelay({("observation", "robot0_eef_pos"): 2}, random_phase=True)
        >>> delay.periods
        {('observation', 'robot0_eef_pos'): 2}
    """

    def __init__(
        self,
        periods: Mapping[NestedKey, int],
        random_phase: bool = False,
        *,
        state_key: NestedKey = "frame_delay",
        seed: int | None = None,
    ) -> None:
        periods = {unravel_key(key): period for key, period in periods.items()}
        if not periods:
            raise ValueError("FrameDelay: periods is empty; give {observation key: period}.")
        for key, period in periods.items():
            if not isinstance(period, int) or period < 1:
                raise ValueError(f"FrameDelay: period of {key!r} must be an int >= 1, got {period!r}.")
        keys = list(periods)
        super().__init__(in_keys=keys, out_keys=keys, state_key=state_key, seed=seed, stream=False)
        self.periods = periods
        self.random_phase = random_phase
        self.countdown_key = (*self.state_key, "countdown")

    def _held_key(self, key: NestedKey) -> tuple[str, ...]:
        return (*self.state_key, *((key,) if isinstance(key, str) else key))

    def _period_tensor(self, device: torch.device | None) -> torch.Tensor:
        return torch.tensor(list(self.periods.values()), dtype=torch.int64, device=device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        periods = self._period_tensor(tensordict_reset.device).expand(*batch, -1)
        countdown = periods.clone()
        if self.random_phase:
            u = self._reset_uniform(tensordict, tensordict_reset, len(self.periods))
            countdown = periods - (u * periods).long()
        tensordict_reset.set(self.countdown_key, countdown)
        for key in self.in_keys:
            value = tensordict_reset.get(key, None)
            if value is None:
                raise KeyError(f"FrameDelay: {key!r} not found in the reset output.")
            tensordict_reset.set(self._held_key(key), value.clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        countdown = tensordict.get(self.countdown_key) - 1
        refresh = countdown <= 0
        for i, key in enumerate(self.in_keys):
            fresh = next_tensordict.get(key, None)
            if fresh is None:
                raise KeyError(f"FrameDelay: {key!r} not found in the step output.")
            held = tensordict.get(self._held_key(key))
            value = torch.where(expand_as_right(refresh[..., i], fresh), fresh, held)
            next_tensordict.set(key, value)
            next_tensordict.set(self._held_key(key), value.clone())
        periods = self._period_tensor(countdown.device)
        next_tensordict.set(self.countdown_key, torch.where(refresh, periods, countdown))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "FrameDelay holds observations across env steps; append it to an env, not to a replay buffer."
        )

    def _state_specs(self, observation_spec: Composite) -> dict:
        specs = {
            **super()._state_specs(observation_spec),
            self.countdown_key: int_spec(observation_spec, len(self.periods)),
        }
        for key in self.in_keys:
            if key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"FrameDelay: {key!r} is not an observation of the env "
                    f"(observations: {list(observation_spec.keys(True, True))})."
                )
            specs[self._held_key(key)] = observation_spec[key].clone()
        return specs

    def __repr__(self) -> str:
        return f"FrameDelay(periods={self.periods}, random_phase={self.random_phase})"
