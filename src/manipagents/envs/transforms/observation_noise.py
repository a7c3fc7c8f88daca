"""Sensor noise on observations (Zhu et al. 2018, App. B)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite

from manipagents.envs.transforms._random import RandomTransform, uniform

__all__ = ["ObservationNoise"]


class ObservationNoise(RandomTransform):
    """Add Gaussian noise to low-dimensional observations and integer noise to pixels.

    Zhu et al. (2018), App. B: proprioceptive features get `x + ε`,
    `ε ~ N(0, std²)` with `std = 0.01`; every pixel channel of a uint8 image
    gets `clip(x + k, 0, 255)` with `k ~ U{-pixel_noise..pixel_noise}` (`±5`),
    independently per element, per sub-environment and per step (reset
    observations included). Gaussian samples use the Box-Muller transform of the
    TensorDict stream (see [`manipagents.envs.transforms._random`][manipagents.envs.transforms._random]). Used as a
    replay-buffer transform (`forward`), the noise is drawn from the transform's
    generator instead. It has no evaluation switch: leave it out of evaluation envs
    that should see clean observations.

    Args:
        gaussian_keys: floating-point observation keys that get Gaussian noise.
        std: standard deviation of the Gaussian noise.
        pixel_keys: uint8 image keys that get integer noise.
        pixel_noise: half-width `k` of the integer noise `U{-k..k}`.
        state_key: namespace of the stream state in the TensorDict.
        seed: seeds the transform's generator; `None` uses torch's global one.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noise = ObservationNoise([("observation", "robot0_eef_pos")], std=0.01, seed=0)
        >>> td = TensorDict({("observation", "robot0_eef_pos"): torch.zeros(1000, 3)}, batch_size=[1000])
        >>> round(noise(td)["observation", "robot0_eef_pos"].std().item(), 2)
        0.01
    """

    def __init__(
        self,
        gaussian_keys: Sequence[NestedKey] = (),
        std: float = 0.01,
        pixel_keys: Sequence[NestedKey] = (),
        pixel_noise: int = 5,
        *,
        state_key: NestedKey = "observation_noise",
        seed: int | None = None,
    ) -> None:
        self.gaussian_keys = [unravel_key(key) for key in gaussian_keys]
        self.pixel_keys = [unravel_key(key) for key in pixel_keys]
        keys = self.gaussian_keys + self.pixel_keys
        if not keys:
            raise ValueError("ObservationNoise: give at least one of gaussian_keys or pixel_keys.")
        if len(set(keys)) != len(keys):
            raise ValueError(f"ObservationNoise: a key appears twice in {keys}.")
        if std < 0 or pixel_noise < 0:
            raise ValueError(
                f"ObservationNoise: std and pixel_noise must be >= 0, got {std} and {pixel_noise}."
            )
        super().__init__(in_keys=keys, out_keys=keys, state_key=state_key, seed=seed)
        self.std = float(std)
        self.pixel_noise = int(pixel_noise)

    def _perturb(self, key: NestedKey, value: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Noisy `value`; `u` holds uniforms shaped `value` (pixels) or `[2, *value.shape]`."""
        if key in self.pixel_keys:
            if value.dtype != torch.uint8:
                raise TypeError(f"ObservationNoise: pixel key {key!r} must be uint8, got {value.dtype}.")
            k = self.pixel_noise
            offsets = (u * (2 * k + 1)).long() - k
            return (value.long() + offsets).clamp_(0, 255).to(torch.uint8)
        if not value.is_floating_point():
            raise TypeError(
                f"ObservationNoise: Gaussian key {key!r} must be floating point, got {value.dtype}."
            )
        radius = torch.sqrt(-2.0 * torch.log1p(-u[0]))
        normal = radius * torch.cos(2.0 * math.pi * u[1])
        return value + (self.std * normal).to(value.dtype)

    def _draws_per_element(self, key: NestedKey) -> int:
        return 1 if key in self.pixel_keys else 2

    def _values(self, tensordict: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        values = {}
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"ObservationNoise: {key!r} not found in {list(tensordict.keys(True, True))}.")
            values[key] = value
        return values

    def _perturb_from_stream(self, state: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """Add noise to `tensordict` from the streams; returns the advanced states."""
        batch = tensordict.batch_size
        for key, value in self._values(tensordict).items():
            event = value.shape[len(batch) :]
            draws = self._draws_per_element(key)
            u, state = uniform(state, draws * event.numel())
            u = u.reshape(*batch, draws, *event).movedim(len(batch), 0)
            tensordict.set(key, self._perturb(key, value, u if draws == 2 else u[0]))
        return state

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        state = self._fresh_streams(tensordict, tensordict_reset)
        tensordict_reset.set(self.rng_key, self._perturb_from_stream(state, tensordict_reset))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.rng_key)
        next_tensordict.set(self.rng_key, self._perturb_from_stream(state, next_tensordict))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Add noise to a batch outside an env (e.g. replay-buffer samples).

        Returns a shallow copy: the input (possibly a view of a replay buffer's storage)
        keeps its clean values.
        """
        tensordict = tensordict.clone(recurse=False)
        for key, value in self._values(tensordict).items():
            draws = self._draws_per_element(key)
            u = self._draw_uniform((draws, *value.shape), value.device)
            tensordict.set(key, self._perturb(key, value, u if draws == 2 else u[0]))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"ObservationNoise: {key!r} is not an observation of the env "
                    f"(observations: {list(observation_spec.keys(True, True))})."
                )
        return super().transform_observation_spec(observation_spec)

    def __repr__(self) -> str:
        return (
            f"ObservationNoise(gaussian_keys={self.gaussian_keys}, std={self.std}, "
            f"pixel_keys={self.pixel_keys}, pixel_noise={self.pixel_noise})"
        )
