"""Actors (observation encoder → optional recurrent core → action head) and rollout wrappers.

robomimic App. D.1: observations are encoded into one flat vector, passed through an
RNN for BC-RNN (2-layer LSTM), then through an MLP that outputs an action (tanh) or the
parameters of an action distribution (Gaussian, GMM). Goal-conditioned actors (HBC,
IRIS) also encode the goal observation `("goal", *observation_key)` and concatenate it.

At test time the RNN policy is unrolled one step at a time and its hidden state is
refreshed every `T` steps (App. C.1): `RNNHorizonPolicy`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import Bounded, Unbounded
from torchrl.envs.transforms import Compose, TensorDictPrimer
from torchrl.modules import GRUModule, IndependentNormal, LSTMModule, ProbabilisticActor

from manipagents.modules.distributions import GMM
from manipagents.modules.encoders import ObservationEncoder
from manipagents.modules.heads import DeterministicHead, GaussianHead, GMMHead
from manipagents.modules.recurrent import RecurrentCore

__all__ = [
    "DeterministicActor",
    "StochasticActor",
    "RNNHorizonPolicy",
    "make_actor",
    "is_recurrent",
    "HEADS",
]

HEADS = ("gmm", "gaussian", "deterministic")
_RNN_OPTIONS = ("hidden_size", "num_layers", "kind")
_CORES = (RecurrentCore, LSTMModule, GRUModule)


def _recurrent_cores(module: nn.Module) -> list[nn.Module]:
    return [m for m in module.modules() if isinstance(m, _CORES)]


def is_recurrent(module: nn.Module) -> bool:
    """Whether `module` contains a recurrent core (ours, or TorchRL's `LSTMModule` / `GRUModule`)."""
    return bool(_recurrent_cores(module))


def _primer(module: nn.Module) -> Compose:
    return Compose(*[core.make_tensordict_primer() for core in _recurrent_cores(module)])


class DeterministicActor(TensorDictSequential):
    """A `TensorDictSequential` actor writing `"action"`; see `make_actor`."""

    def make_tensordict_primer(self) -> Compose:
        """Environment transform that adds the recurrent-state entries (empty when not recurrent)."""
        return _primer(self)


class StochasticActor(ProbabilisticActor):
    """A `ProbabilisticActor` (Gaussian or GMM) writing `"action"`; see `make_actor`."""

    def make_tensordict_primer(self) -> Compose:
        """Environment transform that adds the recurrent-state entries (empty when not recurrent)."""
        return _primer(self)


def _goal_key(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    key = (key,) if isinstance(key, str) else key
    return key if key[0] == "goal" else ("goal", *key)


def make_actor(
    obs_shapes: Mapping[NestedKey, Sequence[int]],
    action_dim: int,
    *,
    head: Literal["gmm", "gaussian", "deterministic"] = "gmm",
    mlp_dims: Sequence[int] = (1024, 1024),
    rnn: Mapping[str, Any] | None = None,
    num_modes: int = 5,
    min_std: float = 1e-4,
    low_noise_eval: bool = True,
    goal_shapes: Mapping[NestedKey, Sequence[int]] | None = None,
    encoder_kwargs: Mapping[str, Any] | None = None,
    action_key: NestedKey = "action",
) -> DeterministicActor | StochasticActor:
    """Build a BC-family actor as a TensorDict module.

    Args:
        obs_shapes: observation entries and their shapes (images HWC, 3 dims).
        action_dim: action size (7 for one arm).
        head: `"gmm"` (K-mode mixture), `"gaussian"` or `"deterministic"`.
        mlp_dims: hidden sizes of the MLP before the output layer ((1024, 1024) for BC,
            () for BC-RNN, Tables 6-9).
        rnn: `None` for a feed-forward actor, else options of the recurrent core:
            `hidden_size` (default 400, or 1000 when there are images), `num_layers`
            (2) and `kind` (`"lstm"` or `"gru"`).
        num_modes, min_std, low_noise_eval: GMM / Gaussian head options (App. J).
        goal_shapes: goal observation entries, read from `("goal", *key)` (a key that
            already starts with `"goal"` is read as is), encoded alongside the
            observation.
        encoder_kwargs: options of [`ObservationEncoder`][manipagents.modules.ObservationEncoder]
            (`image_core`, `image_feature_dim`, `num_keypoints`,
            `learnable_temperature`, `crop_size`).
        action_key: where the action is written.

    Returns:
        A `DeterministicActor` (writes the action), or a `StochasticActor`
        (writes `"loc"`, `"scale"` (and `"logits"`) and a sampled action; its
        `get_dist(td)` returns the action distribution). Stochastic actors sample by
        default (`InteractionType.RANDOM`); with low-noise evaluation in `eval()`
        this picks a mode and returns its mean (App. J). Intermediate features are
        written to `"embedding"` (and `"rnn_output"`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_actor({("observation", "robot0_eef_pos"): (3,)}, 7, mlp_dims=(32,))
        >>> td = TensorDict({("observation", "robot0_eef_pos"): torch.zeros(4, 3)}, [4])
        >>> actor(td)["action"].shape
        torch.Size([4, 7])
        >>> actor.get_dist(td).log_prob(torch.zeros(4, 7)).shape
        torch.Size([4])
    """
    if head not in HEADS:
        raise ValueError(f"unknown head {head!r}: expected one of {HEADS}")
    shapes = dict(obs_shapes)
    shapes.update({_goal_key(key): shape for key, shape in (goal_shapes or {}).items()})
    encoder = ObservationEncoder(shapes, **dict(encoder_kwargs or {}))
    modules: list[TensorDictModuleBase] = [
        TensorDictModule(encoder, in_keys=list(encoder.in_keys), out_keys=["embedding"])
    ]
    features, feature_dim = "embedding", encoder.out_dim
    if rnn is not None:
        unknown = set(rnn) - set(_RNN_OPTIONS)
        if unknown:
            raise ValueError(f"unknown rnn options {sorted(unknown)}: expected some of {_RNN_OPTIONS}")
        options = {"hidden_size": 1000 if encoder.image_keys else 400, "num_layers": 2, "kind": "lstm", **rnn}
        modules.append(RecurrentCore(feature_dim, **options, in_key=features, out_key="rnn_output"))
        features, feature_dim = "rnn_output", int(options["hidden_size"])

    if head == "deterministic":
        net = DeterministicHead(feature_dim, action_dim, mlp_dims)
        modules.append(TensorDictModule(net, in_keys=[features], out_keys=[action_key]))
        return DeterministicActor(*modules)
    if head == "gaussian":
        net = GaussianHead(feature_dim, action_dim, mlp_dims, min_std=min_std, low_noise_eval=low_noise_eval)
        distribution_class = IndependentNormal
    else:
        net = GMMHead(
            feature_dim, action_dim, mlp_dims, num_modes=num_modes, min_std=min_std, low_noise_eval=low_noise_eval
        )
        distribution_class = GMM
    modules.append(TensorDictModule(net, in_keys=[features], out_keys=list(net.out_keys)))
    return StochasticActor(
        TensorDictSequential(*modules),
        in_keys=list(net.out_keys),
        out_keys=[action_key],
        spec=Bounded(-1.0, 1.0, shape=(action_dim,)),
        distribution_class=distribution_class,
        default_interaction_type=InteractionType.RANDOM,
    )


class RNNHorizonPolicy(TensorDictModuleBase):
    """Rollout wrapper that refreshes a recurrent actor's state every `rnn_horizon` steps.

    robomimic App. C.1: at test time `a_t, h_{t+1} = pi(s_t, h_t)` with `h` reset to
    zero at the start of each episode and every `rnn_horizon` steps after it. Each
    environment of a batch keeps its own step counter in `counter_key` (carried
    from step to step like the recurrent state, so the environment needs
    `make_tensordict_primer` as well as `InitTracker()`); the actor is called
    with `is_init` replaced by "episode start or counter multiple of the horizon",
    while the `is_init` entry of the data itself is left untouched.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_actor({"observation": (3,)}, 1, head="deterministic", mlp_dims=(),
        ...                    rnn={"hidden_size": 8, "num_layers": 1})
        >>> policy = RNNHorizonPolicy(actor, rnn_horizon=10)
        >>> td = TensorDict({"observation": torch.zeros(2, 3), "is_init": torch.ones(2, 1, dtype=torch.bool),
        ...                  "rnn_horizon_step": torch.zeros(2, 1, dtype=torch.long)}, [2])
        >>> policy(td)["next", "rnn_horizon_step"].flatten().tolist()
        [1, 1]
    """

    def __init__(self, actor: TensorDictModuleBase, rnn_horizon: int = 10, *, counter_key: str = "rnn_horizon_step"):
        super().__init__()
        if rnn_horizon < 1:
            raise ValueError(f"rnn_horizon must be at least 1, got {rnn_horizon}")
        self.actor = actor
        self.rnn_horizon = rnn_horizon
        self.counter_key = counter_key
        in_keys = list(actor.in_keys)
        for key in ("is_init", counter_key):
            if key not in in_keys:
                in_keys.append(key)
        self.in_keys = in_keys
        self.out_keys = [*actor.out_keys, ("next", counter_key)]

    def make_tensordict_primer(self) -> Compose:
        """Environment transform adding the actor's recurrent state and the step counter."""
        counter = TensorDictPrimer(
            {self.counter_key: Unbounded(shape=(1,), dtype=torch.int64)}, expand_specs=True
        )
        return Compose(_primer(self.actor), counter)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            raise KeyError("RNNHorizonPolicy needs an 'is_init' entry: add InitTracker() to the environment")
        steps = tensordict.get(self.counter_key, None)
        if steps is None:
            raise KeyError(
                f"RNNHorizonPolicy needs its step counter {self.counter_key!r}: add "
                "policy.make_tensordict_primer() to the environment"
            )
        steps = torch.where(is_init, torch.zeros_like(steps), steps)
        refresh = is_init | (steps % self.rnn_horizon == 0)
        inner = tensordict.copy()
        inner.set("is_init", refresh)
        inner = self.actor(inner)
        tensordict.update(inner.select(*self.actor.out_keys, strict=False))
        tensordict.set(("next", self.counter_key), steps + 1)
        return tensordict
