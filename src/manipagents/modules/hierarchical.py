"""Subgoal planners and hierarchical rollout policies for HBC and IRIS (robomimic App. C.1, C.4).

* `SubgoalPlanner` — the high-level policy `pi^H(s_{t+H} | s_t)`: a conditional
  [`VAE`][manipagents.modules.vae.VAE] over the low-dimensional observation entries of
  the subgoal, conditioned on the current observation. Its reconstruction loss is
  robomimic's: the mean squared error of each subgoal entry, averaged across entries.
* `BCQStateValue` — `V(s) = max_i Q_1(s, a_i)` over actions `a_i` drawn from a
  BCQ action sampler at `s` (perturbed when there is a perturbation actor), the
  state value robomimic's IRIS scores subgoals with (`BCQ.get_state_value`).
* `ValueGuidedPlanner` — IRIS's high level: `N` subgoals from the planner, keep
  the one of highest value.
* `HierarchicalPolicy` — the rollout policy: every `H` steps it asks its planner
  for a new subgoal and resets the goal-conditioned actor's recurrent state, then runs
  the actor towards that subgoal for `H` steps.

Subgoals travel as flat vectors `[*B, subgoal_dim]` (the subgoal entries concatenated
in sorted key order, `SubgoalPlanner.flatten`); `SubgoalPlanner.unflatten`
turns them back into observation entries, which the actor reads under `("goal", ...)`
and the value reads as observations.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal, Protocol

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs.transforms import Compose, TensorDictPrimer

from manipagents.data.keys import key_tuple
from manipagents.modules.critics import ActionSampler, PerturbationActor, QEnsemble
from manipagents.modules.vae import VAE

__all__ = ["BCQStateValue", "HierarchicalPolicy", "SubgoalPlanner", "SubgoalProposer", "ValueGuidedPlanner"]



class SubgoalPlanner(nn.Module):
    """HBC's subgoal cVAE `p(s_{t+H} | s_t)` (robomimic App. C.1, Table 12).

    The VAE reconstructs `x = flatten(s_{t+H})`, the subgoal's low-dimensional
    observation entries (robomimic uses the same keys as the observation), from the
    encoder `q(z | x, s_t)` and decodes `x_hat = MLP([z, phi(s_t)])`, not squashed.
    Per sample:

    * `reconstruction_loss = (1 / K) sum_k mean_j (x_hat_kj - x_kj)^2` over the `K`
      subgoal entries (robomimic `VAE.reconstruction_loss`: the error of each entry is
      averaged over its dimensions, then across entries);
    * `kl_loss = KL(q(z | x, s_t) || p(z | s_t))` (one-sample estimate with the GMM prior).

    Args:
        subgoal_shapes: the subgoal's observation entries (1-d shapes), e.g.
            `{("observation", "object"): (10,), ...}`.
        condition_shapes: the observation entries the planner is conditioned on.
        latent_dim: latent size (16).
        hidden_dims: encoder, decoder and prior hidden sizes ((1024, 1024)).
        prior: `"gmm"` (learned, observation-conditioned, Table 12) or `"normal"`.
        num_modes: GMM modes (10).
        learn_mode_weights: learn the GMM weights (robomimic: yes).
        latent_clip: clip prior latents when sampling (robomimic: off).
        **encoder_kwargs: options of [`ObservationEncoder`][manipagents.modules.ObservationEncoder].

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> shapes = {("observation", "pos"): (3,), ("observation", "object"): (4,)}
        >>> planner = SubgoalPlanner(shapes, shapes, latent_dim=2, hidden_dims=(16,), num_modes=3)
        >>> obs = TensorDict({key: torch.randn(5, *shape) for key, shape in shapes.items()}, [5])
        >>> terms = planner.loss_terms(obs, obs)  # here the subgoal is the observation itself
        >>> terms["reconstruction_loss"].shape
        torch.Size([5])
        >>> planner.sample(obs, 10).shape  # 10 flat subgoals per observation
        torch.Size([5, 10, 7])
        >>> planner.unflatten(planner.propose(obs))["observation", "object"].shape
        torch.Size([5, 4])
    """

    def __init__(
        self,
        subgoal_shapes: Mapping[NestedKey, Sequence[int]],
        condition_shapes: Mapping[NestedKey, Sequence[int]],
        *,
        latent_dim: int = 16,
        hidden_dims: Sequence[int] = (1024, 1024),
        prior: Literal["normal", "gmm"] = "gmm",
        num_modes: int = 10,
        learn_mode_weights: bool = True,
        latent_clip: float | None = None,
        **encoder_kwargs: Any,
    ) -> None:
        super().__init__()
        if not subgoal_shapes:
            raise ValueError("a subgoal planner needs at least one subgoal entry")
        shapes = {key_tuple(key): tuple(shape) for key, shape in subgoal_shapes.items()}
        not_flat = {key: shape for key, shape in shapes.items() if len(shape) != 1}
        if not_flat:
            raise ValueError(
                f"subgoal entries must be low-dimensional vectors (1-d shapes), got {not_flat}: "
                "the planner reconstructs subgoal observations, which robomimic does for low-dim ones only"
            )
        self.subgoal_keys: list[tuple[str, ...]] = sorted(shapes)
        self.subgoal_sizes: list[int] = [shapes[key][0] for key in self.subgoal_keys]
        self.subgoal_dim = sum(self.subgoal_sizes)
        self.vae = VAE(
            self.subgoal_dim,
            condition_shapes,
            latent_dim=latent_dim,
            encoder_dims=hidden_dims,
            decoder_dims=hidden_dims,
            prior=prior,
            prior_dims=hidden_dims,
            num_modes=num_modes,
            learn_mode_weights=learn_mode_weights,
            output_squash=None,
            latent_clip=latent_clip,
            **encoder_kwargs,
        )
        self.in_keys: list[NestedKey] = list(self.vae.in_keys)

    def flatten(self, subgoal: TensorDictBase) -> torch.Tensor:
        """The subgoal entries of `subgoal` concatenated in `subgoal_keys` order, `[*B, subgoal_dim]`."""
        values = []
        for key in self.subgoal_keys:
            value = subgoal.get(key, None)
            if value is None:
                raise KeyError(
                    f"subgoal entry {key} is missing: expected {self.subgoal_keys}, found "
                    f"{sorted(map(str, subgoal.keys(True, True)))}"
                )
            values.append(value.to(torch.float32))
        return torch.cat(values, dim=-1)

    def unflatten(self, subgoal: torch.Tensor) -> TensorDict:
        """Inverse of `flatten`: a TensorDict of batch `subgoal.shape[:-1]` holding the subgoal entries."""
        if subgoal.shape[-1] != self.subgoal_dim:
            raise ValueError(f"flat subgoals have {self.subgoal_dim} values, got a tensor of shape {tuple(subgoal.shape)}")
        parts = subgoal.split(self.subgoal_sizes, dim=-1)
        return TensorDict(dict(zip(self.subgoal_keys, parts)), batch_size=subgoal.shape[:-1])

    def loss_terms(self, subgoal: TensorDictBase, condition: TensorDictBase) -> TensorDict:
        """Per-sample `reconstruction_loss`, `kl_loss` and `encoder_variance` (see the class docstring)."""
        target = self.flatten(subgoal)
        mean, logvar = self.vae.encode(target, condition)
        z = self.vae.reparameterize(mean, logvar)
        error = (self.vae.decode(z, condition) - target).square()
        per_entry = torch.stack([part.mean(-1) for part in error.split(self.subgoal_sizes, dim=-1)], dim=-1)
        return TensorDict(
            {
                "reconstruction_loss": per_entry.mean(-1),
                "kl_loss": self.vae.kl(mean, logvar, z, condition),
                "encoder_variance": logvar.detach().exp().mean(-1),
            },
            batch_size=target.shape[:-1],
        )

    def sample(self, condition: TensorDictBase, n: int) -> torch.Tensor:
        """`n` flat subgoals per observation decoded from prior latents, `[*B, n, subgoal_dim]`."""
        return self.vae.sample(condition, n)

    @torch.no_grad()
    def propose(self, condition: TensorDictBase) -> torch.Tensor:
        """HBC's subgoal: one decoded prior sample per observation, `[*B, subgoal_dim]`."""
        return self.sample(condition, 1).squeeze(-2)


