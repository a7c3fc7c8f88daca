"""Online collection on TorchRL's collectors: in the learner's process, in worker processes, or on Ray.

`config.collector.backend` picks the collector, and nothing else changes:

| backend | collector | where the envs step |
|---|---|---|
| `"local"` | `Collector` | the learner's process |
| `"multiprocess"` | `MultiSyncCollector` | one process per worker, this machine |
| `"ray"` | `torchrl.collectors.distributed.RayCollector` | one Ray actor per worker, any node |

Every backend gathers one batch of the algorithm's `num_envs` envs x `K` steps per
iteration (`[num_envs, K]`, env-major: worker `w`'s envs are rows `w E .. (w + 1) E - 1`),
synchronously: the workers step the policy the learner last pushed, and the learner's
post-processing (the hybrid reward, with the learner's discriminator) scores the
gathered batch in the learner's process. Worker `w`'s envs are seeded with the seeds a
single batched env of all `num_envs` envs would give its rows, so the workers never
share a seed. The policy samples its actions from torch's global generator: the
learner's (seeded by the trainer) on the local backend, each worker process's own on the
others, where the worker seeds its generators (torch, numpy, python) from its envs' seed
before it builds them, so that a run's exploration noise is the same every time it runs
with the same seed. Policy weights reach the workers through the collector's own
`update_policy_weights_()` (shared module, pipes or Ray's object store), and every frame
carries the number of pushes its worker had received when it acted
(`("next", "policy_version")`: TorchRL's `track_policy_version` in the workers; the local
collector, whose batches all come from the weights pushed last, tags each batch once,
see `LocalCollector`).

Ray is imported only when `backend="ray"` builds a collector.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable, Iterator
from datetime import timedelta
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl._utils import seed_generator
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase

from .config import CollectorConfig, ConfigError, TrainConfig
from .run_setup import derive_seed, seed_everything

__all__ = [
    "CollectorWorkerError",
    "GatherWorkers",
    "LocalCollector",
    "RayCollectorWorker",
    "collected_batches",
    "make_collector",
    "worker_layout",
    "worker_seeds",
]

#: where collected frames carry the policy version their worker acted with
POLICY_VERSION_KEY = ("next", "policy_version")
#: every backend's collectors step on the CPU: given no device, a collector whose policy has
#: none keeps its carried step data without one too, and casts it leaf by leaf at every step
COLLECTOR_DEVICE = torch.device("cpu")
#: the collectors of this machine's backends (local, multiprocess): steps written into a
#: preallocated batch, every frame tagged with the policy version it was collected with
BUFFERED_COLLECTOR_OPTIONS = {"device": COLLECTOR_DEVICE, "use_buffers": True, "track_policy_version": True}
#: the local collector: the same without trajectory ids (nothing reads them; the
#: multiprocess collector joins its workers' batches by them) and with the version tagged per
#: batch (`LocalCollector`)
LOCAL_COLLECTOR_OPTIONS = {**BUFFERED_COLLECTOR_OPTIONS, "track_traj_ids": False, "track_policy_version": False}
RAY_INSTALL_HINT = 'pip install -e ".[distributed]"'


class CollectorWorkerError(RuntimeError):
    """A collector worker died or failed: the run stops with this error rather than wait for it."""


def worker_layout(config: TrainConfig) -> tuple[int, int]:
    """`(num_workers, envs_per_worker)` of `config.collector` for the algorithm's `num_envs`.

    Raises:
        ConfigError: the workers cannot split `algo.num_envs` evenly.
    """
    collector: CollectorConfig = config.collector
    workers, envs = collector.num_workers, config.algo.num_envs
    per_worker = collector.envs_per_worker
    if per_worker is None:
        if envs % workers:
            raise ConfigError(
                f"collector.num_workers={workers} cannot split algo.num_envs={envs} envs evenly: "
                f"set algo.num_envs to a multiple of {workers}"
            )
        per_worker = envs // workers
    if workers * per_worker != envs:
        raise ConfigError(
            f"collector.num_workers={workers} x collector.envs_per_worker={per_worker} = {workers * per_worker} "
            f"envs, but a batch holds algo.num_envs={envs}: set algo.num_envs={workers * per_worker}"
        )
    return workers, per_worker


def worker_seeds(seed: int, num_workers: int, envs_per_worker: int) -> list[int]:
    """The seed of each worker's batched env: worker `w` starts where worker `w - 1`'s envs end.

    A batched env seeded `s` gives its rows `s, g(s), g(g(s)), ...` (`g` is TorchRL's
    `seed_generator`), so worker `w` gets `g` applied `w * envs_per_worker` times: the
    workers together hold the rows of one env of all envs, and no two rows share a seed.

    >>> worker_seeds(0, 2, 3)[0], len(set(worker_seeds(0, 4, 1)))
    (0, 4)
    """
    seeds, current = [], seed
    for _ in range(num_workers):
        seeds.append(current)
        for _ in range(envs_per_worker):
            current = seed_generator(current)
    return seeds


class GatherWorkers:
    """Post-processing of a gathered batch: `[W, E, K]` stacked worker batches to `[W E, K]`, then `postproc`.

    Runs in the learner's process on every backend, so `postproc` (e.g. `HybridReward`)
    uses the learner's modules as they are at that batch. `postproc` gets a new
    TensorDict structure over the batch's tensors, so the keys it writes never reach a
    collector's reused output buffer (`use_buffers=True`), where the next batch would
    find them.

    Args:
        postproc: applied to the flattened batch (None: none).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> stacked = TensorDict({"env": torch.arange(4.0).reshape(2, 2, 1).expand(2, 2, 3)}, [2, 2, 3])
        >>> GatherWorkers(None)(stacked)["env"][:, 0].tolist()  # worker 0's envs, then worker 1's
        [0.0, 1.0, 2.0, 3.0]
    """

    def __init__(self, postproc: Callable[[TensorDictBase], TensorDictBase] | None) -> None:
        self.postproc = postproc

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        batch = batch.reshape(-1, batch.shape[-1]) if batch.ndim == 3 else batch.copy()
        return batch if self.postproc is None else self.postproc(batch)


class LocalCollector(Collector):
    """TorchRL's `Collector` in the learner's process, tagging every batch with the policy version once.

    Each of its batches is collected with the weights pushed last, so every frame's
    `("next", "policy_version")` is the number of `update_policy_weights_()` calls so far,
    what `track_policy_version=True` writes. That option would write it at every env step
    through a `PolicyVersion` transform appended to the env, a transform call per step (and
    a `TransformedEnv` with its per-step TensorDict clone, for an env that has no transform
    of its own). Build it with `LOCAL_COLLECTOR_OPTIONS` (no `track_policy_version`).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._pushes = 0
        super().__init__(*args, post_collect_hook=self._tag_version, **kwargs)

    def update_policy_weights_(self, *args: Any, **kwargs: Any) -> None:
        super().update_policy_weights_(*args, **kwargs)
        self._pushes += 1

    @property
    def policy_version(self) -> int:
        """Weight pushes so far: the version of the policy the next batch is collected with."""
        return self._pushes

    def _tag_version(self, batch: TensorDictBase) -> None:
        batch.set(POLICY_VERSION_KEY, torch.full(batch.shape, self._pushes, dtype=torch.int64, device=batch.device))


