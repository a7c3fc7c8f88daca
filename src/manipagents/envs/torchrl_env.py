"""TorchRL environments for the tabletop tasks: nested keys, batching, horizon, state resets.

The gymnasium tasks emit flat names (`robot0_eef_pos`, `agentview_image`); the TorchRL
env puts them under the keys our datasets use: `("observation", "robot0_eef_pos")`,
`("observation", "images", "agentview")`, plus `"state"` (flat simulator state),
`"success"` ([1] bool) and `"stage"` ([1] int64), which appear under `"next"` after
a step.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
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
from manipagents.envs.curriculum import DemoCurriculumReset, draw_start
from manipagents.envs.registry import TASKS, default_horizon, resolve_task
from manipagents.envs.transforms.domain_randomization import DomainRandomizationConfig, DomainRandomizer

__all__ = ["ManipulationTorchEnv", "make_env", "wrap_env", "reset_to_state", "can_render_offscreen"]

_IMAGE_SUFFIX = "_image"
_CPU = torch.device("cpu")


def _obs_key(name: str) -> tuple[str, ...]:
    if name.endswith(_IMAGE_SUFFIX):
        return ("observation", "images", name.removesuffix(_IMAGE_SUFFIX))
    return ("observation", name)


class ManipulationTorchEnv(EnvBase):
    """A `ManipulationEnv` task as a TorchRL `EnvBase`, one task or `num_envs` of them.

    Args:
        task: task name (see [`resolve_task`][manipagents.envs.registry.resolve_task]).
        num_envs: `None` for one unbatched task (batch size `[]`); an int for that many
            tasks stepped one after the other in this process, batch size `[num_envs]`.
            Seeded alike, the batch gives exactly what `SerialEnv(num_envs, ...)` of
            unbatched envs gives, without its per-sub-env TensorDict traffic.
        device: device of the output tensors.
        domain_randomization: a `DomainRandomizationConfig` to re-sample colours, lights,
            camera pose and dynamics before every reset (Zhu et al. App. B); it runs in the
            process that owns the model, so it works in `ParallelEnv` workers and is seeded
            by `set_seed`.
        curriculum: a [`DemoCurriculumReset`][manipagents.envs.curriculum.DemoCurriculumReset]
            for this task: plain resets start from its demonstration states (see
            `set_reset_states`). Passed here it reaches `ParallelEnv` workers with the
            env-creating function.
        horizon: cut episodes at this many steps, counting them in the env itself: the
            outputs gain `"step_count"` and `"is_init"`, equal to what TorchRL's
            `StepCounter(max_steps=horizon)` and `InitTracker()` write (a step at the
            horizon is truncated), without their per-step TensorDict work. `None`: no
            counting (wrap the env in those transforms, as `wrap_env` does).
        **task_kwargs: forwarded to the task class (`obs_mode`, `reward`, `image_size`,
            `extra_obs`, `terminate_on_success`...).

    `reset(state=s)` starts from the flat simulator state `s` (`[state_size]`, or
    `[num_envs, state_size]` for a batch); `reset(list_of_kwargs=[{"state": s_i}, ...])`
    gives one state per task, as for `SerialEnv`. A `"_reset"` mask in the input resets
    only the tasks it marks.

    Every step writes the outputs of all tasks into preallocated arrays and wraps copies
    of them in one TensorDict, built without per-leaf checks (one tensor per key rather
    than one per task or per scalar, already on the env's device).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = ManipulationTorchEnv("Lift")
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "observation", "object"].shape
        torch.Size([3, 10])
        >>> batch = ManipulationTorchEnv("Lift", num_envs=4)
        >>> batch.rollout(3)["next", "reward"].shape
        torch.Size([4, 3, 1])
    """

    def __init__(
        self,
        task: str,
        *,
        num_envs: int | None = None,
        device: str | torch.device = "cpu",
        domain_randomization: DomainRandomizationConfig | None = None,
        curriculum: DemoCurriculumReset | None = None,
        horizon: int | None = None,
        **task_kwargs: Any,
    ) -> None:
        if num_envs is not None and num_envs < 1:
            raise ValueError(f"num_envs must be None (one unbatched task) or at least 1, got {num_envs}")
        if horizon is not None and horizon < 1:
            raise ValueError(f"horizon must be None (no step counting) or at least 1, got {horizon}")
        self.horizon = horizon
        batch_size = torch.Size([] if num_envs is None else [num_envs])
        super().__init__(device=device, batch_size=batch_size)
        self.task_name = resolve_task(task)
        self.task_kwargs = dict(task_kwargs)
        self._tasks: list[ManipulationEnv] = [
            TASKS[self.task_name](**task_kwargs) for _ in range(num_envs or 1)
        ]
        self._randomizers = [
            None if domain_randomization is None
            else DomainRandomizer(t.model, t.data, domain_randomization)
            for t in self._tasks
        ]
        self._keys = {name: _obs_key(name) for name in self._tasks[0].observation_space}
        self._reset_clusters: list[np.ndarray] = []
        self._random_reset_prob = 1.0
        self._curriculum_rngs = [np.random.default_rng() for _ in self._tasks]
        self._make_specs()
        self._make_buffers()
        if curriculum is not None:
            if curriculum.task != self.task_name:
                raise ValueError(
                    f"the curriculum holds {curriculum.task} states but this env runs "
                    f"{self.task_name}; build the curriculum from {self.task_name} demonstrations"
                )
            self.set_reset_states(list(curriculum.clusters.values()), curriculum.eps)

    @property
    def task(self) -> ManipulationEnv:
        """The wrapped gymnasium task (unbatched envs; see `tasks` for a batch)."""
        if self.batch_size:
            raise RuntimeError(
                f"this env holds {len(self._tasks)} tasks (num_envs={len(self._tasks)}): "
                "use env.tasks[i]"
            )
        return self._tasks[0]

    @property
    def tasks(self) -> tuple[ManipulationEnv, ...]:
        """The wrapped gymnasium tasks, one per batch row."""
        return tuple(self._tasks)

    def _make_specs(self) -> None:
        b = tuple(self.batch_size)
        template = self._tasks[0]
        obs = Composite(shape=b)
        for name, space in template.observation_space.items():
            if space.dtype == np.uint8:
                spec = Bounded(0, 255, shape=b + space.shape, dtype=torch.uint8, device=self.device)
            else:
                spec = Unbounded(shape=b + space.shape, dtype=torch.float32, device=self.device)
            obs[self._keys[name]] = spec
        n_stages = template.stages.num_stages
        flag = functools.partial(Categorical, 2, shape=b + (1,), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(
            observation=obs["observation"],
            state=Unbounded(shape=b + (template.state_size,), dtype=torch.float64, device=self.device),
            success=flag(),
            stage=Bounded(0, n_stages - 1, shape=b + (1,), dtype=torch.int64, device=self.device),
            shape=b,
        )
        if self.horizon is not None:  # the specs StepCounter and InitTracker add
            self.observation_spec["step_count"] = Bounded(
                0, torch.iinfo(torch.int64).max, shape=b + (1,), dtype=torch.int64, device=self.device
            )
            self.observation_spec["is_init"] = flag()
        self.action_spec = Bounded(-1.0, 1.0, shape=b + (7,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=b + (1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=b)

    def _make_buffers(self) -> None:
        """Arrays the tasks write their outputs into, one row per task."""
        b = tuple(self.batch_size)
        template = self._tasks[0]
        self._obs = {
            name: np.zeros(b + space.shape, dtype=space.dtype)
            for name, space in template.observation_space.items()
        }
        self._state = np.zeros(b + (template.state_size,))
        self._success = np.zeros(b + (1,), dtype=bool)
        self._stage = np.zeros(b + (1,), dtype=np.int64)
        self._reward = np.zeros(b + (1,), dtype=np.float32)
        self._terminated = np.zeros(b + (1,), dtype=bool)
        self._truncated = np.zeros(b + (1,), dtype=bool)
        self._not_done = np.zeros(b + (1,), dtype=bool)
        self._step_count = np.zeros(b + (1,), dtype=np.int64)
        self._is_init = np.zeros(b + (1,), dtype=bool)
        self._groups: dict[tuple[str, ...], list[tuple[str, str]]] = {}
        for name, key in self._keys.items():
            self._groups.setdefault(key[1:-1], []).append((key[-1], name))
        # views of the arrays with one leading row per task (row 0 of an unbatched env is the whole array)
        n = len(self._tasks)
        self._task_numbers = np.arange(n)
        self._task_obs = {name: a.reshape((n, *a.shape[len(b):])) for name, a in self._obs.items()}
        self._task_out = {
            name: getattr(self, f"_{name}").reshape(n, -1)
            for name in ("state", "success", "stage", "reward", "terminated", "truncated", "step_count", "is_init")
        }

    def _write(
        self, tasks: slice | list[int], obs: Sequence[dict[str, np.ndarray]], infos: Sequence[dict[str, Any]]
    ) -> None:
        """Write the observations and infos of the tasks `tasks` selects (in that order) into their rows,
        one assignment per output array, and read their simulator states."""
        for name, rows in self._task_obs.items():
            rows[tasks] = [o[name] for o in obs]
        out = self._task_out
        for i in self._task_numbers[tasks]:
            self._tasks[i].get_state(out=out["state"][i])
        out["success"][tasks, 0] = [info["success"] for info in infos]
        out["stage"][tasks, 0] = [info["stage"] for info in infos]

    def _emit(
        self, terminated: np.ndarray, truncated: np.ndarray, reward: np.ndarray | None = None
    ) -> TensorDictBase:
        """One TensorDict holding copies of the output arrays.

        Built with `TensorDict._new_unsafe`, which skips the per-leaf checks of the public
        constructor: every leaf is a fresh tensor of this env's batch size, made here.
        """

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(array.copy())

        observation: dict[str, Any] = {leaf: tensor(self._obs[name]) for leaf, name in self._groups[()]}
        images = self._groups.get(("images",))
        if images:
            observation["images"] = {leaf: tensor(self._obs[name]) for leaf, name in images}
        out = {
            "observation": observation,
            "state": tensor(self._state),
            "success": tensor(self._success),
            "stage": tensor(self._stage),
            "terminated": tensor(terminated),
            "truncated": tensor(truncated),
            "done": torch.from_numpy(terminated | truncated),
        }
        if reward is not None:
            out["reward"] = tensor(reward)
        if self.horizon is not None:
            out["step_count"] = tensor(self._step_count)
            out["is_init"] = tensor(self._is_init)
        # a TensorDict without a device would be cast leaf by leaf when EnvBase.step
        # nests it under "next" of the (device-bound) input
        td = TensorDict._new_unsafe(out, batch_size=self.batch_size, device=_CPU)
        return td if self.device == _CPU else td.to(self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").detach().numpy(force=True).reshape(len(self._tasks), -1)
        obs, reward, terminated, truncated, infos = zip(*(task.step(a) for task, a in zip(self._tasks, actions)))
        self._write(slice(None), obs, infos)
        out = self._task_out
        out["reward"][:, 0] = reward
        out["terminated"][:, 0] = terminated
        out["truncated"][:, 0] = truncated
        if self.horizon is not None:
            self._step_count += 1
            self._truncated |= self._step_count >= self.horizon
            self._is_init[...] = False
        return self._emit(self._terminated, self._truncated, self._reward)

    def _reset(
        self,
        tensordict: TensorDictBase | None = None,
        *,
        state: Any = None,
        list_of_kwargs: Sequence[dict[str, Any]] | None = None,
        **kwargs: Any,
    ) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"reset got unexpected keyword arguments {sorted(kwargs)}; it takes state=")
        states = self._requested_states(state, list_of_kwargs)
        mask = None if tensordict is None or not self.batch_size else tensordict.get("_reset", None)
        tasks = self._task_numbers.tolist() if mask is None else mask.reshape(-1).nonzero().flatten().tolist()
        self._is_init[...] = False
        outputs = []
        for i in tasks:
            start = states[i]
            if start is None:  # the demonstration curriculum (Zhu et al. Sec. III-B2), from task i's own generator
                start = draw_start(self._curriculum_rngs[i], self._reset_clusters, self._random_reset_prob)
            if self._randomizers[i] is not None:
                self._randomizers[i].randomize()
            outputs.append(self._tasks[i].reset(options=None if start is None else {"state": start}))
        if tasks:
            self._write(tasks, *zip(*outputs))
            self._task_out["step_count"][tasks] = 0
            self._task_out["is_init"][tasks] = True
        return self._emit(self._not_done, self._not_done)

    def _requested_states(
        self, state: Any, list_of_kwargs: Sequence[dict[str, Any]] | None
    ) -> list[np.ndarray | None]:
        """The start state asked for each task (`None`: random or curriculum)."""
        n = len(self._tasks)
        if list_of_kwargs is not None:
            if state is not None or len(list_of_kwargs) != n:
                raise ValueError(
                    f"list_of_kwargs must hold one dict per task ({n}) and replaces state=, "
                    f"got {len(list_of_kwargs)} dicts"
                )
            return [None if kw.get("state") is None else _as_numpy(kw["state"]) for kw in list_of_kwargs]
        if state is None:
            return [None] * n
        state = _as_numpy(state)
        if not self.batch_size:
            return [state]
        if state.shape[:1] != (n,):
            raise ValueError(
                f"state for a batch of {n} {self.task_name} tasks must have shape "
                f"({n}, state_size), got {state.shape}"
            )
        return list(state)

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed task `i` with the seed `SerialEnv` gives its `i`-th sub-env; return the next seed."""
        for i in range(len(self._tasks)):
            self._seed_task(i, seed)
            if seed is not None and not static_seed:
                seed = seed_generator(seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:
        self.set_seed(seed)

    def _seed_task(self, i: int, seed: int | None) -> None:
        self._tasks[i].reset(seed=seed)
        self._curriculum_rngs[i] = np.random.default_rng(seed)
        if self._randomizers[i] is not None:
            self._randomizers[i].seed(seed)

    def set_reset_states(
        self, clusters: Sequence[np.ndarray] | None, random_reset_prob: float = 0.0
    ) -> None:
        """Start episodes from stored states: Zhu et al.'s demonstration curriculum (Sec. III-B2).

        With probability `random_reset_prob` (their epsilon) an episode starts from the
        task's random initial distribution; otherwise a cluster (e.g. the demonstration
        states of one task stage) is chosen uniformly and a state uniformly within it.
        Each task of a batch draws from its own generator, seeded by `set_seed`. `None`
        restores random resets only.
        """
        if not 0.0 <= random_reset_prob <= 1.0:
            raise ValueError(f"random_reset_prob must be in [0, 1], got {random_reset_prob}")
        size = self._tasks[0].state_size
        self._reset_clusters = [] if clusters is None else [
            np.asarray(_as_numpy(c), dtype=np.float64) for c in clusters
        ]
        for cluster in self._reset_clusters:
            if cluster.ndim != 2 or cluster.shape[-1] != size:
                shape = cluster.shape
                self._reset_clusters = []
                raise ValueError(
                    f"reset states must have shape (n, {size}): the {self.task_name} simulator "
                    f"state has {size} values, got states of shape {shape}"
                )
            if len(cluster) == 0:
                self._reset_clusters = []
                raise ValueError("every reset-state cluster needs at least one state")
        self._random_reset_prob = random_reset_prob if self._reset_clusters else 1.0

    def close(self, *, raise_if_closed: bool = True) -> None:
        for task in self._tasks:
            task.close()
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
    """A TorchRL env for a tabletop task (or `"jaco/<task>"`), batched when `num_envs > 1`.

    Wraps `ManipulationTorchEnv` through `wrap_env`: with `num_envs > 1` one batched
    `ManipulationTorchEnv(num_envs=...)` steps the tasks in this process (equal, step for
    step, to a `SerialEnv` of single tasks), or a `ParallelEnv` of single tasks when
    `parallel=True`. The tasks count their steps and cut episodes at `horizon` themselves
    (`ManipulationTorchEnv(horizon=...)`: the `"step_count"` and `"is_init"` of `StepCounter`
    and `InitTracker`); the returned `TransformedEnv` starts with no transform, for
    `append_transform`. `horizon` defaults to the horizon table
    ([`default_horizon`][manipagents.envs.default_horizon]: robomimic Table 5, 400; 500 when
    `dataset_type` is an MH type; Stack 500; Jaco 250). Reset to stored states with
    `reset_to_state`.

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
    create = functools.partial(
        ManipulationTorchEnv, task, device=device, obs_mode=obs_mode, reward=reward, image_size=image_size,
        horizon=default_horizon(task, dataset_type) if horizon is None else horizon, **task_kwargs,
    )
    if num_envs > 1 and not parallel:
        # one env steps the tasks in this process with batch size [num_envs]: the output of
        # a SerialEnv of single tasks, without its per-sub-env TensorDict work
        create, num_envs = functools.partial(create, num_envs=num_envs), 1
    return wrap_env(create, num_envs, horizon=None, seed=seed, parallel=parallel, device=device)


def wrap_env(
    create: Callable[[], EnvBase],
    num_envs: int = 1,
    *,
    horizon: int | None,
    seed: int | None = None,
    parallel: bool = False,
    device: str | torch.device = "cpu",
) -> TransformedEnv:
    """The one wrapping of every task's env: `num_envs` copies of `create()` (one env, a
    `SerialEnv`, or a `ParallelEnv` with `parallel=True`) in a `TransformedEnv`, seeded
    when `seed` is given. Every wrapped env emits `"step_count"` and `"is_init"`: with a
    `horizon`, `StepCounter` cuts episodes at `horizon` steps and `InitTracker` marks
    their starts; with `horizon=None` the created envs do both themselves
    (`ManipulationTorchEnv(horizon=...)`) and the wrapping adds no transform.

    Examples:
        >>> env = wrap_env(lambda: ManipulationTorchEnv("Lift"), 2, horizon=3, seed=0)
        >>> env.rollout(5, break_when_any_done=False)["next", "truncated"][:, 2].all().item()
        True
        >>> counted = wrap_env(lambda: ManipulationTorchEnv("Lift", horizon=3), 2, horizon=None, seed=0)
        >>> counted.rollout(5, break_when_any_done=False)["next", "step_count"][0, :, 0].tolist()
        [1, 2, 3, 1, 2]
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    if num_envs == 1:
        base: EnvBase = create()
    else:
        base = (ParallelEnv if parallel else SerialEnv)(num_envs, create, device=device)
    counted = [key in base.observation_spec.keys() for key in ("step_count", "is_init")]
    if horizon is None and not all(counted):
        raise ValueError(
            f"horizon=None keeps the created env's own step counting, but {type(base).__name__} "
            "emits no 'step_count' / 'is_init': pass horizon=<steps> (StepCounter + InitTracker), "
            "or create envs that count their steps (e.g. ManipulationTorchEnv(..., horizon=<steps>))"
        )
    if horizon is not None and any(counted):
        raise ValueError(
            f"the created env already counts its steps (it emits 'step_count' / 'is_init'); pass "
            f"horizon=None rather than horizon={horizon}, which would add a second StepCounter"
        )
    transforms = [] if horizon is None else [StepCounter(max_steps=int(horizon)), InitTracker()]
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def reset_to_state(env: EnvBase, state: Any) -> TensorDictBase:
    """Reset `env` (single or batched) to flat simulator states.

    `state` is `[state_size]` for a single env or `[num_envs, state_size]` for a
    batched one (e.g. the `"state"` entries of a dataset's frames).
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
