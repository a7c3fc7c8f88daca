"""Collect scripted demonstrations as a LeRobot v3.0 dataset (`manipagents collect`).

Dataset recipes (robomimic App. B.1):

* `ph` / `better` / `okay` / `worse`: every episode by one operator of that profile.
* `mh`: six operators, two of each quality (better, okay, worse), equal shares of the
  episodes; filter keys `better`, `okay`, `worse` and their pairs `okay_better`,
  `worse_better`, `worse_okay`.
* `paired`: for each initial state one success (proficient operator) and one failure
  (the same operator throws the object out of the workspace), adjacent episodes
  (robomimic's Can-Paired, Sec. 4.2).
* `mg`: machine-generated-like rollouts of fixed length 150 from policies of graded
  competence (robomimic trained 5 SAC checkpoints for Lift and 13 for Can), mostly
  failures, noisy in every action dimension like a stochastic RL policy; episodes do not
  stop at success.

Human-like recipes keep successful demonstrations only, as robomimic's human datasets
do: a failed rollout is redone from a new initial state (`info["attempt"]` counts the
redos). Each episode's `info` records `profile`, `operator` (its group),
`success` (the task succeeded at some step), `length`, `seed` (of the initial
state) and `attempt`, plus `competence` (mg) or `pair` (paired); the dataset's meta records
the `recipe_version` (`RECIPE_VERSIONS`). Every recipe gets `20_percent` / `50_percent` filter keys, sampled uniformly
within each operator (pairs kept together), and a 90/10 train/valid split stratified the
same way. Per-episode seeds derive from the master seed and the episode index, so the
same seed gives the same dataset whatever the number of workers.

Features: `observation.<name>` for every observation (images as
`observation.images.<camera>`), `action`, `state` (flat simulator state before the
action), `next.reward` (sparse success reward), `next.success`, `next.stage`,
`next.terminated` (= success, robomimic's "done"), `next.truncated` (last frame of an
episode that did not succeed) and `next.done` (either).
"""

from __future__ import annotations

import argparse
import multiprocessing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock

from manipagents.data.splits import make_splits
from manipagents.envs.base import ManipulationEnv
from manipagents.envs.demonstrators import make_demonstrator, mg_profile
from manipagents.envs.demonstrators.profiles import PROFILES, QUALITIES
from manipagents.envs.registry import TASKS, default_horizon, resolve_task

__all__ = ["collect_dataset", "cached_demonstrations", "recipe_version", "RECIPE_VERSIONS", "add_collect_arguments", "run_collect", "plan_episodes", "EpisodeSpec", "RECIPES"]

RECIPES = ("ph", "better", "okay", "worse", "mh", "paired", "mg")
# Bumped when a recipe's data changes; cached datasets of an older version are collected again.
# mg 2: the operators' rotation commands are noisy too.
RECIPE_VERSIONS = {"mg": 2}
MG_LENGTH = 150
MG_CHECKPOINTS = {"Lift": 5, "PickPlaceCan": 13}
MG_TOP_COMPETENCE = 0.75
MAX_REDOS = 20
FPS = 20
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]


