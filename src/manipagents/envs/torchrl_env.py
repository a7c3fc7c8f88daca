"""TorchRL environments for the tabletop tasks: nested keys, batching, horizon, state resets.

The gymnasium tasks emit flat names (``robot0_eef_pos``, ``agentview_image``); the TorchRL
env puts them under the keys our datasets use: ``("observation", "robot0_eef_pos")``,
``("observation", "images", "agentview")``, plus ``"state"`` (flat simulator state),
``"success"`` ([1] bool) and ``"stage"`` ([1] int64), which appear under ``"next"`` after
a step.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import (
    Compose,
    EnvBase,
    InitTracker,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)

from manipagents.envs.base import ManipulationEnv
from manipagents.envs.registry import TASKS, default_horizon, resolve_task
from manipagents.envs.transforms.domain_randomization import DomainRandomizationConfig, DomainRandomizer

__all__ = ["ManipulationTorchEnv", "make_env", "reset_to_state", "can_render_offscreen"]

_IMAGE_SUFFIX = "_image"


def _obs_key(name: str) -> tuple[str, ...]:
    if name.endswith(_IMAGE_SUFFIX):
        return ("observation", "images", name.removesuffix(_IMAGE_SUFFIX))
    return ("observation", name)


class ManipulationTorchEnv(EnvBase):
    """A :class:`~manipagents.envs.base.ManipulationEnv` task as a TorchRL ``EnvBase``.

    Args:
        task: task name (see :func:`~manipagents.envs.registry.resolve_task`).
        device: device of the output tensors.
        domain_randomization: a :class:`~manipagents.envs.transforms.DomainRandomizationConfig`
            to re-sample colours, lights, camera pose and dynamics before every reset
            (Zhu et al. App. B); it runs in the process that owns the model, so it works
            in ``ParallelEnv`` workers and is seeded by :meth:`set_seed`.
        **task_kwargs: forwarded to the task class (``obs_mode``, ``reward``,
            ``image_size``, ``extra_obs``, ``terminate_on_success``...).

    ``reset(state=s)`` starts from the flat simulator state ``s``. After
    :meth:`set_reset_states`, plain resets start from stored states (the demonstration
    curriculum of Zhu et al. Sec. III-B2).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = ManipulationTorchEnv("Lift")
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "observation", "object"].shape
        torch.Size([3, 10])
    """

    def __init__(
        self,
        task: str,
        *,
        device: str | torch.device = "cpu",
        domain_randomization: DomainRandomizationConfig | None = None,
        **task_kwargs: Any,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task_name = resolve_task(task)
        self.task_kwargs = dict(task_kwargs)
        self._env: ManipulationEnv = TASKS[self.task_name](**task_kwargs)
        self._randomizer = (
            None
            if domain_randomization is None
            else DomainRandomizer(self._env.model, self._env.data, domain_randomization)
        )
        self._keys = {name: _obs_key(name) for name in self._env.observation_space}
        self._reset_clusters: list[np.ndarray] = []
        self._random_reset_prob = 1.0
        self._curriculum_rng = np.random.default_rng()
        self._make_specs()

    @property
    def task(self) -> ManipulationEnv:
        """The wrapped gymnasium task."""
        return self._env

    def _make_specs(self) -> None:
        obs = Composite(shape=())
        for name, space in self._env.observation_space.items():
            dtype = torch.uint8 if space.dtype == np.uint8 else torch.float32
            if dtype is torch.uint8:
                spec = Bounded(0, 255, shape=space.shape, dtype=torch.uint8, device=self.device)
            else:
                spec = Unbounded(shape=space.shape, dtype=dtype, device=self.device)
            obs[self._keys[name]] = spec
        n_stages = self._env.stages.num_stages
        self.observation_spec = Composite(
            observation=obs["observation"],
            state=Unbounded(shape=(self._env.state_size,), dtype=torch.float64, device=self.device),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            stage=Bounded(0, n_stages - 1, shape=(1,), dtype=torch.int64, device=self.device),
            shape=(),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
        )

    def _output(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {"observation": {}}
        for name, value in obs.items():
            key = self._keys[name]
            node = out["observation"]
            for part in key[1:-1]:
                node = node.setdefault(part, {})
            node[key[-1]] = torch.from_numpy(value)
        out["state"] = torch.from_numpy(self._env.get_state())
        out["success"] = torch.tensor([info["success"]])
        out["stage"] = torch.tensor([info["stage"]], dtype=torch.int64)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        obs, reward, terminated, truncated, info = self._env.step(action)
        out = self._output(obs, info)
        out["reward"] = torch.tensor([reward], dtype=torch.float32)
        out["terminated"] = torch.tensor([terminated])
        out["truncated"] = torch.tensor([truncated])
        out["done"] = torch.tensor([terminated or truncated])
        return self._tensordict(out)

    def _tensordict(self, out: dict[str, Any]) -> TensorDictBase:
        # the tensors are built on the CPU: only a non-CPU env pays for a device transfer
        if self.device is None or self.device.type == "cpu":
            return TensorDict(out, batch_size=())
        return TensorDict(out, batch_size=()).to(self.device)

    def _reset(
        self, tensordict: TensorDictBase | None = None, *, state: Any = None, **kwargs: Any
    ) -> TensorDictBase:
        rng = self._curriculum_rng
        if state is None and self._reset_clusters and rng.random() >= self._random_reset_prob:
            cluster = self._reset_clusters[rng.integers(len(self._reset_clusters))]
            state = cluster[rng.integers(len(cluster))]
        options = None if state is None else {"state": _as_numpy(state)}
        if self._randomizer is not None:
            self._randomizer.randomize()
        obs, info = self._env.reset(options=options)
        out = self._output(obs, info)
        false = torch.zeros(1, dtype=torch.bool)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return self._tensordict(out)

    def _set_seed(self, seed: int | None) -> None:
        self._env.reset(seed=seed)
        self._curriculum_rng = np.random.default_rng(seed)
        if self._randomizer is not None:
            self._randomizer.seed(seed)

    def set_reset_states(
        self, clusters: Sequence[np.ndarray] | None, random_reset_prob: float = 0.0
    ) -> None:
        """Start episodes from stored states: Zhu et al.'s demonstration curriculum.

        With probability ``random_reset_prob`` (their epsilon) an episode starts from the
        task's random initial distribution; otherwise a cluster (e.g. the demonstration
        states of one task stage) is chosen uniformly and a state uniformly within it.
        ``None`` restores random resets only.
        """
        if not 0.0 <= random_reset_prob <= 1.0:
            raise ValueError(f"random_reset_prob must be in [0, 1], got {random_reset_prob}")
        self._reset_clusters = [] if clusters is None else [
            np.asarray(_as_numpy(c), dtype=np.float64).reshape(-1, self._env.state_size)
            for c in clusters
        ]
        if any(len(c) == 0 for c in self._reset_clusters):
            raise ValueError("every reset-state cluster needs at least one state")
        self._random_reset_prob = random_reset_prob if self._reset_clusters else 1.0

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)


def _as_numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def make_env(
    name: str,
    num_envs: int = 1,
    *,
    obs_mode: str = "low_dim",
    horizon: int | None = None,
    reward: str = "sparse",
    seed: int | None = None,
    parallel: bool = False,
    image_size: int = 84,
    device: str | torch.device = "cpu",
    dataset_type: str | None = None,
    **task_kwargs: Any,
) -> TransformedEnv:
    """A TorchRL env for a tabletop task (or ``"jaco/<task>"``), batched when ``num_envs > 1``.

    Wraps :class:`ManipulationTorchEnv` (``SerialEnv``, or ``ParallelEnv`` when
    ``parallel=True``) with ``StepCounter(max_steps=horizon)`` and ``InitTracker``.
    ``horizon`` defaults to robomimic Table 5 (400; 500 when ``dataset_type`` is an MH
    type; Stack 500). Reset to stored states with :func:`reset_to_state`.

    Examples:
        >>> env = make_env("Lift", num_envs=2, seed=0)
        >>> td = env.rollout(5)
        >>> td["next", "success"].shape
        torch.Size([2, 5, 1])
    """
    if name.startswith("jaco/"):
        from manipagents.envs.jaco import make_jaco_env

        return make_jaco_env(
            name, num_envs, obs_mode=obs_mode, horizon=horizon, reward=reward, seed=seed,
            parallel=parallel, image_size=image_size, device=device, **task_kwargs,
        )
    task = resolve_task(name)
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    create = functools.partial(
        ManipulationTorchEnv, task, device=device, obs_mode=obs_mode, reward=reward,
        image_size=image_size, **task_kwargs,
    )
    if num_envs == 1:
        base: EnvBase = create()
    elif parallel:
        base = ParallelEnv(num_envs, create, device=device)
    else:
        base = SerialEnv(num_envs, create, device=device)
    horizon = default_horizon(task, dataset_type) if horizon is None else int(horizon)
    env = TransformedEnv(base, Compose(StepCounter(max_steps=horizon), InitTracker()))
    if seed is not None:
        env.set_seed(seed)
    return env


def reset_to_state(env: EnvBase, state: Any) -> TensorDictBase:
    """Reset ``env`` (single or batched) to flat simulator states.

    ``state`` is ``[state_size]`` for a single env or ``[num_envs, state_size]`` for a
    batched one (e.g. the ``"state"`` entries of a dataset's frames).
    """
    state = torch.as_tensor(_as_numpy(state), dtype=torch.float64)
    if env.batch_size == torch.Size([]):
        return env.reset(state=state)
    if state.shape[:-1] != env.batch_size:
        raise ValueError(
            f"state must have shape {(*env.batch_size, state.shape[-1])} for this env, "
            f"got {tuple(state.shape)}"
        )
    return env.reset(list_of_kwargs=[{"state": s} for s in state.reshape(-1, state.shape[-1])])


def can_render_offscreen(task: str = "Lift") -> bool:
    """Whether MuJoCo renders camera observations here (an EGL/OSMesa context can be made).

    Examples:
        >>> isinstance(can_render_offscreen(), bool)
        True
    """
    try:
        env = make_env(task, obs_mode="all", image_size=32)
    except RuntimeError:
        return False
    try:
        env.reset()
        return True
    except RuntimeError:
        return False
    finally:
        env.close()
