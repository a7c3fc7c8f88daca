"""Randomness kept in the TensorDict: SplitMix64 streams and the shared transform base.

Every transform of this package that draws random numbers at each step stores one
64-bit stream state per sub-environment under `(*state_key, "rng")` (shape
`[*batch, 1]`, `int64`).
Drawing `n` numbers from a state `s` evaluates the SplitMix64 output function
(Steele, Lea & Flood, 2014) at `s + k·γ` for `k = 1..n` and returns the new
state `s + n·γ` (arithmetic modulo 2⁶⁴), so a step's random numbers are a pure
function of the TensorDict: nothing is hidden in the Python object, every
sub-environment has its own stream, and a batched env (`SerialEnv`,
`ParallelEnv`) behaves exactly like its sub-environments run one by one.

A fresh stream state (and any other reset-time randomness, such as
[`FrameDelay`][manipagents.envs.transforms.FrameDelay]'s phases) is drawn for each
sub-environment at every reset, from the
transform's own `torch.Generator` once `RandomTransform.set_seed` (or the
`seed` argument) was used, else from torch's global generator. `ParallelEnv`
seeds each worker's global generator in `env.set_seed(seed)`, so transforms that
live inside the workers are seeded through the env's seed; in the main process
(single envs, `SerialEnv`, transforms on top of a batched env) the global
generator is the one seeded by `torch.manual_seed`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["RandomTransform", "int_spec", "reset_mask", "splitmix64", "uniform"]

_MASK64 = (1 << 64) - 1


def _signed(value: int) -> int:
    """Map an unsigned 64-bit integer onto torch's signed `int64` range."""
    value &= _MASK64
    return value - (1 << 64) if value >= 1 << 63 else value


_GAMMA = _signed(0x9E3779B97F4A7C15)
_MUL1 = _signed(0xBF58476D1CE4E5B9)
_MUL2 = _signed(0x94D049BB133111EB)


def _shift_right(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical (unsigned) right shift of an `int64` tensor."""
    return (x >> bits) & ((1 << (64 - bits)) - 1)


def splitmix64(counters: torch.Tensor) -> torch.Tensor:
    """SplitMix64 output function `z ↦ mix(z)` on `int64` tensors (wrapping arithmetic)."""
    z = (counters ^ _shift_right(counters, 30)) * _MUL1
    z = (z ^ _shift_right(z, 27)) * _MUL2
    return z ^ _shift_right(z, 31)


def uniform(state: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw `n` uniforms in `[0, 1)` per stream.

    Args:
        state: stream states, `int64` of shape `[*batch, 1]`.
        n: how many numbers each stream yields.

    Returns:
        `(u, new_state)` with `u` float64 of shape `[*batch, n]` (53 random bits
        each) and `new_state` the advanced states, shaped like `state`.
    """
    steps = torch.arange(1, n + 1, dtype=torch.int64, device=state.device) * _GAMMA
    bits = _shift_right(splitmix64(state + steps), 11)
    return bits.to(torch.float64) * 2.0**-53, state + _signed(n * _GAMMA)


class RandomTransform(Transform):
    """Base of the randomised transforms: a seed source and a per-sub-env stream in the TensorDict.

    Subclasses keep their state in the TensorDict under the `state_key` namespace
    and declare it in the observation spec (`_state_specs`), so it travels with
    `step_mdp`, batched envs and collectors, and `check_env_specs` sees it.

    Args:
        in_keys, out_keys: as in `Transform`.
        state_key: namespace of this transform's state entries; two instances on one
            env need different namespaces.
        seed: seeds the transform's own generator (see `set_seed`); `None`
            draws reset seeds from torch's global generator.
        stream: whether the transform keeps a per-step stream under `(*state_key, "rng")`.
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        state_key: NestedKey,
        seed: int | None = None,
        stream: bool = True,
    ) -> None:
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.stream = stream
        state_key = unravel_key(state_key)
        self.state_key = (state_key,) if isinstance(state_key, str) else state_key
        self.rng_key = (*self.state_key, "rng")
        self._generator: torch.Generator | None = None
        if seed is not None:
            self.set_seed(seed)

    def set_seed(self, seed: int) -> None:
        """Seed the generator that draws each sub-environment's stream state at reset.

        A transform shipped to several `ParallelEnv` workers carries its generator
        with it: seed each copy differently (or leave it unseeded and rely on
        `ParallelEnv.set_seed`, which seeds every worker's global generator).
        """
        self._generator = torch.Generator().manual_seed(int(seed))

    def _draw_seeds(self, n: int, device: torch.device | None) -> torch.Tensor:
        """`n` stream states, `int64 [n, 1]`, from the seed source."""
        seeds = torch.randint(-(2**63), 2**63 - 1, (n, 1), generator=self._generator, dtype=torch.int64)
        return seeds.to(device)

    def _draw_uniform(self, shape: Sequence[int], device: torch.device | None) -> torch.Tensor:
        """Float64 uniforms in `[0, 1)` from the seed source (replay-buffer randomness)."""
        values = torch.rand(tuple(shape), generator=self._generator, dtype=torch.float64)
        return values.to(device)

    def _fresh_streams(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> torch.Tensor:
        """New `int64 [*batch, 1]` stream states for the sub-envs being reset (zeros elsewhere)."""
        batch = tensordict_reset.batch_size
        mask = reset_mask(tensordict, batch)
        states = torch.zeros((*batch, 1), dtype=torch.int64, device=tensordict_reset.device)
        states[mask] = self._draw_seeds(int(mask.sum()), states.device)
        return states

    def _reset_uniform(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase, n: int
    ) -> torch.Tensor:
        """`float64 [*batch, n]` uniforms for the sub-envs being reset (zeros elsewhere).

        Only the sub-environments flagged by `"_reset"` consume the seed source;
        TorchRL keeps the previous entries of the others when it merges a partial reset.
        """
        batch = tensordict_reset.batch_size
        mask = reset_mask(tensordict, batch)
        u = torch.zeros((*batch, n), dtype=torch.float64, device=tensordict_reset.device)
        u[mask] = self._draw_uniform((int(mask.sum()), n), u.device)
        return u

    def _state_specs(self, observation_spec: Composite) -> dict[NestedKey, Unbounded]:
        """Specs of the state entries, keyed by their full key (subclasses extend it)."""
        return {self.rng_key: int_spec(observation_spec, 1)} if self.stream else {}

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, spec in self._state_specs(observation_spec).items():
            if key in observation_spec.keys(True, True):
                raise ValueError(
                    f"{type(self).__name__}: state entry {key!r} is already produced by the env; "
                    f"give this transform another state_key (got {self.state_key!r})."
                )
            observation_spec[key] = spec
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, state_key={self.state_key})"


def reset_mask(tensordict: TensorDictBase, batch_size: torch.Size) -> torch.Tensor:
    """Boolean `[*batch]` mask of the sub-envs being reset (all when no `"_reset"` entry)."""
    reset = tensordict.get("_reset", None)
    if reset is None:
        return torch.ones(batch_size, dtype=torch.bool, device=tensordict.device)
    return reset.reshape(*batch_size, -1).any(-1)


def int_spec(observation_spec: Composite, size: int) -> Unbounded:
    """`int64` spec of shape `[*batch, size]` on the spec's device."""
    return Unbounded(shape=(*observation_spec.shape, size), dtype=torch.int64, device=observation_spec.device)
