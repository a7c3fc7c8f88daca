"""GAIL + PPO with a hybrid reward (Zhu et al. 2018, Sec. III-B, App. A-C): its config, its builder and its presets.

An online algorithm: batched envs are rolled out by the recurrent Gaussian policy, the
collected `[num_envs, K]` windows are rewarded with
`r = lam * r_gail + (1 - lam) * r_task` (Eq. 2), and per collected batch PPO updates the
policy and the value (50 updates), the discriminator learns to tell demonstration states
from the policy's (5 updates) and, for image policies, the auxiliary head regresses the
object positions (5 updates). The loop is [`train_online`][manipagents.trainers.online.train_online].

Presets: `gail_ppo/image/<task>` are App. A (pixels + proprioception, LSTM 100, Adam
lrs 1e-4 / 1e-3 / 1e-4 / 1e-4, K = 50); `gail_ppo/low_dim/<task>` are CPU-sized
low-dim variants (proprioception + object features) for Lift and Stack with staged
rewards. The study's variants are overrides: `algo.lam=0` (RL only), `algo.lam=1`
(GAIL only), `algo.curriculum=false`, `algo.value_input=observation`,
`algo.discriminator_keys=[...]` with the arm's keys (no mask).

>>> from manipagents.trainers import get_preset
>>> algo = get_preset("gail_ppo/image/lift").algo
>>> algo.lam, algo.window, algo.policy_lr, algo.value_lr, algo.ppo_updates, algo.discriminator_updates
(0.5, 50, 0.0001, 0.001, 50, 5)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule, PPOLoss

from manipagents.data.keys import feature_to_key

from ..builders import optimizer_group
from ..config import ConfigError, EvalConfig, TrainConfig, TrainingConfig
from ..parts import Algorithm, AlgorithmParts, DataSpec

__all__ = [
    "ALGORITHM",
    "ARM_KEYS",
    "GAILPPOConfig",
    "GAILPPOLosses",
    "build_gail_ppo",
    "gail_ppo_preset",
    "network_keys",
]

#: the arm's proprioception: what the object-centric discriminator masks out (App. C)
ARM_KEYS = ("observation.robot0_eef_pos", "observation.robot0_eef_quat", "observation.robot0_gripper_qpos")
PRIVILEGED_FEATURE = "observation.privileged_state"
_POLICY_KEYS = {
    "low_dim": (*ARM_KEYS, "observation.object"),
    "image": (*ARM_KEYS, "observation.images.agentview"),
}


@dataclass
class GAILPPOConfig:
    """GAIL + PPO with the hybrid reward (Zhu et al. 2018, Sec. III-B, App. A).

    The online trainer counts one epoch per collected batch of `num_envs * window`
    frames; it reads `train.batch_size` as the size of each demonstration batch of the
    discriminator, `train.train_split` / `train.filter_key` as the demonstration
    episodes, `train.checkpoint_every`, `train.num_threads` and `train.init_weights`,
    and `eval.*` as the offline trainer does (evaluation every `eval.every_epochs`
    collected batches, from the task's random initial states).

    Attributes:
        lam: weight of the GAIL reward in `r = lam * r_gail + (1 - lam) * r_task` (Eq. 2):
            0.5 in the paper, 0 is RL only, 1 GAIL only.
        reward: the task reward of the training envs (`"staged"`, App. C, or `"sparse"`).
        reward_clip: clip of `r_gail = -log(1 - D)` (10).
        curriculum: start training episodes from demonstration states (Sec. III-B2).
        curriculum_eps: probability of a random initial state instead (their epsilon).
        action_dropping: probability that the training envs drop each policy action and
            repeat the last executed one (App. B: 0.5, for fine-tuning a trained policy
            given by `train.init_weights`); 0 steps every action. Evaluation envs never drop.
        episode_length: fixed length of training episodes (App. C: Lift 100, Stack 500);
            None uses `eval.horizon` or the task's default.
        num_envs: environments stepped together by the collector.
        window: K, the steps per env of one collected batch: the K-step returns and the
            truncated backpropagation through time both run over `[num_envs, K]` windows.
        total_frames: env steps of the whole run (rounded up to whole batches).
        gamma: discount.
        estimator: `"td1"` (K-step returns, App. A) or `"gae"`.
        lmbda: GAE's lambda (`estimator="gae"` only).
        ppo_loss: `"klpen"` (adaptive KL penalty, distributed PPO) or `"clip"`.
        kl_target: the KL target of the penalty (`dtarg`); `beta` is doubled when a
            batch's KL exceeds `1.5 kl_target` and halved below `kl_target / 1.5`, once
            per collected batch.
        kl_beta: the initial penalty weight `beta`.
        clip_epsilon: the ratio clip of `ppo_loss="clip"`.
        normalize_advantage: standardise advantages within each batch.
        entropy_coeff: entropy bonus of the policy (0: none, as in the paper).
        ppo_updates: policy and value updates per collected batch (50).
        discriminator_updates: discriminator updates per collected batch (5).
        auxiliary_updates: auxiliary-head updates per collected batch (5).
        policy_lr / value_lr / discriminator_lr / auxiliary_lr: Adam learning rates
            (App. A: 1e-4, 1e-3, 1e-4, 1e-4).
        max_grad_norm: gradient-norm clipping of every network (None: none).
        lstm_hidden: LSTM units of the policy (100); None for a feed-forward policy.
        low_dim_dims: hidden sizes of the policy's low-dim MLP.
        init_log_std: initial `log(sigma)` of the Gaussian (App. A: -1).
        value_input: `"privileged"` (an MLP on the simulator's positions and velocities,
            Sec. III-B2) or `"observation"` (the policy's inputs, the ablation).
        value_dims: hidden sizes of the value MLP.
        input_scale_floor: floor of the per-feature std with which the policy's and the
            value's low-dim inputs are standardised (`(x - mu) / max(sigma, floor)`, `mu`
            and `sigma` from the demonstrations). The demonstrations' cube and gripper
            positions vary by 1-6 cm while an exploring arm moves tens of centimetres:
            with a 1 cm floor its inputs reach 20-50 and saturate the tanh layers
            (measured: the arm drifts away from the cube and never reaches it in 50,000
            frames); 0.1 keeps them within a few units.
        discriminator_scale_floor: the same floor for the discriminator's inputs (0.01).
        discriminator_keys: the feature names the discriminator reads: the object-centric
            mask (App. C: the task's object features, arm keys left out); add `ARM_KEYS`
            for the unmasked ablation.
        discriminator_actions: also feed the action to the discriminator (Fig. 5a: states
            alone work).
        discriminator_dims: the discriminator's MLP (App. A: 100, 64).
        discriminator_feature_dims: indices of the discriminator's concatenated input it
            reads (App. C's object-centric feature per task), none for all of it.
        gradient_penalty: weight of the discriminator's gradient penalty (0: none).
        discriminator_entropy: weight of the discriminator's entropy bonus (0: none), which
            keeps `D` from saturating on the policy's frames, where `r_gail` would vanish.
        discriminator_max_accuracy: skip a discriminator update while its accuracy on the
            batches it is given (the mean of its expert and policy accuracies) is at least
            this, so that `D` cannot run away from the policy (None: never skip, the paper).
        auxiliary: train the auxiliary object-position head (image policies only).
        auxiliary_target: the feature holding the object positions.
        auxiliary_dims: indices of the predicted coordinates in that feature.
    """

    lam: float = 0.5
    reward: Literal["staged", "sparse"] = "staged"
    reward_clip: float = 10.0
    curriculum: bool = True
    curriculum_eps: float = 0.1
    action_dropping: float = 0.0
    episode_length: int | None = None
    num_envs: int = 8
    window: int = 50
    total_frames: int = 1_000_000
    gamma: float = 0.99
    estimator: Literal["td1", "gae"] = "td1"
    lmbda: float = 0.95
    ppo_loss: Literal["klpen", "clip"] = "klpen"
    kl_target: float = 0.01
    kl_beta: float = 1.0
    clip_epsilon: float = 0.2
    normalize_advantage: bool = True
    entropy_coeff: float = 0.0
    ppo_updates: int = 50
    discriminator_updates: int = 5
    auxiliary_updates: int = 5
    policy_lr: float = 1e-4
    value_lr: float = 1e-3
    discriminator_lr: float = 1e-4
    auxiliary_lr: float = 1e-4
    max_grad_norm: float | None = None
    lstm_hidden: int | None = 100
    low_dim_dims: tuple[int, ...] = (100,)
    init_log_std: float = -1.0
    value_input: Literal["privileged", "observation"] = "privileged"
    value_dims: tuple[int, ...] = (64, 64)
    input_scale_floor: float = 0.1
    discriminator_scale_floor: float = 0.01
    discriminator_keys: tuple[str, ...] = ("observation.object",)
    discriminator_actions: bool = False
    discriminator_dims: tuple[int, ...] = (100, 64)
    discriminator_feature_dims: tuple[int, ...] | None = None
    gradient_penalty: float = 0.0
    discriminator_entropy: float = 0.0
    discriminator_max_accuracy: float | None = None
    auxiliary: bool = False
    auxiliary_target: str = "observation.object"
    auxiliary_dims: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self) -> None:
        for name in ("lam", "curriculum_eps"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                what = "the weight of the GAIL reward (Eq. 2)" if name == "lam" else "a probability"
                raise ConfigError(f"algo.{name} is {what} and must lie in [0, 1], got {value}")
        for name in ("num_envs", "window", "total_frames", "ppo_updates"):
            if getattr(self, name) < 1:
                raise ConfigError(f"algo.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("discriminator_updates", "auxiliary_updates", "gradient_penalty", "discriminator_entropy"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"algo.{name} must be non-negative, got {getattr(self, name)}")
        if not 0.0 <= self.action_dropping < 1.0:
            raise ConfigError(
                f"algo.action_dropping is the probability of dropping an action and must lie in [0, 1), "
                f"got {self.action_dropping}"
            )
        if self.episode_length is not None and self.episode_length < 1:
            raise ConfigError(f"algo.episode_length must be at least 1 or none, got {self.episode_length}")
        for name in ("input_scale_floor", "discriminator_scale_floor"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"algo.{name} must be positive, got {getattr(self, name)}")
        if self.discriminator_max_accuracy is not None and not 0.5 < self.discriminator_max_accuracy <= 1.0:
            raise ConfigError(
                f"algo.discriminator_max_accuracy must lie in (0.5, 1] or be none, got {self.discriminator_max_accuracy}"
            )
        if not self.discriminator_keys:
            raise ConfigError("algo.discriminator_keys is empty: name the object features the discriminator reads")

    @property
    def frames_per_batch(self) -> int:
        """Frames of one collected batch: `num_envs * window`."""
        return self.num_envs * self.window


def network_keys(config: TrainConfig) -> dict[str, tuple[str, ...]]:
    """The feature names each network reads: `"policy"`, `"value"` and `"discriminator"`
    (plus `"auxiliary"`, the auxiliary target, when it is on)."""
    algo: GAILPPOConfig = config.algo
    policy = tuple(config.observation.keys or _POLICY_KEYS[config.obs_mode])
    keys = {
        "policy": policy,
        "value": (PRIVILEGED_FEATURE,) if algo.value_input == "privileged" else policy,
        "discriminator": tuple(algo.discriminator_keys),
    }
    if algo.auxiliary:
        keys["auxiliary"] = (algo.auxiliary_target,)
    return keys


class GAILPPOLosses(LossModule):
    """The losses of GAIL + PPO in one module: PPO, the discriminator and the auxiliary head.

    Its state dict holds every network (policy, value, discriminator, auxiliary head)
    and the KL penalty's `beta`. `forward` takes `TensorDict(policy=windows,
    expert=demonstrations)` and returns every term: `loss_objective` (+ `loss_entropy`,
    policy optimiser), `loss_critic` (value optimiser), `loss_discriminator`
    (+ `loss_gradient_penalty`, `loss_entropy`, discriminator optimiser) and `loss_aux` (auxiliary
    optimiser); a training loop calls `ppo`, `discriminator_loss` and `auxiliary`
    separately, since each runs its own number of updates per batch.

    Args:
        ppo: the PPO loss over the policy and the value.
        discriminator_loss: the `GAILDiscriminatorLoss`.
        reward: the `HybridReward` that scores collected batches with the discriminator.
        auxiliary: the `AuxiliaryStateLoss`, or None.
    """

    def __init__(self, ppo: PPOLoss, discriminator_loss: LossModule, reward: Any, auxiliary: LossModule | None = None):
        super().__init__()
        self.ppo = ppo
        self.discriminator_loss = discriminator_loss
        self.reward = reward
        self.auxiliary = auxiliary

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [("policy", *_tuple(k)) for k in self.ppo.in_keys]
        return keys + list(self.discriminator_loss.in_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        windows = tensordict.get("policy")
        terms = {k: v.mean() for k, v in self.ppo(windows.copy()).items(True, True)}
        terms.update(self.discriminator_loss(tensordict).items())
        if self.auxiliary is not None:
            terms.update(self.auxiliary(windows).items())
        return TensorDict(terms, batch_size=[])


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _shapes(spec: DataSpec, names: tuple[str, ...], role: str) -> dict[NestedKey, tuple[int, ...]]:
    shapes = {}
    for name in names:
        key = feature_to_key(name)
        if key not in spec.obs_shapes:
            raise ConfigError(
                f"the {role} reads {name!r}, which the env does not emit; it emits "
                f"{sorted('.'.join(_tuple(k)) for k in spec.obs_shapes)}"
            )
        shapes[key] = tuple(spec.obs_shapes[key])
    return shapes


def _networks(config: TrainConfig, spec: DataSpec):
    from manipagents.modules import Discriminator, make_ppo_policy, make_privileged_value, make_state_value

    algo: GAILPPOConfig = config.algo
    keys = network_keys(config)
    policy = make_ppo_policy(
        _shapes(spec, keys["policy"], "policy"), spec.action_dim, lstm_hidden=algo.lstm_hidden,
        low_dim_dims=algo.low_dim_dims, init_log_std=algo.init_log_std, crop_size=config.observation.crop_size,
    )
    value_shapes = _shapes(spec, keys["value"], "value")
    if algo.value_input == "privileged":
        (dim,) = next(iter(value_shapes.values()))
        value = make_privileged_value(dim, hidden_dims=algo.value_dims)
    else:
        value = make_state_value(value_shapes, hidden_dims=algo.value_dims)
    discriminator = Discriminator(
        _shapes(spec, keys["discriminator"], "discriminator"),
        action_dim=spec.action_dim if algo.discriminator_actions else None,
        hidden_dims=algo.discriminator_dims,
        feature_dims=algo.discriminator_feature_dims,
    )
    return policy, value, discriminator


def _ppo(algo: GAILPPOConfig, policy, value) -> PPOLoss:
    from manipagents.losses import make_ppo_loss

    options: dict[str, Any] = {"normalize_advantage": algo.normalize_advantage}
    if algo.ppo_loss == "klpen":
        # beta is adapted once per collected batch by the trainer, not at every update
        options.update(dtarg=algo.kl_target, beta=algo.kl_beta, increment=1.0, decrement=1.0)
    else:
        options["clip_epsilon"] = algo.clip_epsilon
    return make_ppo_loss(
        policy, value, loss=algo.ppo_loss, estimator=algo.estimator, gamma=algo.gamma, lmbda=algo.lmbda,
        entropy_coeff=algo.entropy_coeff, **options,
    )


def build_gail_ppo(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """GAIL + PPO: recurrent policy, value, discriminator (and auxiliary head), one Adam each.

    `spec` describes the env's observations (every entry a network reads) and its action;
    `source` (the demonstrations) is not needed to build the networks (the online trainer
    standardises the discriminator's inputs with them, `Discriminator.standardize`).
    """
    from manipagents.losses import AuxiliaryStateLoss, GAILDiscriminatorLoss, HybridReward

    algo: GAILPPOConfig = config.algo
    policy, value, discriminator = _networks(config, spec)
    ppo = _ppo(algo, policy, value)
    auxiliary = None
    if algo.auxiliary:
        auxiliary = AuxiliaryStateLoss(policy, target_dims=algo.auxiliary_dims)
        auxiliary.set_keys(target=feature_to_key(algo.auxiliary_target))
    losses = GAILPPOLosses(
        ppo,
        GAILDiscriminatorLoss(discriminator, gradient_penalty_coeff=algo.gradient_penalty, entropy_coeff=algo.discriminator_entropy),
        HybridReward(discriminator, algo.lam, clip=algo.reward_clip),
        auxiliary,
    )
    clip = algo.max_grad_norm
    policy_terms = ("loss_objective", "loss_entropy") if algo.entropy_coeff else ("loss_objective",)
    disc_terms = tuple(key for key in losses.discriminator_loss.out_keys if key.startswith("loss_"))
    optimizers = [
        optimizer_group("policy", policy, algo.policy_lr, policy_terms, max_grad_norm=clip),
        optimizer_group("value", value, algo.value_lr, ("loss_critic",), max_grad_norm=clip),
        optimizer_group("discriminator", discriminator, algo.discriminator_lr, disc_terms, max_grad_norm=clip),
    ]
    if auxiliary is not None:
        # App. A: the auxiliary head sits on the policy's convolutional trunk and trains it too
        optimizers.append(optimizer_group("auxiliary", auxiliary, algo.auxiliary_lr, ("loss_aux",), max_grad_norm=clip))
    return AlgorithmParts(
        loss=losses,
        optimizers=optimizers,
        policy=policy,
        sample_kind="step",
        validation_keys=(),
        env_transforms=[policy.make_tensordict_primer()],
    )


# --------------------------------------------------------------------------- presets

#: App. C's fixed episode lengths
EPISODE_LENGTHS = {"Lift": 100, "Stack": 500}


def gail_ppo_preset(obs_mode: str, task: str) -> TrainConfig:
    """`gail_ppo/<obs_mode>/<task>`: App. A for `"image"`, a CPU-sized low-dim run for `"low_dim"`.

    Image (App. A): shallow convolutions + FC 128 on the agent-view camera and the
    proprioception, LSTM 100, std `exp(-1)`, auxiliary object-position head, Adam lrs
    1e-4 / 1e-3 / 1e-4 / 1e-4, K = 50, 50 / 5 / 5 updates per batch.

    Low-dim (CPU): proprioception + object features, LSTM 64, 8 envs, K = 25, 10 PPO
    updates per batch and 10x the App. A policy and discriminator learning rates, so
    that a few hundred thousand frames (a CPU afternoon) are enough for Lift's first
    stages; the discriminator reads the object features only (App. C).
    """
    length = EPISODE_LENGTHS[task]
    if obs_mode == "image":
        algo = GAILPPOConfig(episode_length=length, auxiliary=True, total_frames=50_000_000)
        if task == "Stack":
            algo.auxiliary_dims = (0, 1, 2, 7, 8, 9)  # the two cubes' positions
    else:
        algo = GAILPPOConfig(
            episode_length=length, num_envs=8, window=25, total_frames=400_000, lstm_hidden=64,
            low_dim_dims=(64,), ppo_updates=10, policy_lr=1e-3, discriminator_lr=1e-3,
        )
    return TrainConfig(
        algorithm="gail_ppo",
        env=task,
        obs_mode=obs_mode,
        train=TrainingConfig(batch_size=256, train_split=None, valid_split=None, validation_batches=0),
        eval=EvalConfig(every_epochs=20, rollouts=20, horizon=length, num_envs=10, deterministic=True),
        algo=algo,
    )


def _presets() -> dict[str, Any]:
    import functools

    return {
        f"gail_ppo/{obs_mode}/{task.lower()}": functools.partial(gail_ppo_preset, obs_mode, task)
        for obs_mode in ("image", "low_dim")
        for task in EPISODE_LENGTHS
    }


ALGORITHM = Algorithm("gail_ppo", GAILPPOConfig, build_gail_ppo, _presets(), online=True)
