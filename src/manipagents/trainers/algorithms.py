"""Algorithm registry: a name → a builder of the parts the offline trainer runs.

The trainer knows nothing about any particular algorithm. A builder receives the run's
config and what the networks must fit (observation shapes, action size, the dataset)
and returns :class:`AlgorithmParts`: the loss module, the optimisers and the ``loss_*``
terms each one owns, target-network updaters, what the replay buffer samples, the
rollout policy and the environment transforms the policy needs. Algorithms differ only
by these parts.

>>> sorted(algorithm_builders())  # doctest: +SKIP
['bc', 'bc_rnn', ...]
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule, SoftUpdate

from manipagents.data.errors import suggest

from .config import BCConfig, BCRNNConfig, ConfigError, TrainConfig, algorithm_config_class

__all__ = [
    "AlgorithmParts",
    "OptimizerGroup",
    "DataSpec",
    "register_algorithm",
    "build_algorithm",
    "algorithm_builders",
]


@dataclass
class OptimizerGroup:
    """One optimiser and the ``loss_*`` terms whose gradients it applies.

    Attributes:
        name: how the optimiser is named in logs and checkpoints.
        optimizer: the optimiser over this group's parameters.
        loss_keys: the loss terms back-propagated into this group's parameters (only
            into them: other parameters receive no gradient from these terms).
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
        obs_dtypes: observation key → dtype name as stored (``"uint8"`` images, ...).
        action_dim: size of the flat action.
    """

    obs_shapes: Mapping[NestedKey, tuple[int, ...]]
    obs_dtypes: Mapping[NestedKey, str]
    action_dim: int

    def to_dict(self) -> dict[str, Any]:
        """A checkpoint-friendly form (feature names instead of nested keys)."""
        from manipagents.data.keys import key_to_feature

        return {
            "observation": {
                key_to_feature(k): {"shape": list(s), "dtype": self.obs_dtypes[k]} for k, s in self.obs_shapes.items()
            },
            "action": {"shape": [self.action_dim], "dtype": "float32"},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DataSpec:
        from manipagents.data.keys import feature_to_key

        obs = data["observation"]
        return cls(
            obs_shapes={feature_to_key(n): tuple(v["shape"]) for n, v in obs.items()},
            obs_dtypes={feature_to_key(n): v["dtype"] for n, v in obs.items()},
            action_dim=int(data["action"]["shape"][0]),
        )


@dataclass
class AlgorithmParts:
    """Everything the offline trainer needs to train and evaluate one algorithm.

    Attributes:
        loss: the loss module; its state dict holds every network of the algorithm.
        optimizers: optimiser groups, each owning some ``loss_*`` terms.
        policy: the rollout policy (reads observations, writes ``"action"``).
        sample_kind: replay-buffer sample kind (``"step"``, ``"sequence"``, ``"transition"``,
            ``"subgoal"``).
        sampler_kwargs: extra arguments of :func:`~manipagents.data.make_replay_buffer`
            (``seq_len``, ``n_step``, ``gamma``, ``goal_horizon``, ...).
        sample_keys: dataset entries the loss reads (the sampler adds its bookkeeping).
        validation_keys: loss terms summed into the validation loss.
        updaters: target-network updaters stepped after every optimiser step.
        env_transforms: transforms the rollout environment needs for ``policy``
            (e.g. recurrent-state primers).
    """

    loss: LossModule
    optimizers: list[OptimizerGroup]
    policy: TensorDictModuleBase
    sample_kind: str
    sample_keys: list[NestedKey]
    sampler_kwargs: dict[str, Any] = field(default_factory=dict)
    validation_keys: tuple[str, ...] = ("loss_actor",)
    updaters: list[SoftUpdate] = field(default_factory=list)
    env_transforms: list[Transform] = field(default_factory=list)


Builder = Callable[[TrainConfig, DataSpec, Any], AlgorithmParts]
_BUILDERS: dict[str, Builder] = {}


def register_algorithm(name: str) -> Callable[[Builder], Builder]:
    """Decorator registering ``builder(config, spec, source) -> AlgorithmParts`` for ``name``.

    The algorithm's config dataclass must be registered first
    (:func:`~manipagents.trainers.config.register_algorithm_config`).
    """
    algorithm_config_class(name)

    def decorate(builder: Builder) -> Builder:
        _BUILDERS[name] = builder
        return builder

    return decorate


def algorithm_builders() -> dict[str, Builder]:
    """The registered builders by algorithm name."""
    return dict(_BUILDERS)


def build_algorithm(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """Build the parts of ``config.algorithm`` for data described by ``spec``.

    ``source`` is the dataset (for algorithms that need its statistics); it may be None
    when rebuilding a policy from a checkpoint.
    """
    try:
        builder = _BUILDERS[config.algorithm]
    except KeyError:
        raise ConfigError(
            f"no builder for algorithm {config.algorithm!r}{suggest(config.algorithm, _BUILDERS)}; "
            f"available: {sorted(_BUILDERS)}"
        ) from None
    return builder(config, spec, source)


# --------------------------------------------------------------------------- shared pieces


def encoder_kwargs(config: TrainConfig) -> dict[str, Any]:
    """Observation-encoder options of ``config.observation`` (robomimic App. D.1)."""
    obs = config.observation
    return {
        "image_core": obs.image_core,
        "image_feature_dim": obs.image_feature_dim,
        "num_keypoints": obs.num_keypoints,
        "learnable_temperature": obs.learnable_temperature,
        "crop_size": obs.crop_size,
    }


def adam(params: Sequence[torch.nn.Parameter] | Any, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """Adam as robomimic uses it (L2 regularisation as ``weight_decay``)."""
    return torch.optim.Adam(list(params), lr=lr, weight_decay=weight_decay)


def _bc_actor(config: TrainConfig, spec: DataSpec, rnn: Mapping[str, Any] | None):
    from manipagents.modules import make_actor

    algo = config.algo
    actor = algo.actor
    return make_actor(
        dict(spec.obs_shapes),
        spec.action_dim,
        head=actor.head,
        mlp_dims=tuple(actor.mlp_dims),
        rnn=rnn,
        num_modes=actor.num_modes,
        min_std=actor.min_std,
        low_noise_eval=actor.low_noise_eval,
        encoder_kwargs=encoder_kwargs(config),
    )


def _bc_loss_kwargs(algo: BCConfig) -> dict[str, Any]:
    if algo.actor.head != "deterministic":
        if algo.l1_weight or algo.cos_weight:
            raise ConfigError("algo.l1_weight / algo.cos_weight apply to algo.actor.head=deterministic only")
        return {}
    return {"loss_function": "l2", "l1_weight": algo.l1_weight, "cos_weight": algo.cos_weight}


@register_algorithm("bc")
def build_bc(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """BC / BC-GMM (robomimic App. C.1, Tables 6-7): single steps, one Adam on the actor."""
    from manipagents.losses import BCLoss

    algo: BCConfig = config.algo
    actor = _bc_actor(config, spec, rnn=None)
    loss = BCLoss(actor, **_bc_loss_kwargs(algo))
    return AlgorithmParts(
        loss=loss,
        optimizers=[OptimizerGroup("policy", adam(actor.parameters(), algo.lr, algo.weight_decay), ("loss_actor",), algo.max_grad_norm)],
        policy=actor,
        sample_kind="step",
        sample_keys=[*spec.obs_shapes, "action"],
    )


@register_algorithm("bc_rnn")
def build_bc_rnn(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """BC-RNN (robomimic App. C.1, Tables 8-9): ``seq_len`` windows through an LSTM/GRU;
    the rollout policy resets its hidden state every ``rnn.horizon`` steps."""
    from manipagents.losses import BCRNNLoss
    from manipagents.modules import RNNHorizonPolicy

    algo: BCRNNConfig = config.algo
    rnn = algo.rnn
    actor = _bc_actor(config, spec, rnn={"hidden_size": rnn.hidden_size, "num_layers": rnn.num_layers, "kind": rnn.kind})
    loss = BCRNNLoss(actor, count_padding=algo.count_padding, **_bc_loss_kwargs(algo))
    policy = RNNHorizonPolicy(actor, rnn_horizon=rnn.horizon)
    return AlgorithmParts(
        loss=loss,
        optimizers=[OptimizerGroup("policy", adam(actor.parameters(), algo.lr, algo.weight_decay), ("loss_actor",), algo.max_grad_norm)],
        policy=policy,
        sample_kind="sequence",
        sample_keys=[*spec.obs_shapes, "action"],
        sampler_kwargs={"seq_len": rnn.seq_len},
        env_transforms=[policy.make_tensordict_primer()],
    )
