"""Recurrent Gaussian policy and state-value networks for PPO (Zhu et al. 2018, Sec. III-B2, App. A).

The policy of App. A: each camera image goes through the two-layer convolutional trunk
(16 filters 8x8 stride 4, 32 filters 4x4 stride 2) and a fully connected layer of 128
units; the proprioceptive (and, in the low-dim variant, object) features go through a
small MLP; both are concatenated and fed to an LSTM of 100 units whose output gives a
diagonal Gaussian over the actions,

`a ~ N(mu, diag(sigma^2))`, `mu = tanh(W h_t + b)`, `sigma = exp(log_sigma)`,

with a learnt state-independent `log_sigma` initialised to `-1` (initial standard
deviation `exp(-1)`). All nonlinearities are tanh.

Bounded actions. The Gaussian is not squashed: sampled actions can leave `[-1, 1]`
and the environment clips what it executes (our tasks clip every action), while the
log-probability is that of the sampled, unclipped action, so PPO's likelihood ratio is
exact. The mean is kept inside the action range by the tanh, so the mean never drifts
where clipping would hide its effect on the reward. A `TanhNormal` would keep samples
inside the range too, but it has no closed-form KL divergence, which the adaptive KL
penalty of distributed PPO (the paper's optimiser) would then have to estimate by
sampling.

The value (Sec. III-B2, "learning value functions from states") is a separate small
MLP on the simulator's privileged state `("observation", "privileged_state")` (object
and arm positions and velocities), which the policy never reads; for the ablation
"value from pixels" the same builder takes the policy's observation keys instead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    InteractionType,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, IndependentNormal, ValueOperator

from manipagents.modules.encoders import ObservationEncoder
from manipagents.modules.policies import StochasticActor
from manipagents.modules.recurrent import RecurrentCore

__all__ = [
    "IMAGE_FEATURES_KEY",
    "PRIVILEGED_STATE_KEY",
    "EncodedMLP",
    "GaussianPolicyHead",
    "make_ppo_policy",
    "make_privileged_value",
    "make_state_value",
    "standardize_inputs",
]

PRIVILEGED_STATE_KEY: tuple[str, str] = ("observation", "privileged_state")
IMAGE_FEATURES_KEY = "image_features"
_VISUAL_ENCODER = {"image_core": "shallow_conv", "image_feature_dim": 128}


def _tanh_mlp(in_features: int, out_features: int, hidden_dims: Sequence[int], *, last_tanh: bool) -> nn.Module:
    """Tanh MLP (App. A: "the networks use tanh nonlinearities"); tanh after the output layer if `last_tanh`."""
    mlp = MLP(in_features=in_features, out_features=out_features, num_cells=list(hidden_dims), activation_class=nn.Tanh)
    return nn.Sequential(mlp, nn.Tanh()) if last_tanh else mlp


class EncodedMLP(nn.Module):
    """`ObservationEncoder` followed by a tanh MLP on standardised features: `MLP((encoder(obs) - mu) / sigma)`.

    `mu` and `sigma` are buffers (saved with the weights), the identity until
    `standardize` sets them from samples, e.g. the demonstrations: positions vary by
    centimetres, and raw they barely move a tanh MLP at its default initialisation
    (standard PPO practice normalises the observations).

    Args:
        encoder: flattens and concatenates the observations (and encodes images).
        out_features: output size.
        hidden_dims: hidden layer sizes of the MLP.
        last_tanh: apply tanh to the output too (features), or not (a value).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = EncodedMLP(ObservationEncoder({"x": (2,)}), 1, (4,), last_tanh=False)
        >>> net.standardize(TensorDict(x=torch.tensor([[1.0, 10.0], [3.0, 30.0]]), batch_size=[2]))
        >>> net.input_loc.tolist(), net.input_scale.tolist()
        ([2.0, 20.0], [1.4142135381698608, 14.142135620117188])
    """

    def __init__(
        self, encoder: ObservationEncoder, out_features: int, hidden_dims: Sequence[int], *, last_tanh: bool
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.mlp = _tanh_mlp(encoder.out_dim, out_features, hidden_dims, last_tanh=last_tanh)
        self.out_features = out_features
        self.register_buffer("input_loc", torch.zeros(encoder.out_dim))
        self.register_buffer("input_scale", torch.ones(encoder.out_dim))

    @property
    def reads_images(self) -> bool:
        """Whether the encoder has an image trunk (whose learnt features are not standardised)."""
        return bool(self.encoder.image_keys)

    @torch.no_grad()
    def standardize(self, samples: TensorDictBase, *, min_scale: float = 1e-2) -> None:
        """`mu = mean(x)`, `sigma = max(std(x), min_scale)` of the encoded low-dim features of `samples`.

        The floor keeps near-constant features (a resting cube's tilt) from turning
        numerical noise into large inputs.

        Raises:
            ValueError: the encoder reads images, or `samples` has fewer than 2 entries.
            KeyError: `samples` lacks an entry the encoder reads (named).
        """
        if self.reads_images:
            raise ValueError("standardize needs a low-dim encoder; this one reads images (their features are learnt)")
        missing = [key for key in self.encoder.in_keys if key not in samples.keys(True, True)]
        if missing:
            raise KeyError(f"cannot standardise the inputs: the samples lack {missing}")
        flat = samples.select(*self.encoder.in_keys).reshape(-1)
        if flat.numel() < 2:
            raise ValueError(f"standardising needs at least 2 samples, got {flat.numel()}")
        x = self.encoder(*(flat.get(key) for key in self.encoder.in_keys))
        self.input_loc.copy_(x.mean(0))
        self.input_scale.copy_(x.std(0).clamp_min(min_scale))

    def forward(self, *obs: torch.Tensor) -> torch.Tensor:
        return self.mlp((self.encoder(*obs) - self.input_loc) / self.input_scale)


def standardize_inputs(network: nn.Module, samples: TensorDictBase, *, min_scale: float = 1e-2) -> int:
    """Standardise every low-dim `EncodedMLP` inside `network` (a policy or a value) with `samples`.

    Returns the number of standardised MLPs (image trunks are left as they are).
    """
    mlps = [m for m in network.modules() if isinstance(m, EncodedMLP) and not m.reads_images]
    for mlp in mlps:
        mlp.standardize(samples, min_scale=min_scale)
    return len(mlps)


class _Concat(nn.Module):
    def forward(self, *features: torch.Tensor) -> torch.Tensor:
        return torch.cat(features, dim=-1)


class GaussianPolicyHead(nn.Module):
    """`h → (mu, sigma)` with `mu = tanh(W h + b)` and a state-independent `sigma = exp(log_sigma)`.

    `log_sigma` is a parameter initialised to `init_log_std` (App. A: `-1`, or `-3` for
    the table-clearing task), so the initial standard deviation is exactly
    `exp(init_log_std)` whatever the input.

    Examples:
        >>> import math, torch
        >>> head = GaussianPolicyHead(8, 3)
        >>> loc, scale = head(torch.randn(5, 8))
        >>> torch.allclose(scale, torch.full((5, 3), math.exp(-1.0)))
        True
    """

    out_keys = ("loc", "scale")

    def __init__(self, in_features: int, action_dim: int, *, init_log_std: float = -1.0) -> None:
        super().__init__()
        self.loc = nn.Linear(in_features, action_dim)
        self.scale = AddStateIndependentNormalScale(action_dim, scale_mapping="exp", init_value=init_log_std)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.scale(torch.tanh(self.loc(features)))


def _split_shapes(obs_shapes: Mapping[NestedKey, Sequence[int]]):
    images = {k: tuple(s) for k, s in obs_shapes.items() if len(s) == 3}
    low_dim = {k: tuple(s) for k, s in obs_shapes.items() if len(s) != 3}
    return images, low_dim


def make_ppo_policy(
    obs_shapes: Mapping[NestedKey, Sequence[int]],
    action_dim: int,
    *,
    lstm_hidden: int | None = 100,
    image_feature_dim: int = 128,
    low_dim_dims: Sequence[int] = (100,),
    init_log_std: float = -1.0,
    crop_size: int | None = None,
    action_key: NestedKey = "action",
    log_prob_key: NestedKey = "sample_log_prob",
) -> StochasticActor:
    """The recurrent Gaussian policy of Zhu et al. 2018, App. A, as a `ProbabilisticActor`.

    Images (entries with 3-dim HWC shapes) → shallow convolutions → FC `image_feature_dim`
    (tanh), written to `"image_features"`; the other entries, flattened and concatenated
    → tanh MLP `low_dim_dims` (the paper's proprioception MLP, whose size it does not
    give), written to `"low_dim_features"`; both concatenated into `"embedding"` → LSTM
    (`lstm_hidden` units, one layer, state under `"recurrent_state_h"` / `"_c"`) →
    `"rnn_output"` → [`GaussianPolicyHead`][manipagents.modules.GaussianPolicyHead]. With
    no image entry it is the low-dim variant (e.g. proprioception plus the task's object
    features); `lstm_hidden=None` drops the LSTM (the feed-forward ablation of Fig. 5a).

    In rollouts the actor runs one step at a time and carries its LSTM state through the
    TensorDict: environments need `InitTracker()` and `policy.make_tensordict_primer()`.
    Inside TorchRL's recurrent mode (which every `LossModule.forward` enters) it runs over
    `[B, K]` windows (time last) from the state stored at each window's first step,
    restarting from zero wherever `"is_init"` is set: truncated backpropagation through
    time over the collected windows.

    Args:
        obs_shapes: the observation entries the policy reads and their shapes.
        action_dim: action size.
        lstm_hidden: LSTM units (100), or `None` for a feed-forward policy.
        image_feature_dim: the fully connected layer after the convolutions (128).
        low_dim_dims: hidden sizes of the low-dim MLP; its last size is its output size.
        init_log_std: initial `log(sigma)` (-1).
        crop_size: random-crop images to this size in training (centre crop in eval).
        action_key: where the sampled action is written.
        log_prob_key: where its log-probability is written.

    Returns:
        A `StochasticActor` writing `"loc"`, `"scale"`, the action and its log-probability;
        it samples by default and returns the mean under
        `set_exploration_type(ExplorationType.DETERMINISTIC)`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = make_ppo_policy({("observation", "robot0_eef_pos"): (3,)}, 7, lstm_hidden=16)
        >>> td = TensorDict({("observation", "robot0_eef_pos"): torch.zeros(4, 3),
        ...                  "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
        >>> out = policy(td)
        >>> out["action"].shape, out["sample_log_prob"].shape, out["next", "recurrent_state_h"].shape
        (torch.Size([4, 7]), torch.Size([4]), torch.Size([4, 1, 16]))
    """
    if action_dim < 1:
        raise ValueError(f"action_dim must be at least 1, got {action_dim}")
    if not obs_shapes:
        raise ValueError("obs_shapes is empty: the policy needs at least one observation key")
    images, low_dim = _split_shapes(obs_shapes)
    if low_dim and not low_dim_dims:
        raise ValueError("low_dim_dims is empty: the low-dim MLP needs at least one layer")
    modules: list[TensorDictModuleBase] = []
    features: list[str] = []
    embedding_dim = 0
    if images:
        visual = ObservationEncoder(images, image_core="shallow_conv", image_feature_dim=image_feature_dim,
                                    crop_size=crop_size)
        modules.append(TensorDictModule(visual, in_keys=list(visual.in_keys), out_keys=[IMAGE_FEATURES_KEY]))
        features.append(IMAGE_FEATURES_KEY)
        embedding_dim += visual.out_dim
    if low_dim:
        encoder = ObservationEncoder(low_dim)
        net = EncodedMLP(encoder, low_dim_dims[-1], low_dim_dims[:-1], last_tanh=True)
        modules.append(TensorDictModule(net, in_keys=list(encoder.in_keys), out_keys=["low_dim_features"]))
        features.append("low_dim_features")
        embedding_dim += net.out_features
    modules.append(TensorDictModule(_Concat(), in_keys=features, out_keys=["embedding"]))
    head_input, head_dim = "embedding", embedding_dim
    if lstm_hidden is not None:
        modules.append(RecurrentCore(embedding_dim, hidden_size=lstm_hidden, num_layers=1, in_key="embedding",
                                     out_key="rnn_output"))
        head_input, head_dim = "rnn_output", lstm_hidden
    head = GaussianPolicyHead(head_dim, action_dim, init_log_std=init_log_std)
    modules.append(TensorDictModule(head, in_keys=[head_input], out_keys=list(head.out_keys)))
    return StochasticActor(
        TensorDictSequential(*modules),
        in_keys=list(head.out_keys),
        out_keys=[action_key],
        spec=Bounded(-1.0, 1.0, shape=(action_dim,)),
        distribution_class=IndependentNormal,
        return_log_prob=True,
        log_prob_key=log_prob_key,
        default_interaction_type=InteractionType.RANDOM,
    )


def make_state_value(
    obs_shapes: Mapping[NestedKey, Sequence[int]],
    *,
    hidden_dims: Sequence[int] = (64, 64),
    encoder_kwargs: Mapping[str, object] | None = None,
    value_key: NestedKey = "state_value",
) -> ValueOperator:
    """A feed-forward state value `V(s)` reading exactly the entries of `obs_shapes`.

    `V = MLP(encoder(obs))`, a tanh MLP with `hidden_dims` hidden layers (the paper says
    "a smaller multilayer perceptron" without sizes) on an `ObservationEncoder` of the
    entries; images go through their own shallow convolutional trunk (App. A: FC 128)
    unless `encoder_kwargs` says otherwise. With the policy's observation keys this is
    the "value from pixels" ablation (Fig. 5a); see
    [`make_privileged_value`][manipagents.modules.make_privileged_value] for the full
    model.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> value = make_state_value({("observation", "robot0_eef_pos"): (3,)})
        >>> value(TensorDict({("observation", "robot0_eef_pos"): torch.zeros(4, 3)}, [4]))["state_value"].shape
        torch.Size([4, 1])
    """
    encoder = ObservationEncoder(obs_shapes, **{**_VISUAL_ENCODER, **dict(encoder_kwargs or {})})
    net = EncodedMLP(encoder, 1, hidden_dims, last_tanh=False)
    return ValueOperator(net, in_keys=list(encoder.in_keys), out_keys=[value_key])


def make_privileged_value(
    state_dim: int,
    *,
    hidden_dims: Sequence[int] = (64, 64),
    state_key: NestedKey = PRIVILEGED_STATE_KEY,
    value_key: NestedKey = "state_value",
) -> ValueOperator:
    """The value of Zhu et al. 2018, Sec. III-B2: a small MLP on the simulator's privileged state.

    Reads only `state_key` (`("observation", "privileged_state")`, `state_dim` values:
    object and arm positions and velocities), so training the policy and the value in
    two modalities (asymmetric actor-critic) needs no change to the policy.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> value = make_privileged_value(20)
        >>> value.in_keys
        [('observation', 'privileged_state')]
        >>> value(TensorDict({("observation", "privileged_state"): torch.zeros(4, 20)}, [4]))["state_value"].shape
        torch.Size([4, 1])
    """
    if state_dim < 1:
        raise ValueError(f"state_dim must be at least 1, got {state_dim}")
    return make_state_value({state_key: (state_dim,)}, hidden_dims=hidden_dims, value_key=value_key)