class SubgoalProposer(Protocol):
    """What `HierarchicalPolicy` asks for a subgoal: a `SubgoalPlanner` or a `ValueGuidedPlanner`."""

    in_keys: list[NestedKey]
    subgoal_dim: int

    def propose(self, condition: TensorDictBase) -> torch.Tensor:
        """One flat subgoal `[*B, subgoal_dim]` per observation of `condition` (batch `[*B]`)."""

    def unflatten(self, subgoal: torch.Tensor) -> TensorDict:
        """Flat subgoals → observation entries."""


class BCQStateValue(nn.Module):
    """`V(s) = max_{i <= M} Q_1(s, a_i)`, `a_i` drawn from the action sampler at `s` (robomimic `BCQ.get_state_value`).

    When a perturbation actor is given the candidates are `xi(s, a_i)`; `Q_1` is
    critic 0 of the ensemble (the online critic, not the target). Runs without
    gradients; put the networks in `eval()` first, as robomimic does.

    Args:
        sampler: the BCQ action sampler (VAE or [`PolicySampler`][manipagents.modules.critics.PolicySampler]).
        critic: the BCQ critic ensemble.
        perturbation: the BCQ perturbation actor, if any.
        num_action_samples: `M` (100 at rollout time, Table 10).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules.critics import make_qvalue_ensemble
        >>> shapes = {("observation", "state"): (3,)}
        >>> value = BCQStateValue(VAE(2, shapes, latent_dim=2, encoder_dims=(8,), decoder_dims=(8,)),
        ...                       make_qvalue_ensemble(shapes, 2, hidden_dims=(8,)), num_action_samples=10)
        >>> value(TensorDict({("observation", "state"): torch.zeros(4, 7, 3)}, [4, 7])).shape
        torch.Size([4, 7, 1])
    """

    def __init__(
        self,
        sampler: ActionSampler,
        critic: QEnsemble,
        perturbation: PerturbationActor | None = None,
        *,
        num_action_samples: int = 100,
    ) -> None:
        super().__init__()
        if num_action_samples < 1:
            raise ValueError(f"num_action_samples must be at least 1, got {num_action_samples}")
        self.sampler = sampler
        self.critic = critic
        self.perturbation = perturbation
        self.num_action_samples = num_action_samples
        keys = list(sampler.in_keys)
        for module in (critic, perturbation):
            keys += [key for key in ([] if module is None else module.in_keys) if key not in keys]
        self.in_keys: list[NestedKey] = keys

    @torch.no_grad()
    def forward(self, observation: TensorDictBase) -> torch.Tensor:
        candidates = self.sampler.sample(observation, self.num_action_samples)  # [*B, M, A]
        if self.perturbation is not None:
            candidates = self.perturbation(observation, candidates)
        return self.critic(observation, candidates, member=0).max(dim=-2).values