class RayCollectorWorker(Collector):
    """The `Collector` each Ray actor runs; its short name prefixes the worker's log lines."""

    def __repr__(self) -> str:
        return f"collector worker {getattr(self, 'worker_idx', '?')}"


def make_collector(
    config: TrainConfig,
    env_factory: Callable[..., EnvBase],
    policy: Any,
    postproc: Callable[[TensorDictBase], TensorDictBase] | None,
    *,
    total_frames: int,
    seed: int,
):
    """The collector of `config.collector` for `[num_envs, K]` batches of `env_factory`'s envs.

    The one place that picks the collector class. Its weights are pushed once before it
    returns, so the frames of the `i`-th batch carry policy version `i` when the loop
    pushes after every update.

    Args:
        config: the run (`config.collector`, and the online algorithm's `num_envs` and
            `frames_per_batch`).
        env_factory: `env_factory(seed=..., num_envs=...)` builds one worker's batched env;
            it travels to the workers (pickled), with everything it holds (the
            demonstration curriculum's reset states).
        policy: the learner's policy module, whose weights the collector pushes.
        postproc: applied by the learner to every gathered batch (the hybrid reward).
        total_frames: frames to collect before the iterator stops.
        seed: the seed of the first worker's env (see `worker_seeds`).

    Raises:
        ConfigError: the workers cannot split the envs evenly.
        ImportError: `backend="ray"` without Ray installed (with the install command).
    """
    workers, per_worker = worker_layout(config)
    backend = config.collector.backend
    build = env_factory if backend == "local" else functools.partial(_seeded_worker_env, env_factory)
    factories = [functools.partial(build, seed=s, num_envs=per_worker) for s in worker_seeds(seed, workers, per_worker)]
    frames = config.algo.frames_per_batch
    gather = GatherWorkers(postproc)
    common = {"frames_per_batch": frames, "total_frames": total_frames, "postproc": gather, "split_trajs": False}
    if backend == "ray":
        collector = _ray_collector(config.collector, factories, policy, common)
    else:
        kind, envs, options = (
            (LocalCollector, factories[0], LOCAL_COLLECTOR_OPTIONS) if backend == "local"
            else (MultiSyncCollector, factories, BUFFERED_COLLECTOR_OPTIONS)
        )
        # steps are written into a preallocated batch (cloned for every batch it yields); building it
        # runs the policy once to find its output keys, which samples from torch's global generator:
        # forked, so the run's random stream (the actions sampled) does not depend on the buffers
        with torch.random.fork_rng():
            collector = kind(envs, policy, **options, **common)
    collector.update_policy_weights_()
    return collector


