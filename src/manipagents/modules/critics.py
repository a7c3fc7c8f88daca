"""Q-functions and Q-guided action selection for offline RL (robomimic App. C.2, C.3, D.1).

* `QNetwork` — `Q(s, a) = MLP([phi(s), a])`, `phi` an
  [`ObservationEncoder`][manipagents.modules.ObservationEncoder].
* `QEnsemble` — `N` critics of one architecture with stacked parameters,
  evaluated member by member on views of them. A loss registers it with
  `convert_to_functional(ensemble, "qvalue_network", create_target_params=True)`, so
  `torchrl.objectives.SoftUpdate` maintains the target copy.
* `PerturbationActor` — BCQ's `xi(s, a) = clamp(a + scale * tanh(MLP([phi(s), a])), -1, 1)`.
* `PolicySampler` — draws candidate actions from a stochastic actor (the GMM
  sampler of robomimic Table 19).
* `ArgmaxQPolicy` — BCQ's rollout policy: sample candidates, optionally perturb
  them, act with the one of highest `Q_1`.

Observations are read from a TensorDict holding the encoder's keys (the batch itself
for `s`, `batch["next"]` for `s'`). The action may carry extra sample dimensions
after the observation's batch dimensions (observation `[B]`, actions `[B, K, A]`):
observation features are then computed once per state and broadcast over the samples.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, Protocol

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from manipagents.modules.encoders import ObservationEncoder, encode_observation
from manipagents.modules.heads import make_mlp, set_low_noise_eval
from manipagents.modules.recurrent import RecurrentCore

__all__ = [
    "ActionSampler",
    "ArgmaxQPolicy",
    "PerturbationActor",
    "PolicySampler",
    "QEnsemble",
    "QNetwork",
    "cat_broadcast",
    "evaluation_mode",
    "make_qvalue_ensemble",
    "set_training",
]


def cat_broadcast(features: torch.Tensor, tensor: torch.Tensor, *, features_first: bool = True) -> torch.Tensor:
    """Concatenate `features [*B, F]`, broadcast over `tensor [*B, *S, D]`, with `tensor` on the last dim.

    `[features, tensor]` by default, `[tensor, features]` with `features_first=False`.
    """
    extra = tensor.ndim - features.ndim
    if extra < 0 or tensor.shape[: features.ndim - 1] != features.shape[:-1]:
        raise ValueError(
            f"cannot broadcast features of shape {tuple(features.shape)} over a tensor of shape "
            f"{tuple(tensor.shape)}: expected the tensor's leading dims to start with {tuple(features.shape[:-1])}"
        )
    features = features.reshape(*features.shape[:-1], *([1] * extra), features.shape[-1])
    features = features.expand(*tensor.shape[:-1], features.shape[-1])
    return torch.cat([features, tensor] if features_first else [tensor, features], dim=-1)


@contextmanager
def evaluation_mode(*modules: nn.Module | None) -> Iterator[None]:
    """Run `modules` in `eval()` mode (centre crops, running batch-norm statistics, low-noise heads), then restore.

    robomimic keeps target networks in eval mode and samples BCQ's action proposals in
    eval mode.
    """
    present = [m for m in modules if m is not None]
    previous = [m.training for m in present]
    for module in present:
        set_training(module, False)
    try:
        yield
    finally:
        for module, mode in zip(present, previous):
            set_training(module, mode)


def set_training(module: nn.Module, mode: bool) -> None:
    """`module.train(mode)`, setting each submodule's flag directly where no module of the
    tree overrides `train()`: without the recursive calls, whose cost a loss pays for every
    network it runs in eval mode, every step."""
    tree = list(module.modules())
    if any(type(m).train is not nn.Module.train for m in tree):
        module.train(mode)
        return
    for m in tree:
        m.__dict__["training"] = mode


class QNetwork(nn.Module):
    """`Q(s, a) = MLP([phi(s), a])` → `[..., 1]` (robomimic App. D.1: ReLU MLP, linear output).

    Args:
        obs_shapes: observation entries and their shapes (images HWC).
        action_dim: size of the action (or of whatever the critic scores, e.g. a subgoal).
        hidden_dims: MLP hidden sizes ((300, 400); (1024, 1024) for MH, Table 10).
        **encoder_kwargs: options of [`ObservationEncoder`][manipagents.modules.ObservationEncoder].

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = QNetwork({("observation", "state"): (3,)}, action_dim=2, hidden_dims=(16,))
        >>> obs = TensorDict({("observation", "state"): torch.zeros(4, 3)}, [4])
        >>> q(obs, torch.zeros(4, 10, 2)).shape  # 10 candidate actions per state
        torch.Size([4, 10, 1])
    """

    def __init__(
        self,
        obs_shapes: Mapping[NestedKey, Sequence[int]],
        action_dim: int,
        hidden_dims: Sequence[int] = (300, 400),
        **encoder_kwargs: Any,
    ) -> None:
        super().__init__()
        self.encoder = ObservationEncoder(obs_shapes, **encoder_kwargs)
        self.action_dim = action_dim
        self.mlp = make_mlp(self.encoder.out_dim + action_dim, 1, hidden_dims)

    @property
    def in_keys(self) -> list[NestedKey]:
        """Observation keys read from the observation TensorDict."""
        return list(self.encoder.in_keys)

    def forward(self, observation: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(cat_broadcast(encode_observation(self.encoder, observation), action))


class QEnsemble(nn.Module):
    """`N` critics with stacked parameters, evaluated member by member.

    `ensemble(observation, action)` returns `[N, *B, *S, 1]`;
    `ensemble(observation, action, member=i)` evaluates critic `i` alone
    (`[*B, *S, 1]`). The stacked parameters live in `params` (a
    `TensorDictParams` of batch size `[N]`). Other values of them (a loss's target
    or detached `qvalue_network_params`) are evaluated with
    `ensemble(observation, action, params=td)`, `td` laid out as
    `TensorDict.from_module(ensemble)`; swapping them in with `td.to_module(ensemble)`
    works as for any module, at about 0.2 ms more per call.

    Each member runs one shared computation module on views of its slice of the
    stacked entries (what `params[i].to_module(module)` does, without that call's
    bookkeeping), so its linear layers are the fused `addmm` kernels of a plain
    module. Under `torch.vmap` they became a batched matmul plus a separate bias add:
    on CPU the vmapped ensemble took about 1.2x as long for BCQ's 10-sample target
    (2 critics of 300x400 on 100 x 10 state-action pairs).

    Args:
        critics: critics of identical architecture; each keeps its own initial values.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ensemble = make_qvalue_ensemble({("observation", "state"): (3,)}, 2, num_critics=2, hidden_dims=(16,))
        >>> obs = TensorDict({("observation", "state"): torch.zeros(4, 3)}, [4])
        >>> ensemble(obs, torch.zeros(4, 2)).shape
        torch.Size([2, 4, 1])
    """

    def __init__(self, critics: Sequence[nn.Module]) -> None:
        super().__init__()
        if len(critics) == 0:
            raise ValueError("QEnsemble needs at least one critic")
        self.num_critics = len(critics)
        self.in_keys: list[NestedKey] = list(critics[0].in_keys)
        self.params = TensorDict.from_modules(*critics, as_module=True)
        base = copy.deepcopy(critics[0])
        TensorDict.from_module(base).data.to("meta").to_module(base)
        # kept out of the module tree: it only provides the computation, never the values
        self.__dict__["_base"] = base
        # where each stacked entry goes in the computation module: (parameter or buffer dict, name, placeholder)
        self._slots = {}
        for key in self.params.keys(True, True):
            owner = base.get_submodule(".".join(key[:-1]))
            slots = owner._parameters if key[-1] in owner._parameters else owner._buffers
            self._slots[key] = (slots, key[-1], slots[key[-1]])

    def train(self, mode: bool = True) -> QEnsemble:
        set_training(self._base, mode)
        return super().train(mode)

    def forward(
        self,
        observation: TensorDictBase,
        action: torch.Tensor,
        member: int | None = None,
        params: TensorDictBase | None = None,
        detached: bool = False,
    ) -> torch.Tensor:
        """Critic values `[N, *B, *S, 1]` (`[*B, *S, 1]` for one `member`).

        `params` evaluates other values of the stacked entries: the
        `TensorDict.from_module(ensemble)` layout a loss keeps (its target or
        `qvalue_network_params`), without swapping them into the module. `detached=True`
        evaluates them detached (no gradient reaches the critics, as for an actor loss
        that reads them), the same as passing `params.detach()` without building that
        TensorDict.
        """
        # Each critic runs the computation module on views of the stacked entries:
        # what `params[i].to_module(base)` does, without its per-call bookkeeping.
        stacked = self.params if params is None else params.get("params")
        items = [(self._slots[key], value.detach() if detached else value) for key, value in stacked.items(True, True)]
        if member is None:  # one unbind per entry: its backward stacks the members' gradients in one copy
            members = list(zip(*(value.unbind(0) for _, value in items)))
        else:
            members = [tuple(value[member] for _, value in items)]
        values = []
        try:
            for views in members:
                for ((slots, name, _), _), view in zip(items, views):
                    slots[name] = view
                values.append(self._base(observation, action))
        finally:  # the computation module never keeps the values
            for (slots, name, placeholder), _ in items:
                slots[name] = placeholder
        return values[0] if member is not None else torch.stack(values)


def make_qvalue_ensemble(
    obs_shapes: Mapping[NestedKey, Sequence[int]],
    action_dim: int,
    *,
    num_critics: int = 2,
    hidden_dims: Sequence[int] = (300, 400),
    **encoder_kwargs: Any,
) -> QEnsemble:
    """`num_critics` independently initialised `QNetwork` s stacked into a `QEnsemble`."""
    return QEnsemble([QNetwork(obs_shapes, action_dim, hidden_dims, **encoder_kwargs) for _ in range(num_critics)])


class PerturbationActor(nn.Module):
    """BCQ perturbation `xi(s, a) = clamp(a + scale * tanh(MLP([phi(s), a])), -1, 1)` (App. C.2, scale 0.05).

    Trained to maximise `Q_1(s, xi(s, a))` for `a` drawn from the action sampler.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = PerturbationActor({("observation", "state"): (3,)}, 2, hidden_dims=(16,))
        >>> obs = TensorDict({("observation", "state"): torch.zeros(4, 3)}, [4])
        >>> bool(((actor(obs, torch.zeros(4, 2)).abs()) <= 0.05).all())
        True
    """

    def __init__(
        self,
        obs_shapes: Mapping[NestedKey, Sequence[int]],
        action_dim: int,
        hidden_dims: Sequence[int] = (300, 400),
        *,
        scale: float = 0.05,
        **encoder_kwargs: Any,
    ) -> None:
        super().__init__()
        self.encoder = ObservationEncoder(obs_shapes, **encoder_kwargs)
        self.mlp = make_mlp(self.encoder.out_dim + action_dim, action_dim, hidden_dims)
        self.scale = scale

    @property
    def in_keys(self) -> list[NestedKey]:
        return list(self.encoder.in_keys)

    def forward(self, observation: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        perturbation = torch.tanh(self.mlp(cat_broadcast(encode_observation(self.encoder, observation), action)))
        return (action + self.scale * perturbation).clamp(-1.0, 1.0)


class ActionSampler(Protocol):
    """Anything that proposes `n` candidate actions per state: the VAE or a `PolicySampler`."""

    in_keys: list[NestedKey]

    def sample(self, condition: TensorDictBase, n: int) -> torch.Tensor:
        """`[*B, n, A]` candidates for the states in `condition` (batch `[*B]`)."""


class PolicySampler(nn.Module):
    """Candidate actions drawn from a stochastic actor's distribution (robomimic Table 19: GMM sampler).

    A recurrent actor (e.g. BC-RNN's) takes one step from the recurrent state held in
    the condition (a rollout carries it, see
    [`RNNHorizonPolicy`][manipagents.modules.RNNHorizonPolicy]) and writes its next state to
    `out_keys` there, so that a rollout policy ranking its samples keeps the
    actor's memory; without a stored state every state is scored from a zero state, as
    at the first step of an episode (the `s'` of a transition batch). A missing
    `"is_init"` counts as an episode start.

    Args:
        actor: a probabilistic TensorDict actor with `get_dist(td)`, e.g.
            `make_actor(obs_shapes, 7, head="gmm")` (feed-forward or recurrent).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import make_actor
        >>> sampler = PolicySampler(make_actor({("observation", "state"): (3,)}, 2, mlp_dims=(16,)))
        >>> obs = TensorDict({("observation", "state"): torch.zeros(4, 3)}, [4])
        >>> sampler.sample(obs, 10).shape
        torch.Size([4, 10, 2])
        >>> rnn = PolicySampler(make_actor({("observation", "state"): (3,)}, 2, mlp_dims=(),
        ...                                rnn={"hidden_size": 8, "num_layers": 1}))
        >>> rnn.sample(obs, 10).shape  # no stored state: one step from zero
        torch.Size([4, 10, 2])
        >>> rnn.out_keys
        [('next', 'recurrent_state_h'), ('next', 'recurrent_state_c')]
    """

    def __init__(self, actor: TensorDictModuleBase) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys: list[NestedKey] = list(actor.in_keys)
        cores = [m for m in actor.modules() if isinstance(m, RecurrentCore)]
        self.out_keys: list[NestedKey] = [key for core in cores for key in core.out_keys[1:]]
        self._state_keys = [key[1:] if len(key) > 2 else key[1] for key in self.out_keys]

    def distribution(self, condition: TensorDictBase) -> torch.distributions.Distribution:
        inputs = condition.select(*self.in_keys, strict=False)
        if self.out_keys and "is_init" not in inputs.keys():
            inputs.set("is_init", torch.ones(*inputs.shape, 1, dtype=torch.bool, device=inputs.device))
        with set_exploration_type(ExplorationType.RANDOM), set_recurrent_mode(False):
            dist = self.actor.get_dist(inputs)
        if self.out_keys and all(key in condition.keys(True) for key in self._state_keys):
            condition.update(inputs.select(*self.out_keys))
        return dist

    def log_prob(self, condition: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        """`log pi(a | s)`, `[*B]`, under the trained distribution (low-noise evaluation off)."""
        with set_low_noise_eval(self.actor, False):
            return self.distribution(condition).log_prob(action)

    def sample(self, condition: TensorDictBase, n: int) -> torch.Tensor:
        return self.distribution(condition).sample((n,)).movedim(0, -2)


class ArgmaxQPolicy(TensorDictModuleBase):
    """BCQ rollout policy (App. C.2): `a = argmax_{a_i} Q_1(s, a_i)` over `num_samples` candidates.

    The candidates `a_i` are drawn from `sampler` at the current state and, when a
    `perturbation` actor is given, perturbed by it; `Q_1` is critic 0 of the ensemble
    (robomimic `BCQ._get_best_value`). Writes `action_key` (and, for a recurrent
    `PolicySampler`, the actor's next state: wrap the policy in
    [`RNNHorizonPolicy`][manipagents.modules.RNNHorizonPolicy] to roll a BC-RNN out this way); runs
    without gradients.

    Args:
        sampler: proposes candidates ([`VAE`][manipagents.modules.vae.VAE], `PolicySampler`).
        critic: the `QEnsemble`.
        perturbation: optional `PerturbationActor`.
        num_samples: candidates per state (100, Table 10).
        action_key: where the action is written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules.vae import VAE
        >>> shapes = {("observation", "state"): (3,)}
        >>> policy = ArgmaxQPolicy(VAE(2, shapes, latent_dim=4, encoder_dims=(16,), decoder_dims=(16,)),
        ...                        make_qvalue_ensemble(shapes, 2, hidden_dims=(16,)), num_samples=100)
        >>> policy(TensorDict({("observation", "state"): torch.zeros(5, 3)}, [5]))["action"].shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        sampler: ActionSampler,
        critic: QEnsemble,
        perturbation: PerturbationActor | None = None,
        *,
        num_samples: int = 100,
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if num_samples < 1:
            raise ValueError(f"num_samples must be at least 1, got {num_samples}")
        self.sampler = sampler
        self.critic = critic
        self.perturbation = perturbation
        self.num_samples = num_samples
        in_keys = list(sampler.in_keys)
        for module in (critic, perturbation):
            for key in [] if module is None else module.in_keys:
                if key not in in_keys:
                    in_keys.append(key)
        self.in_keys = in_keys
        self.out_keys = [action_key, *getattr(sampler, "out_keys", [])]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        candidates = self.sampler.sample(tensordict, self.num_samples)
        if self.perturbation is not None:
            candidates = self.perturbation(tensordict, candidates)
        values = self.critic(tensordict, candidates, member=0)
        best = values.argmax(dim=-2, keepdim=True).expand(*values.shape[:-2], 1, candidates.shape[-1])
        tensordict.set(self.out_keys[0], candidates.gather(-2, best).squeeze(-2))
        return tensordict
