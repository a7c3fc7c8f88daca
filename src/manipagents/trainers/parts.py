"""What an algorithm hands the training loops: its parts, its optimiser groups, and its registry entry.

The loops know nothing about any particular algorithm. A builder receives the run's
config, what the networks must fit (`DataSpec`: observation shapes, action size) and
the dataset when there is one, and returns `AlgorithmParts`: the loss module, the
optimisers and the `loss_*` terms each one owns, target-network updaters, how the
replay buffer samples, the rollout policy and the environment transforms the policy
needs. An `Algorithm` bundles a builder with its config dataclass and its presets; the
registry in `manipagents.trainers.algorithms` lists them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule, SoftUpdate

from manipagents.data.keys import feature_to_key, key_to_feature, key_tuple

if TYPE_CHECKING:
    from .config import TrainConfig

__all__ = ["Algorithm", "AlgorithmParts", "Builder", "DataSpec", "OptimizerGroup"]


@dataclass
class OptimizerGroup:
    """One optimiser and the `loss_*` terms whose gradients it applies.

    Attributes:
        name: how the optimiser is named in logs and checkpoints.
        optimizer: the optimiser over this group's parameters.
        loss_keys: the loss terms that train this group's parameters. The loss must keep
            them off every other group's parameters (cross-network terms read detached or
            target parameters): the offline trainer back-propagates the sum of all groups'
            terms in one pass, as `DistributedDataParallel` needs, and checks on its first
            step that no term leaks into another group.
        max_grad_norm: clip the group's gradient norm to this value (None: no clipping).
    """

    name: str
    optimizer: torch.optim.Optimizer
    loss_keys: tuple[str, ...]
    max_grad_norm: float | None = None

    @property
    def parameters(self) -> list[torch.nn.Parameter]:
        return [p for group in self.optimizer.param_groups for p in group["params"]]


@dataclass(frozen=True)
class DataSpec:
    """What the networks are built for.

    Attributes:
        obs_shapes: observation key → per-frame shape (images HWC).
        obs_dtypes: observation key → dtype name as stored (`"uint8"` images, ...).
        action_dim: size of the flat action.
    """

    obs_shapes: Mapping[NestedKey, tuple[int, ...]]
    obs_dtypes: Mapping[NestedKey, str]
    action_dim: int

    def to_dict(self) -> dict[str, Any]:
        """A checkpoint-friendly form (feature names instead of nested keys)."""
        return {
            "observation": {
                key_to_feature(k): {"shape": list(s), "dtype": self.obs_dtypes[k]} for k, s in self.obs_shapes.items()
            },
            "action": {"shape": [self.action_dim], "dtype": "float32"},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DataSpec:
        obs = data["observation"]
        return cls(
            obs_shapes={feature_to_key(n): tuple(v["shape"]) for n, v in obs.items()},
            obs_dtypes={feature_to_key(n): v["dtype"] for n, v in obs.items()},
            action_dim=int(data["action"]["shape"][0]),
        )


@dataclass
class AlgorithmParts:
    """Everything a training loop needs to train and evaluate one algorithm.

    Attributes:
        loss: the loss module; its state dict holds every network of the algorithm, and
            its `in_keys` name the batch entries it reads.
        optimizers: optimiser groups, each owning some `loss_*` terms.
        policy: the rollout policy (reads observations, writes `"action"`).
        sample_kind: replay-buffer sample kind (`"step"`, `"sequence"`, `"transition"`,
            `"subgoal"`); None for an algorithm that samples no dataset.
        sampler_kwargs: extra arguments of [`make_replay_buffer`][manipagents.data.make_replay_buffer]
            (`seq_len`, `n_step`, `gamma`, `goal_horizon`, ...).
        validation_keys: loss terms summed into the validation loss.
        updaters: target-network updaters stepped after every optimiser step.
        env_transforms: transforms the rollout environment needs for `policy`
            (e.g. recurrent-state primers).
    """

    loss: LossModule
    optimizers: list[OptimizerGroup]
    policy: TensorDictModuleBase
    sample_kind: str | None = None
    sampler_kwargs: dict[str, Any] = field(default_factory=dict)
    validation_keys: tuple[str, ...] = ("loss_actor",)
    updaters: list[SoftUpdate] = field(default_factory=list)
    env_transforms: list[Transform] = field(default_factory=list)

    def sample_keys(self, source: Any) -> list[NestedKey]:
        """The dataset entries the replay buffer reads: the loss's `in_keys` that `source` stores.

        The sampler writes the others (window masks, subgoals, next observations it
        gathers from the next frame, n-step discounts) and keeps its own bookkeeping.
        """
        stored = {key_tuple(key) for key in source.as_tensordict().keys(True, True)}
        return [key for key in self.loss.in_keys if key_tuple(key) in stored]


Builder = Callable[["TrainConfig", DataSpec, Any], AlgorithmParts]


@dataclass(frozen=True)
class Algorithm:
    """One entry of the algorithm registry.

    Attributes:
        name: the `algorithm` value of a `TrainConfig` (`"bc"`, `"iris"`, ...).
        config: the dataclass of `TrainConfig.algo` for this algorithm.
        build: `build(config, spec, source) -> AlgorithmParts`; `source` is the dataset,
            or None when a checkpoint's policy is rebuilt without it (an algorithm that
            learns from an environment gets its `spec` from the env's specs instead).
        presets: preset name → function returning a fresh `TrainConfig`.
        online: whether it learns from environment interaction (the online trainer,
            `train_online`) rather than from a dataset alone (`train`).
    """

    name: str
    config: type
    build: Builder
    presets: Mapping[str, Callable[[], TrainConfig]] = field(default_factory=dict)
    online: bool = False