def _seeded_worker_env(env_factory: Callable[..., EnvBase], *, seed: int, num_envs: int) -> EnvBase:
    """A worker process's envs, built after seeding the process's generators from their seed.

    The worker's policy samples its exploration noise from its own process's torch generator,
    which otherwise starts from fresh entropy (Ray) or from whatever state the process began
    with: seeded here, before the collector first runs the policy, a run's noise is the same
    every time, and differs between workers as their env seeds do.
    """
    seed_everything(derive_seed(seed, 1))
    return env_factory(seed=seed, num_envs=num_envs)


def _require_ray():
    try:
        import ray
    except ImportError as error:
        raise ImportError(
            f"collector.backend=ray needs Ray, which is not installed: {RAY_INSTALL_HINT} "
            "(the distributed extra), or use collector.backend=multiprocess on one machine"
        ) from error
    return ray


def _ray_collector(options: CollectorConfig, factories: list[Callable[[], EnvBase]], policy: Any, common: dict):
    """A synchronous `RayCollector` of one `RayCollectorWorker` actor per worker."""
    ray = _require_ray()
    from torchrl.collectors.distributed import RayCollector

    needed = options.num_workers * options.cpus_per_worker
    if options.address is None:
        # a Ray instance of this machine only (it lives until the process exits), a CPU slot for every worker
        init = {"address": "local", "num_cpus": max(math.ceil(needed), os.cpu_count() or 1), "include_dashboard": False,
                "_node_ip_address": "127.0.0.1"}
    else:
        init = {"address": options.address}
    if not ray.is_initialized():
        ray.init(**init)
    available = ray.cluster_resources().get("CPU", 0.0)
    if available < needed:
        raise ConfigError(
            f"the Ray cluster ({options.address or 'local'}) has {available:g} CPUs, but collector.num_workers="
            f"{options.num_workers} x collector.cpus_per_worker={options.cpus_per_worker:g} needs {needed:g}: "
            "add nodes (ray start --address=...) or lower either setting"
        )
    _allow_slow_ray_workers_to_join()
    # the remote collectors' own outputs are serialised to the learner, so their buffers may be reused
    return RayCollector(
        factories, policy, collector_class=RayCollectorWorker, num_collectors=len(factories), sync=True,
        collector_kwargs={"track_policy_version": True}, remote_configs={"num_cpus": options.cpus_per_worker},
        device=COLLECTOR_DEVICE, **common,
    )


#: how long the learner waits for Ray workers to join the weight-sync process group (TorchRL: 60 s)
RAY_WORKER_JOIN_TIMEOUT = timedelta(seconds=600)


def _allow_slow_ray_workers_to_join() -> None:
    """Give Ray workers `RAY_WORKER_JOIN_TIMEOUT` to join TorchRL's weight sync.

    TorchRL 0.14's `RayWeightSyncScheme` gives every worker 60 s (its module constant
    `_DIST_TIMEOUT`) to join the learner's gloo group on the first weight push; on a busy
    machine a worker still building its envs misses that and the run fails with a
    `DistStoreError`. The constant is read when the group is made, so raising it here
    bounds the wait at `RAY_WORKER_JOIN_TIMEOUT` instead.
    """
    from torchrl.weight_update import _ray as ray_weight_sync

    ray_weight_sync._DIST_TIMEOUT = max(ray_weight_sync._DIST_TIMEOUT, RAY_WORKER_JOIN_TIMEOUT)


def collected_batches(collector: Any, config: TrainConfig) -> Iterator[TensorDictBase]:
    """Iterate `collector`; a worker that dies or fails raises `CollectorWorkerError` naming the backend.

    Ray reports a dead actor as soon as its process is gone; `MultiSyncCollector` checks its
    workers' processes while it waits for their batches. Either way the run stops with
    this error instead of waiting, and resumes from its last checkpoint.
    """
    backend = config.collector.backend
    failures = _worker_failures(backend)
    iterator = iter(collector)
    batches = 0
    while True:
        try:
            batch = next(iterator)
        except StopIteration:
            return
        except failures as error:
            dead = _dead_workers(collector)
            if backend == "multiprocess" and not dead:
                raise
            which = f" ({', '.join(dead)})" if dead else ""
            raise CollectorWorkerError(
                f"collector.backend={backend}: a collector worker died or failed{which} after {batches} batches "
                f"({type(error).__name__}: {error}). The run stopped; resume it from its last checkpoint"
            ) from error
        batches += 1
        yield batch


def _worker_failures(backend: str) -> tuple[type[BaseException], ...]:
    if backend == "ray":
        return (_require_ray().exceptions.RayError,)
    if backend == "multiprocess":
        # TorchRL 0.14.1 raises RuntimeError when it finds a dead worker, or ValueError when closing
        # the other workers races their termination; either is a worker failure only if one has exited
        return (RuntimeError, ValueError)
    return ()


def _dead_workers(collector: Any) -> list[str]:
    """`"worker i (pid p, exit code c)"` of each worker process of a `MultiSyncCollector` that has exited."""
    dead = []
    for index, process in enumerate(getattr(collector, "procs", ())):
        try:
            code = process.exitcode
        except ValueError:  # closed by the collector after it found the failure
            continue
        if code is not None:
            dead.append(f"worker {index} (pid {process.pid}, exit code {code})")
    return dead