class ValueGuidedPlanner(nn.Module):
    """IRIS's high-level policy (robomimic App. C.4): `sg* = argmax_{sg_j} V(sg_j)` over `N` planner samples.

    The `N = num_subgoals` subgoals are drawn from `planner` at the current
    observation and scored by `value` evaluated *at the subgoal*: the flat subgoals are
    turned back into observation entries, which the value reads as its observation.

    Args:
        planner: the `SubgoalPlanner`.
        value: a module mapping observation entries (batch `[*B, N]`) to `[*B, N, 1]`
            values, e.g. `BCQStateValue`; it may read subgoal entries only.
        num_subgoals: `N` (100).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> shapes = {("observation", "pos"): (3,)}
        >>> planner = SubgoalPlanner(shapes, shapes, latent_dim=2, hidden_dims=(8,), num_modes=2)
        >>> class Height(torch.nn.Module):  # V(s) = z coordinate
        ...     in_keys = [("observation", "pos")]
        ...     def forward(self, obs):
        ...         return obs["observation", "pos"][..., 2:]
        >>> high_level = ValueGuidedPlanner(planner, Height(), num_subgoals=50)
        >>> high_level.propose(TensorDict({("observation", "pos"): torch.zeros(4, 3)}, [4])).shape
        torch.Size([4, 3])
    """

    def __init__(self, planner: SubgoalPlanner, value: nn.Module, *, num_subgoals: int = 100) -> None:
        super().__init__()
        if num_subgoals < 1:
            raise ValueError(f"num_subgoals must be at least 1, got {num_subgoals}")
        missing = [key for key in value.in_keys if key_tuple(key) not in planner.subgoal_keys]
        if missing:
            raise ValueError(
                f"the value reads {missing}, which are not subgoal entries: subgoals hold {planner.subgoal_keys}"
            )
        self.planner = planner
        self.value = value
        self.num_subgoals = num_subgoals
        self.in_keys: list[NestedKey] = list(planner.in_keys)
        self.subgoal_dim = planner.subgoal_dim

    def unflatten(self, subgoal: torch.Tensor) -> TensorDict:
        return self.planner.unflatten(subgoal)

    @torch.no_grad()
    def propose(self, condition: TensorDictBase) -> torch.Tensor:
        """The highest-value of `num_subgoals` planner samples per observation, `[*B, subgoal_dim]`."""
        candidates = self.planner.sample(condition, self.num_subgoals)  # [*B, N, D]
        values = self.value(self.planner.unflatten(candidates))  # [*B, N, 1]
        best = values.argmax(dim=-2, keepdim=True).expand(*candidates.shape[:-2], 1, candidates.shape[-1])
        return candidates.gather(-2, best).squeeze(-2)


