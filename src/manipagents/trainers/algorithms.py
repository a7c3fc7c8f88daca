"""Algorithm registry: a name → a builder of the parts the offline trainer runs.

The trainer knows nothing about any particular algorithm. A builder receives the run's
config and what the networks must fit (observation shapes, action size, the dataset)
and returns :class:`AlgorithmParts`: the loss module, the optimisers and the ``loss_*``
terms each one owns, target-network updaters, what the replay buffer samples, the
rollout policy and the environment transforms the policy needs. Algorithms differ only
by these parts.

>>> {"bc", "bc_rnn", "bcq", "cql"} <= set(algorithm_builders())
True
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

from .config import BCConfig, BCQConfig, BCRNNConfig, CQLConfig, ConfigError, TrainConfig, algorithm_config_class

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
        "image_pool": obs.image_pool,
    }


def adam(params: Sequence[torch.nn.Parameter] | Any, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """Adam as robomimic uses it (L2 regularisation as ``weight_decay``).

    The fused implementation updates each parameter in one pass over memory (the
    update is the same up to float rounding, ~1e-9); it is several times faster than
    the per-tensor loop on CPU, where Adam is memory-bound.
    """
    return torch.optim.Adam(list(params), lr=lr, weight_decay=weight_decay, fused=True)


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


def _transition_keys(spec: DataSpec, source: Any) -> tuple[list[NestedKey], str]:
    """Entries a transition batch needs, and the flag that cuts the bootstrap.

    Next observations stored in the dataset are read as is (the others are gathered
    from the next frame by the sampler); ``("next", "terminated")`` cuts the bootstrap
    when the dataset has it, else ``("next", "done")`` (robomimic's ``dones``).
    """
    present = set(source.as_tensordict().keys(True, True)) if source is not None else set()
    keys: list[NestedKey] = [*spec.obs_shapes, "action", ("next", "reward"), ("next", "done")]
    keys += [("next", *_as_tuple(k)) for k in spec.obs_shapes if ("next", *_as_tuple(k)) in present]
    if ("next", "terminated") in present:
        keys.append(("next", "terminated"))
        return keys, "terminated"
    return keys, "done"


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _params(params: Any) -> list[torch.nn.Parameter]:
    """The trainable entries of a loss's ``TensorDictParams`` (its buffers left out)."""
    return [p for p in params.values(True, True) if isinstance(p, torch.nn.Parameter)]


@register_algorithm("bcq")
def build_bcq(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """BCQ (robomimic App. C.2, Tables 10-11): VAE (or GMM) action sampler, critic
    ensemble, optional perturbation actor; argmax-Q over sampled actions at rollout."""
    from manipagents.losses import BCQLoss
    from manipagents.modules import make_actor
    from manipagents.modules.critics import ArgmaxQPolicy, PerturbationActor, PolicySampler, make_qvalue_ensemble
    from manipagents.modules.vae import VAE

    algo: BCQConfig = config.algo
    shapes, enc = dict(spec.obs_shapes), encoder_kwargs(config)
    if algo.action_sampler == "vae":
        sampler = VAE(
            spec.action_dim,
            shapes,
            latent_dim=algo.vae_latent_dim,
            encoder_dims=algo.vae_dims,
            decoder_dims=algo.vae_dims,
            prior=algo.vae_prior,
            prior_dims=algo.vae_dims,
            output_squash="tanh",
            **enc,
        )
    else:
        sampler = PolicySampler(
            make_actor(shapes, spec.action_dim, head="gmm", mlp_dims=algo.vae_dims, num_modes=algo.gmm_num_modes, encoder_kwargs=enc)
        )
    critic = make_qvalue_ensemble(shapes, spec.action_dim, num_critics=algo.num_critics, hidden_dims=algo.critic_dims, **enc)
    actor = (
        PerturbationActor(shapes, spec.action_dim, algo.actor_dims, scale=algo.perturbation_scale, **enc)
        if algo.perturbation
        else None
    )
    loss = BCQLoss(
        sampler,
        critic,
        actor,
        kl_weight=algo.vae_kl_weight,
        ensemble_weight=algo.ensemble_weight,
        num_action_samples=algo.num_action_samples,
        gamma=algo.gamma,
        infinite_horizon=algo.infinite_horizon,
    )
    keys, terminated = _transition_keys(spec, source)
    loss.set_keys(terminated=terminated)
    clip = algo.max_grad_norm
    optimizers = [
        OptimizerGroup("action_sampler", adam(_params(loss.action_sampler_params), algo.action_sampler_lr), ("loss_action_sampler",), clip),
        OptimizerGroup("critic", adam(_params(loss.qvalue_network_params), algo.critic_lr), ("loss_qvalue",), clip),
    ]
    if actor is not None:
        optimizers.append(OptimizerGroup("actor", adam(_params(loss.actor_network_params), algo.actor_lr), ("loss_actor",), clip))
    return AlgorithmParts(
        loss=loss,
        optimizers=optimizers,
        policy=ArgmaxQPolicy(
            sampler, critic, actor if algo.rollout_perturbation else None, num_samples=algo.num_eval_action_samples
        ),
        sample_kind="transition",
        sample_keys=keys,
        sampler_kwargs={"n_step": algo.n_step, "gamma": algo.gamma},
        validation_keys=("loss_action_sampler", "loss_qvalue"),
        updaters=[SoftUpdate(loss, tau=algo.tau)],
    )


@register_algorithm("cql")
def build_cql(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """CQL-Lagrange (robomimic App. C.3, Tables 14-15): tanh-Gaussian actor, critic
    ensemble, automatic entropy weight and Lagrange multiplier; the actor's mean at rollout."""
    from manipagents.losses import CQLLoss, CQLPolicy, make_tanh_gaussian_actor
    from manipagents.modules.critics import make_qvalue_ensemble

    algo: CQLConfig = config.algo
    shapes, enc = dict(spec.obs_shapes), encoder_kwargs(config)
    actor = make_tanh_gaussian_actor(shapes, spec.action_dim, algo.actor_dims, **enc)
    critic = make_qvalue_ensemble(shapes, spec.action_dim, num_critics=algo.num_critics, hidden_dims=algo.critic_dims, **enc)
    loss = CQLLoss(
        actor,
        critic,
        gamma=algo.gamma,
        num_random=algo.num_random,
        target_entropy="auto" if algo.target_entropy is None else algo.target_entropy,
        lagrange_threshold=algo.lagrange_threshold,
        cql_weight=algo.cql_weight,
        deterministic_backup=algo.deterministic_backup,
        bc_start_steps=algo.bc_start_steps,
        infinite_horizon=algo.infinite_horizon,
    )
    keys, terminated = _transition_keys(spec, source)
    loss.set_keys(terminated=terminated)
    clip = algo.max_grad_norm
    optimizers = [
        OptimizerGroup("actor", adam(_params(loss.actor_network_params), algo.actor_lr), ("loss_actor",), clip),
        OptimizerGroup("critic", adam(_params(loss.qvalue_network_params), algo.critic_lr), ("loss_qvalue",), clip),
        OptimizerGroup("alpha", adam([loss.log_alpha], algo.actor_lr), ("loss_alpha",)),
    ]
    if algo.lagrange_threshold is not None:
        optimizers.append(OptimizerGroup("alpha_prime", adam([loss.log_alpha_prime], algo.critic_lr), ("loss_alpha_prime",)))
    return AlgorithmParts(
        loss=loss,
        optimizers=optimizers,
        policy=CQLPolicy(actor),
        sample_kind="transition",
        sample_keys=keys,
        sampler_kwargs={"n_step": algo.n_step, "gamma": algo.gamma},
        validation_keys=("loss_qvalue",),
        updaters=[SoftUpdate(loss, tau=algo.tau)],
    )
