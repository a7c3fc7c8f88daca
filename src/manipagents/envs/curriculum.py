"""Demonstration states as a reset curriculum (Zhu et al. 2018, Sec. III-B2 and App. C).

The stored simulator states of a demonstration dataset are clustered by the task's stage
function (App. C: a state belongs to the highest stage whose condition it meets). At
every reset, with probability `eps` an episode starts from the task's random initial
state; otherwise a cluster is chosen uniformly and the episode starts from a state drawn
uniformly within it:

    P(start = random) = eps,   P(start = s) = (1 - eps) / K / |C_k|  for s in cluster C_k.

[`DemoCurriculumReset`][manipagents.envs.curriculum.DemoCurriculumReset] holds the
clusters; the env does the draws. Pass it as `curriculum=` to `make_env` (or to
`ManipulationTorchEnv`): the env-creating function receives it, so every task of a batch,
every `SerialEnv` sub-env and every `ParallelEnv` worker process installs it with
`ManipulationTorchEnv.set_reset_states` when it is built, and each task draws from its
own generator, seeded by `env.set_seed(seed)` (the same seed gives the same sequence of
starts; the tasks of a batch get different seeds, so they draw independently).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manipagents.data import LeRobotSource, load_lerobot
from manipagents.data.errors import DatasetError
from manipagents.envs.base import ManipulationEnv
from manipagents.envs.registry import TASKS, resolve_task

__all__ = ["DemoCurriculumReset", "draw_start"]

STATE_KEY = "state"


def _stage_clusters(env: ManipulationEnv, states: np.ndarray) -> dict[int, np.ndarray]:
    """Group flat simulator states by their stage (`env.stage()` after restoring each),
    `stage -> [n_k, state_size]` for the stages that occur."""
    stages = np.empty(len(states), dtype=np.int64)
    for i, state in enumerate(states):
        env.set_state(state)
        stages[i] = env.stage()
    return {int(k): states[stages == k] for k in np.unique(stages)}


def draw_start(
    rng: np.random.Generator, clusters: Sequence[np.ndarray], random_start_prob: float
) -> np.ndarray | None:
    """One episode's start (Zhu et al. Sec. III-B2): `None` (the task's random initial
    state) with probability `random_start_prob` or when there are no clusters, else a state
    drawn uniformly from a uniformly chosen cluster.

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> draw_start(rng, [np.zeros((1, 3))], 0.0)
        array([0., 0., 0.])
        >>> draw_start(rng, [np.zeros((1, 3))], 1.0) is None
        True
    """
    if not clusters or rng.random() < random_start_prob:
        return None
    cluster = clusters[rng.integers(len(clusters))]
    return cluster[rng.integers(len(cluster))]


@dataclass(frozen=True)
class DemoCurriculumReset:
    """Demonstration states clustered by task stage, to reset episodes from (Zhu et al. Sec. III-B2).

    Attributes:
        task: the task the states belong to (a registry name such as `"Lift"`).
        clusters: `stage -> [n_k, state_size]` float64 simulator states; a reset picks one
            of these clusters uniformly, then a state uniformly within it.
        eps: probability of a random initial state instead (their epsilon).

    Build it from a dataset with `from_dataset`, then hand it to the env:

        >>> import numpy as np
        >>> from manipagents.envs import Lift, make_env
        >>> task = Lift()
        >>> _ = task.reset(seed=0)
        >>> curriculum = DemoCurriculumReset("Lift", {0: task.get_state()[None]}, eps=0.0)
        >>> env = make_env("Lift", num_envs=2, seed=0, curriculum=curriculum)
        >>> bool((env.reset()["state"] == curriculum.clusters[0][0]).all())
        True
    """

    task: str
    clusters: Mapping[int, np.ndarray]
    eps: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "task", resolve_task(self.task))
        if not 0.0 <= self.eps <= 1.0:
            raise ValueError(f"eps (the probability of a random start) must be in [0, 1], got {self.eps}")
        clusters = {int(k): np.asarray(v, dtype=np.float64) for k, v in self.clusters.items()}
        if not clusters or any(c.ndim != 2 or len(c) == 0 for c in clusters.values()):
            raise ValueError(
                "clusters must map each stage to a non-empty [n, state_size] array of states, got "
                f"{ {k: c.shape for k, c in clusters.items()} }"
            )
        object.__setattr__(self, "clusters", dict(sorted(clusters.items())))

    @property
    def state_size(self) -> int:
        """Values per stored simulator state."""
        return next(iter(self.clusters.values())).shape[-1]

    @classmethod
    def from_dataset(
        cls, dataset: str | Path | LeRobotSource, *, eps: float, task: str | None = None
    ) -> DemoCurriculumReset:
        """Cluster every stored state of a demonstration dataset by its stage.

        Args:
            dataset: a LeRobot dataset folder (opened with
                [`load_lerobot`][manipagents.data.load_lerobot]) or an opened source. Its
                frames must hold the simulator state before each action (feature
                `"state"`, as written by `manipagents.envs.collect`).
            eps: probability of a random initial state.
            task: the task the states belong to; by default the one recorded in the
                dataset's metadata (`meta["env"]["name"]`).

        Raises:
            DatasetError: the dataset holds no simulator states, names no task, or its
                states do not fit the task's simulator.
        """
        source = dataset if isinstance(dataset, LeRobotSource) else load_lerobot(dataset)
        if STATE_KEY not in source.features:
            raise DatasetError(
                f"{source.root}: the demonstration curriculum needs the simulator state of every "
                f"frame, but the dataset has no {STATE_KEY!r} feature (it has "
                f"{sorted(source.features)}); collect demonstrations with manipagents.envs.collect, "
                "which stores them"
            )
        if task is None:
            task = source.meta.get("env", {}).get("name")
            if task is None:
                raise DatasetError(
                    f"{source.root}: the dataset's metadata names no task (meta['env']['name']); "
                    "pass task= to say which task its states belong to"
                )
        task = resolve_task(task)
        states = source.as_tensordict().get(STATE_KEY).numpy().astype(np.float64)
        env = TASKS[task]()
        try:
            if states.shape[-1] != env.state_size:
                raise DatasetError(
                    f"{source.root}: its {STATE_KEY!r} feature has {states.shape[-1]} values per "
                    f"frame but the {task} simulator state has {env.state_size}; these "
                    f"demonstrations are not {task} states"
                )
            clusters = _stage_clusters(env, states)
        finally:
            env.close()
        return cls(task, clusters, eps)