class HierarchicalPolicy(TensorDictModuleBase):
    """HBC / IRIS rollout policy (robomimic App. C.1, C.4).

    At an episode start and every `subgoal_horizon` steps after it, the planner
    proposes a subgoal from the current observation and the actor's recurrent state is
    reset; in between, the actor `pi^L(s_t, sg)` runs with the stored subgoal. Each
    environment of a batch keeps its own step counter (`counter_key`) and subgoal
    (`subgoal_key`, flat), carried from step to step through `("next", ...)` like the
    actor's recurrent state, so the environment needs `make_tensordict_primer`
    and `InitTracker()`. Only the environments due for a new subgoal are planned for.
    The actor reads the subgoal under `("goal", *key)`; the data's own `is_init` is
    left untouched.

    Args:
        actor: the goal-conditioned (recurrent) actor of
            [`make_actor`][manipagents.modules.make_actor] (it provides `make_tensordict_primer`).
        planner: a `SubgoalPlanner` (HBC) or `ValueGuidedPlanner` (IRIS).
        subgoal_horizon: `H`, steps between two subgoals (10).
        counter_key: the step-counter entry.
        subgoal_key: the current-subgoal entry.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from manipagents.modules import make_actor
        >>> shapes = {("observation", "pos"): (3,)}
        >>> actor = make_actor(shapes, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": 8, "num_layers": 1},
        ...                    goal_shapes=shapes)
        >>> planner = SubgoalPlanner(shapes, shapes, latent_dim=2, hidden_dims=(8,), num_modes=2)
        >>> policy = HierarchicalPolicy(actor, planner, subgoal_horizon=10)
        >>> td = TensorDict({("observation", "pos"): torch.zeros(4, 3), "is_init": torch.ones(4, 1, dtype=torch.bool),
        ...                  "subgoal_step": torch.zeros(4, 1, dtype=torch.long), "subgoal": torch.zeros(4, 3)}, [4])
        >>> out = policy(td)
        >>> out["action"].shape, out["next", "subgoal"].shape
        (torch.Size([4, 2]), torch.Size([4, 3]))
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        planner: SubgoalProposer,
        *,
        subgoal_horizon: int = 10,
        counter_key: str = "subgoal_step",
        subgoal_key: str = "subgoal",
    ) -> None:
        super().__init__()
        if subgoal_horizon < 1:
            raise ValueError(f"subgoal_horizon must be at least 1, got {subgoal_horizon}")
        self.actor = actor
        self.planner = planner
        self.subgoal_horizon = subgoal_horizon
        self.counter_key = counter_key
        self.subgoal_key = subgoal_key
        self.goal_keys = [("goal", *key) for key in _unflatten_keys(planner)]
        missing = [key for key in self.goal_keys if key not in [unravel_key(k) for k in actor.in_keys]]
        if missing:
            raise ValueError(f"the actor does not read the subgoal entries {missing}: build it with goal_shapes")
        in_keys = [key for key in actor.in_keys if unravel_key(key) not in self.goal_keys]
        for key in (*planner.in_keys, "is_init", counter_key, subgoal_key):
            if key not in in_keys:
                in_keys.append(key)
        self.in_keys = in_keys
        self.out_keys = [*actor.out_keys, ("next", counter_key), ("next", subgoal_key)]

    def make_tensordict_primer(self) -> Compose:
        """Environment transform adding the actor's recurrent state, the step counter and the subgoal."""
        state = TensorDictPrimer(
            {
                self.counter_key: Unbounded(shape=(1,), dtype=torch.int64),
                self.subgoal_key: Unbounded(shape=(self.planner.subgoal_dim,)),
            },
            expand_specs=True,
        )
        return Compose(self.actor.make_tensordict_primer(), state)

    def _get(self, tensordict: TensorDictBase, key: str, fix: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"HierarchicalPolicy needs the entry {key!r}: {fix}")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        primer = "add policy.make_tensordict_primer() to the environment"
        is_init = self._get(tensordict, "is_init", "add InitTracker() to the environment")
        steps = self._get(tensordict, self.counter_key, primer)
        subgoal = self._get(tensordict, self.subgoal_key, primer)
        steps = torch.where(is_init, torch.zeros_like(steps), steps)
        refresh = is_init | (steps % self.subgoal_horizon == 0)
        subgoal = self._refresh(tensordict, subgoal, refresh)
        inner = tensordict.copy()
        inner.set("is_init", refresh)
        for key, value in self.planner.unflatten(subgoal).items(True, True):
            inner.set(("goal", *key_tuple(key)), value)
        inner = self.actor(inner)
        tensordict.update(inner.select(*self.actor.out_keys, strict=False))
        tensordict.set(("next", self.counter_key), steps + 1)
        tensordict.set(("next", self.subgoal_key), subgoal)
        return tensordict

    def _refresh(self, tensordict: TensorDictBase, subgoal: torch.Tensor, refresh: torch.Tensor) -> torch.Tensor:
        """`subgoal` with new proposals where `refresh` is set (planning only for those environments)."""
        flat_refresh = refresh.reshape(-1)
        if not bool(flat_refresh.any()):
            return subgoal
        rows = flat_refresh.nonzero().squeeze(-1)
        condition = tensordict.select(*self.planner.in_keys).reshape(-1)[rows]
        updated = subgoal.reshape(-1, subgoal.shape[-1]).clone()
        updated[rows] = self.planner.propose(condition).to(updated.dtype)
        return updated.reshape(subgoal.shape)


def _unflatten_keys(planner: SubgoalProposer) -> list[tuple[str, ...]]:
    """The entries a flat subgoal unflattens to."""
    probe = planner.unflatten(torch.zeros(planner.subgoal_dim))
    return [key_tuple(key) for key in probe.keys(True, True)]