@dataclass(frozen=True)
class EpisodeSpec:
    """What one episode of a recipe is: who demonstrates, from which initial state."""

    index: int
    group: str  # the operator (or checkpoint / pair half) the episode belongs to
    profile: str  # profile name recorded in the dataset
    operator: int | None
    competence: float | None
    pair: int | None
    seed: int
    max_steps: int
    fixed_length: bool
    keep_failures: bool


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def plan_episodes(task: str, recipe: str, episodes: int, seed: int = 0) -> list[EpisodeSpec]:
    """The episode plan of a recipe (deterministic in `seed`)."""
    task = resolve_task(task)
    if recipe not in RECIPES:
        raise ValueError(f"unknown profile/recipe {recipe!r}; expected one of {RECIPES}")
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    horizon = default_horizon(task, recipe)
    specs: list[EpisodeSpec] = []

    def add(group: str, profile: str, *, operator=None, competence=None, pair=None, state_index=None,
            fixed=False, keep=False, max_steps=horizon) -> None:
        index = len(specs)
        state_index = index if state_index is None else state_index
        specs.append(EpisodeSpec(index, group, profile, operator, competence, pair,
                                 _seed(seed, state_index), max_steps, fixed, keep))

    if recipe in PROFILES:
        for _ in range(episodes):
            add(recipe, recipe)
    elif recipe == "mh":
        operators = [(quality, k) for quality in QUALITIES for k in range(2)]
        for i in range(episodes):
            quality, k = operators[i % len(operators)]
            add(f"{quality}_{k}", quality, operator=k)
    elif recipe == "paired":
        if task == "Lift":
            raise ValueError("the paired recipe needs a task that succeeds after the grasp (not Lift)")
        if episodes % 2:
            raise ValueError(f"the paired recipe needs an even number of episodes, got {episodes}")
        for pair in range(episodes // 2):
            add("paired", "ph", pair=pair, state_index=2 * pair)
            add("paired", "toss", pair=pair, state_index=2 * pair, keep=True)
    else:  # mg
        checkpoints = MG_CHECKPOINTS.get(task, 5)
        levels = np.linspace(0.0, MG_TOP_COMPETENCE, checkpoints)
        for i in range(episodes):
            k = i * checkpoints // episodes
            add(f"checkpoint_{k}", "mg", competence=float(levels[k]), fixed=True, keep=True,
                max_steps=MG_LENGTH)
    return specs


# ---------------------------------------------------------------------------- rollouts
_ENVS: dict[tuple, ManipulationEnv] = {}


def _env(task: str, obs_mode: str, image_size: int, terminate: bool) -> ManipulationEnv:
    key = (task, obs_mode, image_size, terminate)
    if key not in _ENVS:
        _ENVS[key] = TASKS[task](obs_mode=obs_mode, image_size=image_size, terminate_on_success=terminate)
    return _ENVS[key]


def _rollout_once(
    task: str, env_obs: str, image_size: int, spec: EpisodeSpec, attempt: int, action_dropping: float
) -> tuple[dict, bool]:
    env = _env(task, env_obs, image_size, not spec.fixed_length)
    env_seed = spec.seed if attempt == 0 else _seed(spec.seed, attempt)
    obs, info = env.reset(seed=env_seed)
    drops = np.random.default_rng(_seed(env_seed, 2))
    executed = None
    profile = mg_profile(spec.competence) if spec.profile == "mg" else spec.profile
    operator = make_demonstrator(task, profile, seed=_seed(env_seed, 1), operator=spec.operator)
    operator.reset(obs)
    frames: dict[str, list] = {name: [] for name in obs}
    extra: dict[str, list] = {"action": [], "state": [], "reward": [], "success": [], "stage": []}
    ever_success = False
    for _ in range(spec.max_steps):
        state = env.get_state()
        action = operator.act(obs)
        for name, value in obs.items():
            frames[name].append(value)
        # Zhu et al. App. B.A: the command is executed with probability 1 - p, else the last executed one
        if executed is None or drops.random() >= action_dropping:
            executed = action
        obs, reward, terminated, _, info = env.step(executed)
        extra["action"].append(action)
        extra["state"].append(state)
        extra["reward"].append(reward)
        extra["success"].append(info["success"])
        extra["stage"].append(info["stage"])
        ever_success |= info["success"]
        if terminated or (operator.done and not spec.fixed_length):
            break
    return {**{k: np.stack(v) for k, v in frames.items()}, **{k: np.asarray(v) for k, v in extra.items()},
            "env_seed": env_seed}, ever_success


def _rollout(args: tuple[str, str, int, EpisodeSpec, float]) -> tuple[EpisodeSpec, dict, dict]:
    """One episode (worker entry point): redo failures unless the recipe keeps them."""
    task, env_obs, image_size, spec, action_dropping = args
    for attempt in range(MAX_REDOS + 1):
        data, success = _rollout_once(task, env_obs, image_size, spec, attempt, action_dropping)
        if success or spec.keep_failures:
            break
    length = len(data["action"])
    info = {
        "profile": spec.profile,
        "operator": spec.group,
        "success": bool(success),
        "length": int(length),
        "seed": int(data.pop("env_seed")),
        "attempt": attempt,
    }
    if spec.competence is not None:
        info["competence"] = spec.competence
    if spec.pair is not None:
        info["pair"] = spec.pair
    return spec, data, info


def _frames(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Rollout arrays -> LeRobot feature columns."""
    success = data["success"].astype(bool).reshape(-1, 1)
    truncated = np.zeros_like(success)
    truncated[-1] = not success[-1, 0]
    out = {
        "action": data["action"].astype(np.float32),
        "state": data["state"].astype(np.float64),
        "next.reward": data["reward"].astype(np.float32).reshape(-1, 1),
        "next.success": success,
        "next.stage": data["stage"].astype(np.int64).reshape(-1, 1),
        "next.terminated": success.copy(),
        "next.truncated": truncated,
        "next.done": success | truncated,
    }
    for name, value in data.items():
        if name in ("action", "state", "reward", "success", "stage"):
            continue
        out[_feature_name(name)] = value
    return out


def _feature_name(obs_name: str) -> str:
    if obs_name.endswith("_image"):
        return f"observation.images.{obs_name.removesuffix('_image')}"
    return f"observation.{obs_name}"


def _features(env: ManipulationEnv) -> dict[str, dict[str, Any]]:
    features: dict[str, dict[str, Any]] = {}
    for name, space in env.observation_space.items():
        if space.dtype == np.uint8:
            features[_feature_name(name)] = {
                "dtype": "video", "shape": tuple(space.shape), "names": ["height", "width", "channel"]
            }
        else:
            features[_feature_name(name)] = {"dtype": "float32", "shape": tuple(space.shape), "names": None}
    one = {"shape": (1,), "names": None}
    features.update(
        {
            "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
            "state": {"dtype": "float64", "shape": (env.state_size,), "names": None},
            "next.reward": {"dtype": "float32", **one},
            "next.success": {"dtype": "bool", **one},
            "next.stage": {"dtype": "int64", **one},
            "next.terminated": {"dtype": "bool", **one},
            "next.truncated": {"dtype": "bool", **one},
            "next.done": {"dtype": "bool", **one},
        }
    )
    return features


def _subsets(
    specs: Sequence[EpisodeSpec], recipe: str, seed: int
) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    """Filter keys and the train/valid split, both drawn within each operator group."""
    groups: dict[str, list[int]] = {}
    for spec in specs:
        groups.setdefault(spec.group, []).append(spec.index)
    # a pair's two episodes stay together: draw over pairs, then expand
    units: dict[str, list[list[int]]] = {}
    for name, members in groups.items():
        pairs: dict[int, list[int]] = {}
        for e in members:
            pairs.setdefault(specs[e].pair if specs[e].pair is not None else -1 - e, []).append(e)
        units[name] = list(pairs.values())
    rng = np.random.default_rng(_seed(seed, 7))
    filter_keys: dict[str, list[int]] = {}
    if recipe == "mh":
        for quality in QUALITIES:
            filter_keys[quality] = sorted(s.index for s in specs if s.profile == quality)
        for a, b in (("okay", "better"), ("worse", "better"), ("worse", "okay")):
            filter_keys[f"{a}_{b}"] = sorted(filter_keys[a] + filter_keys[b])
    for percent in (20, 50):
        chosen: list[int] = []
        for name in sorted(units):
            pool = units[name]
            n = max(1, int(round(percent / 100 * len(pool))))
            for k in rng.choice(len(pool), size=min(n, len(pool)), replace=False):
                chosen.extend(pool[int(k)])
        filter_keys[f"{percent}_percent"] = sorted(chosen)
    unit_ids = [u for name in sorted(units) for u in units[name]]
    unit_groups: dict[str, list[int]] = {}
    for i, unit in enumerate(unit_ids):
        unit_groups.setdefault(specs[unit[0]].group, []).append(i)
    unit_split = make_splits(len(unit_ids), unit_groups, seed=seed)
    splits = {name: sorted(e for i in idx for e in unit_ids[i]) for name, idx in unit_split.items()}
    return filter_keys, splits


# ---------------------------------------------------------------------------- entry points
def collect_dataset(
    task: str,
    profile: str,
    episodes: int,
    obs_mode: str,
    out: str | Path,
    workers: int = 1,
    seed: int = 0,
    image_mode: str = "video",
    show_progress: bool = True,
    *,
    image_size: int = 84,
    overwrite: bool = False,
    action_dropping: float = 0.0,
) -> Path:
    """Roll out a recipe's scripted operators and write a LeRobot v3.0 dataset at `out`.

    Args:
        task: task name (`"Lift"`, `"PickPlaceCan"`, `"NutAssemblySquare"`, `"Stack"`).
        profile: recipe (see the module docstring): `ph`, `better`, `okay`,
            `worse`, `mh`, `paired`, `mg`.
        episodes: number of episodes to write.
        obs_mode: `"low_dim"` or `"image"` (cameras *and* the low-dim observations).
        out: dataset folder.
        workers: processes rolling out episodes (the main process writes).
        seed: master seed.
        image_mode: `"video"` (mp4) or `"image"` (PNG) storage of camera frames.
        show_progress: tqdm progress bar.
        image_size: camera image height and width.
        overwrite: replace an existing dataset at `out`.
        action_dropping: the operators act through Zhu et al.'s action dropping (App. B.A):
            each commanded action reaches the simulator with probability `1 - p`,
            otherwise the last executed one is executed again. The dataset records the
            commanded actions (what a policy acting under dropping has to output).

    Returns:
        the dataset folder.
    """
    from tqdm.auto import tqdm

    from manipagents.data import LeRobotWriter

    task = resolve_task(task)
    if obs_mode not in ("low_dim", "image"):
        raise ValueError(f"obs_mode must be 'low_dim' or 'image', got {obs_mode!r}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if not 0.0 <= action_dropping < 1.0:
        raise ValueError(f"action_dropping must be in [0, 1), got {action_dropping}")
    specs = plan_episodes(task, profile, episodes, seed)
    env_obs = "all" if obs_mode == "image" else "low_dim"
    template = TASKS[task](obs_mode=env_obs, image_size=image_size)
    writer = LeRobotWriter(
        out, fps=FPS, features=_features(template), robot_type="manipagents_parallel_gripper",
        image_mode=image_mode, overwrite=overwrite,
    )
    jobs = [(task, env_obs, image_size, spec, action_dropping) for spec in specs]
    progress = tqdm(total=len(jobs), desc=f"collect {task} {profile}", disable=not show_progress, unit="ep")
    pool = multiprocessing.get_context("spawn").Pool(workers) if workers > 1 else None
    try:
        results = pool.imap(_rollout, jobs) if pool is not None else map(_rollout, jobs)
        with writer:
            for spec, data, info in results:
                writer.add_episode(_frames(data), task=template.task_description, info=info)
                progress.update()
            filter_keys, splits = _subsets(specs, profile, seed)
            horizon = MG_LENGTH if profile == "mg" else default_horizon(task, profile)
            meta = {
                "env": {
                    "name": task,
                    "kwargs": {"obs_mode": env_obs, "image_size": image_size, "reward": "sparse",
                               "horizon": horizon},
                },
                "profile": profile,
                "recipe_version": recipe_version(profile),
                "seed": seed,
                "action_dropping": action_dropping,
            }
            return writer.finalize(splits=splits, filter_keys=filter_keys, meta=meta)
    finally:
        progress.close()
        if pool is not None:
            pool.close()
            pool.join()


def add_collect_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the `manipagents collect` options to `parser`."""
    parser.add_argument("--task", required=True, help="Lift, PickPlaceCan, NutAssemblySquare or Stack")
    parser.add_argument("--profile", required=True, choices=RECIPES, help="operator profile or dataset recipe")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes")
    parser.add_argument("--obs", default="low_dim", choices=("low_dim", "image"), help="observation mode")
    parser.add_argument("--out", required=True, type=Path, help="dataset folder to create")
    parser.add_argument("--workers", type=int, default=1, help="rollout processes")
    parser.add_argument("--seed", type=int, default=0, help="master seed")
    parser.add_argument("--image-mode", default="video", choices=("video", "image"), help="camera storage")
    parser.add_argument("--image-size", type=int, default=84, help="camera image size")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    parser.add_argument("--action-dropping", type=float, default=0.0, help="probability p of dropping a commanded action")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def run_collect(args: argparse.Namespace) -> int:
    """Run `manipagents collect` from parsed arguments; prints the dataset folder, returns 0."""
    root = collect_dataset(
        args.task, args.profile, args.episodes, args.obs, args.out, workers=args.workers, seed=args.seed,
        image_mode=args.image_mode, show_progress=not args.no_progress, image_size=args.image_size,
        overwrite=args.overwrite, action_dropping=args.action_dropping,
    )
    print(f"wrote {root}")
    return 0


def recipe_version(recipe: str) -> int:
    """The version of `recipe`'s generator (recorded in the datasets it writes)."""
    return RECIPE_VERSIONS.get(recipe, 1)


def _collected_version(path: Path, episodes: int) -> int | None:
    """The recipe version of the dataset at `path` (None when there is no complete dataset)."""
    from manipagents.data.sidecar import read_sidecar

    sidecar = read_sidecar(path, episodes) if (path / "meta" / "info.json").is_file() else None
    return None if sidecar is None else int(sidecar["meta"].get("recipe_version", 1))


def cached_demonstrations(
    task: str,
    profile: str,
    episodes: int,
    *,
    obs_mode: str = "low_dim",
    seed: int = 0,
    workers: int = 2,
    action_dropping: float = 0.0,
) -> Path:
    """The dataset `collect_dataset(task, profile, episodes, obs_mode, seed=seed, ...)`, collected once.

    It lives under `<cache dir>/demonstrations/<task>-<profile>-<obs_mode>-<episodes>ep-seed<seed>`
    (plus `-drop<p>` with action dropping; the cache dir of
    [`manipagents.data.cache.resolve_cache_dir`][manipagents.data.cache.resolve_cache_dir]) and later calls reuse it, unless it
    was written by an older version of the recipe (`RECIPE_VERSIONS`). Processes that ask
    for the same dataset at once (the ranks of a `torchrun` launch) take turns on a lock
    file (`<cache dir>/locks/<name>.lock`): the first collects, the others find its dataset.
    """
    from manipagents.data.cache import resolve_cache_dir

    name = f"{resolve_task(task)}-{profile}-{obs_mode}-{episodes}ep-seed{seed}"
    name += f"-drop{action_dropping:g}" if action_dropping else ""
    cache = resolve_cache_dir(None)
    path = cache / "demonstrations" / name
    (cache / "locks").mkdir(parents=True, exist_ok=True)
    # one process collects, the others (torchrun ranks, parallel jobs) wait for it and reuse its dataset
    with FileLock(cache / "locks" / f"{name}.lock"):
        if _collected_version(path, episodes) != recipe_version(profile):
            collect_dataset(
                task, profile, episodes, obs_mode, path, workers=workers, seed=seed, overwrite=True,
                action_dropping=action_dropping,
            )
    return path
