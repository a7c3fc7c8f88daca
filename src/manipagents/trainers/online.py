"""The online training loop: GAIL + PPO with a hybrid reward and a demonstration curriculum (Zhu et al. 2018).

Per collected batch (one "epoch" here: `num_envs` envs stepped for `K` steps, a
`[num_envs, K]` batch of windows):

1. a TorchRL collector rolls the recurrent policy out in the batched training envs
   (episodes start from demonstration states with probability `1 - eps`, Sec. III-B2)
   and its post-processing step scores the batch with the hybrid reward
   `r = lam * r_gail + (1 - lam) * r_task` (Eq. 2), keeping both terms;
2. the value estimator computes K-step returns (or GAE) over the windows once, then
   `ppo_updates` PPO steps update the policy (truncated BPTT over the windows) and the
   value; with the adaptive KL penalty, `beta` adapts once from the batch's final KL
   (distributed PPO's rule, not TorchRL's per-call rule, kept within `manipagents.losses.KL_BETA_BOUNDS`);
3. `discriminator_updates` steps of the discriminator against demonstration batches
   (from [`make_replay_buffer`][manipagents.data.make_replay_buffer]`(..., "step")`),
   skipped while its accuracy is at least `discriminator_max_accuracy` when that is set;
4. `auxiliary_updates` steps of the auxiliary object-position head (image policies);
5. the collector receives the new policy weights.

Every `eval.every_epochs` batches the policy is evaluated from the task's random initial
states ([`evaluate`][manipagents.trainers.evaluate]); checkpoints (`best_success`,
`last`), logs, the learning-curve PNG and videos follow the offline trainer. The
collector is built by `make_collector` alone, so another collector class can replace it.

Resuming restores the networks, optimisers, KL weight, RNG states and history; the
training envs restart their episodes at the resumed batch (seeded by its index), so a
resumed run continues the same training but is not bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from tqdm.auto import tqdm

from manipagents.data.errors import DatasetError
from manipagents.data.keys import feature_to_key, key_to_feature
from manipagents.losses import adapt_kl_beta

from .algorithms.gail_ppo import GAILPPOConfig, GAILPPOLosses, network_keys
from .checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from .collectors import collected_batches, make_collector
from .config import TrainConfig, apply_overrides, config_from_dict, config_to_dict
from .evaluation import RolloutPolicy, record_video
from .logging import TRAIN_KEY, RunLogger, write_video
from .offline import TrainResult, build_parts
from .parts import AlgorithmParts, DataSpec, OptimizerGroup
from .run_setup import derive_seed, load_source, run_outputs, seed_everything, training_device, with_dataset_env
from .provenance import finish_run_record, start_run_record
from .selection import EvalResult, PolicySelection

__all__ = [
    "EpisodeTracker",
    "OnlineTrainer",
    "check_action_spec",
    "demonstration_buffer",
    "env_spec",
    "evaluate_stages",
    "make_curriculum",
    "make_online_eval_env",
    "make_training_env",
    "resume_online",
    "stage_rates",
    "standardize_networks",
    "train_online",
]

EnvFactory = Callable[[], EnvBase]
#: called as `callback(trainer, epoch, metrics)` after every collected batch (its updates, logging and checkpoint)
BatchCallback = Callable[["OnlineTrainer", int, Mapping[str, float]], None]


# --------------------------------------------------------------------------- envs and data


def _episode_length(config: TrainConfig) -> int:
    from manipagents.envs.registry import default_horizon

    algo: GAILPPOConfig = config.algo
    return algo.episode_length or config.eval.horizon or default_horizon(config.env, config.dataset_type)


def make_curriculum(config: TrainConfig, source: Any):
    """The demonstration reset curriculum of `source`'s stored states (None with `algo.curriculum=false`).

    Raises:
        DatasetError: the curriculum is on and the dataset stores no simulator states.
    """
    from manipagents.envs import DemoCurriculumReset

    algo: GAILPPOConfig = config.algo
    if not algo.curriculum:
        return None
    return DemoCurriculumReset.from_dataset(source, eps=algo.curriculum_eps, task=config.env)


def make_training_env(
    config: TrainConfig, parts: AlgorithmParts, curriculum: Any, *, seed: int, num_envs: int | None = None
) -> EnvBase:
    """`num_envs` tasks (default `algo.num_envs`) stepped in one batched env (`[num_envs]`), fixed-length episodes.

    Episodes end at `algo.episode_length` only (no termination at success, App. C), the
    task reward is `algo.reward`, the privileged state is emitted when the value reads
    it, image policies get the low-dim features too (the auxiliary target), and plain
    resets draw from `curriculum` when it is given. With `algo.action_dropping = p > 0`
    each policy action is dropped with probability `p` (`ActionDropping`, App. B; its
    stream seeded from `seed`): the batch keeps the policy's action under `"action"`,
    which PPO scores, and the executed one under `("next", "action_executed")`.
    """
    from manipagents.envs.torchrl_env import ManipulationTorchEnv, wrap_env
    from manipagents.envs.transforms import ActionDropping

    algo: GAILPPOConfig = config.algo
    extra = ("privileged",) if algo.value_input == "privileged" else ()
    create = functools.partial(
        ManipulationTorchEnv, config.env, num_envs=num_envs or algo.num_envs, reward=algo.reward, extra_obs=extra,
        obs_mode="all" if config.obs_mode == "image" else config.obs_mode, terminate_on_success=False,
        curriculum=curriculum, horizon=_episode_length(config),
    )
    env = wrap_env(create, 1, horizon=None, seed=seed)
    if algo.action_dropping > 0:
        env.append_transform(ActionDropping(algo.action_dropping, seed=derive_seed(seed, 7)))
    return _with_transforms(env, parts)


def make_online_eval_env(config: TrainConfig, parts: AlgorithmParts, *, num_envs: int, obs_mode: str, seed: int) -> EnvBase:
    """The evaluation env: random initial states, the training task reward, `eval.horizon` steps."""
    from manipagents.envs import make_env

    algo: GAILPPOConfig = config.algo
    env = make_env(
        config.env, num_envs, obs_mode=obs_mode, horizon=_episode_length(config), reward=algo.reward, seed=seed,
        terminate_on_success=config.eval.terminate_on_success, image_size=84,
    )
    return _with_transforms(env, parts)


def _with_transforms(env: TransformedEnv, parts: AlgorithmParts) -> EnvBase:
    for transform in parts.env_transforms:
        env.append_transform(transform.clone())
    return env


def env_spec(config: TrainConfig, env: EnvBase) -> DataSpec:
    """Shapes and dtypes of every observation a network of `config` reads, and the action size, from `env`'s specs."""
    observation_spec = env.observation_spec
    shapes, dtypes = {}, {}
    batch = len(env.batch_size)
    for role, names in network_keys(config).items():
        for name in names:
            key = feature_to_key(name)
            if key not in observation_spec.keys(True, True):
                emitted = sorted(key_to_feature(k) for k in observation_spec.keys(True, True) if k[0] == "observation")
                raise ValueError(f"the {role} reads {name!r}, which the {config.env} env does not emit; it emits {emitted}")
            leaf = observation_spec[key]
            shapes[key] = tuple(leaf.shape[batch:])
            dtypes[key] = str(leaf.dtype).removeprefix("torch.")
    return DataSpec(obs_shapes=shapes, obs_dtypes=dtypes, action_dim=int(env.action_spec.shape[-1]))


def check_action_spec(env: EnvBase, spec: DataSpec, what: str = "env") -> None:
    """Raise `ValueError` unless `env` takes `[spec.action_dim]` actions in `[-1, 1]` (the policy's range)."""
    action = env.action_spec
    dim = int(action.shape[-1]) if action.shape else 0
    if dim != spec.action_dim:
        raise ValueError(
            f"the {what} takes {dim}-D actions (action spec {tuple(action.shape)}), but the policy was built for "
            f"{spec.action_dim}-D actions: rebuild the policy for this env, or use the env it was trained in"
        )
    low, high = getattr(action.space, "low", None), getattr(action.space, "high", None)
    if low is None or not (torch.all(low == -1) and torch.all(high == 1)):
        raise ValueError(
            f"the {what}'s actions must be bounded in [-1, 1] (the range of the policy's tanh mean), "
            f"got {action}"
        )


def demonstration_buffer(config: TrainConfig, parts: AlgorithmParts, source: Any, *, seed: int):
    """Single demonstration steps holding what the discriminator reads, `train.batch_size` per batch.

    Raises:
        DatasetError: the demonstrations lack an entry the discriminator reads (named).
    """
    from manipagents.data.replay import make_replay_buffer

    losses: GAILPPOLosses = parts.loss
    wanted = list(losses.discriminator_loss.discriminator.in_keys)
    stored = {key_to_feature(k) for k in source.as_tensordict().keys(True, True)}
    missing = [key_to_feature(k) for k in wanted if key_to_feature(k) not in stored]
    if missing:
        raise DatasetError(
            f"the demonstrations {getattr(source, 'root', '')} lack {missing}, read by the discriminator "
            f"(algo.discriminator_keys / algo.discriminator_actions); they hold "
            f"{sorted(n for n in stored if n.startswith(('observation.', 'action')))}"
        )
    return make_replay_buffer(
        source, "step", batch_size=config.train.batch_size, keys=wanted, split=config.train.train_split,
        filter_key=config.train.filter_key, seed=seed,
    )


def standardize_networks(config: TrainConfig, parts: AlgorithmParts, spec: DataSpec, source: Any) -> None:
    """Standardise the inputs of the discriminator, the policy and the value with the demonstrations' statistics.

    Each network maps its (low-dim) inputs to `(x - mu) / sigma` with the per-feature
    mean and floored std of the demonstration steps (the discriminator's std floored at
    `algo.discriminator_scale_floor`, the policy's and the value's at `algo.input_scale_floor`; buffers saved with
    the weights, so a reloaded policy sees the same inputs). The privileged state of the value is
    `qpos, qvel`, read from the stored simulator `state` (time, qpos, qvel, ...).

    Raises:
        DatasetError: the value reads the privileged state and the demonstrations store no `state`.
    """
    from manipagents.modules.actor_critic import PRIVILEGED_STATE_KEY, standardize_inputs

    demos = source.as_tensordict()
    discriminator = parts.loss.discriminator_loss.discriminator
    discriminator.standardize(demos.select(*discriminator.in_keys), min_scale=config.algo.discriminator_scale_floor)
    floor = config.algo.input_scale_floor
    standardize_inputs(parts.policy, demos, min_scale=floor)
    value_samples = demos
    if PRIVILEGED_STATE_KEY in spec.obs_shapes:
        if "state" not in demos.keys():
            raise DatasetError(
                f"the demonstrations {getattr(source, 'root', '')} store no simulator 'state', from which the "
                f"value's privileged state is standardised; record them with states, or set algo.value_input=observation"
            )
        (dim,) = spec.obs_shapes[PRIVILEGED_STATE_KEY]
        value_samples = TensorDict({PRIVILEGED_STATE_KEY: demos.get("state")[..., 1 : 1 + dim]}, demos.batch_size)
    standardize_inputs(parts.loss.ppo.critic_network, value_samples, min_scale=floor)


# --------------------------------------------------------------------------- episode statistics


class EpisodeTracker:
    """Per-episode task return, GAIL return, highest stage and success across collected windows.

    Episodes span several `[num_envs, K]` windows; the running sums of each env are kept
    between batches and an episode is reported in the batch where it ends.

    Examples:
        >>> tracker = EpisodeTracker(1)
        >>> def window(done):
        ...     n = {"reward_task": torch.ones(1, 2, 1), "reward_gail": torch.zeros(1, 2, 1),
        ...          "stage": torch.tensor([[[1], [2]]]), "success": torch.zeros(1, 2, 1, dtype=torch.bool),
        ...          "done": torch.tensor([[[False], [done]]])}
        ...     return TensorDict({"next": TensorDict(n, [1, 2])}, [1, 2])
        >>> tracker.update(window(False))
        {}
        >>> tracker.update(window(True))["episode/task_return"]
        4.0
    """

    def __init__(self, num_envs: int) -> None:
        self.num_envs = num_envs
        self._reset_sums()

    def _reset_sums(self) -> None:
        self.task = torch.zeros(self.num_envs, dtype=torch.float64)
        self.gail = torch.zeros(self.num_envs, dtype=torch.float64)
        self.stage = torch.zeros(self.num_envs, dtype=torch.long)
        self.success = torch.zeros(self.num_envs, dtype=torch.bool)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """Add one `[num_envs, K]` batch; return the means over the episodes that ended in it."""
        nxt = batch.get("next")
        columns = (nxt.get(k).reshape(self.num_envs, -1) for k in ("reward_task", "reward_gail", "stage", "success", "done"))
        task, gail, stage, success, done = columns
        ended: dict[str, list[float]] = {"task_return": [], "gail_return": [], "stage": [], "success": []}
        for t in range(task.shape[1]):
            self.task += task[:, t].double()
            self.gail += gail[:, t].double()
            self.stage = torch.maximum(self.stage, stage[:, t])
            self.success |= success[:, t].bool()
            for i in done[:, t].bool().nonzero().flatten().tolist():
                for name, value in (("task_return", self.task), ("gail_return", self.gail), ("stage", self.stage), ("success", self.success)):
                    ended[name].append(float(value[i]))
                self.task[i] = self.gail[i] = 0
                self.stage[i], self.success[i] = 0, False
        return {f"episode/{k}": float(np.mean(v)) for k, v in ended.items() if v}


# --------------------------------------------------------------------------- evaluation


@torch.no_grad()
def evaluate_stages(
    env: EnvBase, policy: Any, num_rollouts: int, *, horizon: int, seed: int | None = None
) -> tuple[EvalResult, torch.Tensor]:
    """`num_rollouts` episodes of `policy` from `env`'s initial states, and the highest task stage of each.

    Each round resets the batched `env` and steps it `horizon` times; an env's episode is
    its steps up to its first `done` (horizon or success termination), so the return,
    success, length and stage count that episode only. The stage tells how far a policy
    that does not succeed got (Lift: 1 = the gripper reached the cube, App. C).

    Returns:
        The `EvalResult` and the `[num_rollouts]` highest stages.
    """
    if num_rollouts < 1:
        raise ValueError(f"num_rollouts must be at least 1, got {num_rollouts}")
    if seed is not None:
        env.set_seed(seed)
    returns, successes, lengths, stages = [], [], [], []
    while sum(len(r) for r in returns) < num_rollouts:
        nxt = env.rollout(horizon, policy, break_when_any_done=False).get("next")
        steps = nxt.batch_size[-1]
        done = nxt.get("done").reshape(-1, steps)
        inside = (done.long().cumsum(-1) - done.long()) == 0  # up to and including the first done
        returns.append((nxt.get("reward").reshape(-1, steps).double() * inside).sum(-1))
        successes.append((nxt.get("success").reshape(-1, steps) & inside).any(-1))
        stages.append((nxt.get("stage").reshape(-1, steps) * inside).amax(-1))
        lengths.append(inside.sum(-1))
    returns, successes, lengths, stages = (torch.cat(x)[:num_rollouts] for x in (returns, successes, lengths, stages))
    result = EvalResult(
        success_rate=float(successes.float().mean()), mean_return=float(returns.mean()),
        mean_length=float(lengths.float().mean()), num_rollouts=num_rollouts,
    )
    return result, stages


def stage_rates(stages: torch.Tensor, success_stage: int) -> dict[str, float]:
    """`eval/stage` (mean highest stage) and `eval/stage_<k>_rate` (share of episodes reaching stage `k`, 1 to
    `success_stage`) of the highest stages of `evaluate_stages`.

    >>> stage_rates(torch.tensor([0, 1, 2, 1]), 2)
    {'eval/stage': 1.0, 'eval/stage_1_rate': 0.75, 'eval/stage_2_rate': 0.25}
    """
    rates = {f"eval/stage_{k}_rate": float((stages >= k).float().mean()) for k in range(1, success_stage + 1)}
    return {"eval/stage": float(stages.float().mean()), **rates}


# --------------------------------------------------------------------------- the trainer


def _step(groups: Sequence[OptimizerGroup], out: TensorDictBase) -> None:
    """One step of each group on its own terms of `out` (gradients into its parameters only)."""
    for group in groups:
        group.optimizer.zero_grad(set_to_none=True)
    for index, group in enumerate(groups):
        total = sum(out.get(key).mean() for key in group.loss_keys)
        torch.autograd.backward(total, inputs=group.parameters, retain_graph=index < len(groups) - 1)
    for group in groups:
        if group.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(group.parameters, group.max_grad_norm)
        group.optimizer.step()


def _means(outputs: Sequence[TensorDictBase], prefix: str) -> dict[str, float]:
    if not outputs:
        return {}
    keys = [k for k in outputs[0].keys() if isinstance(k, str)]
    return {f"{prefix}/{k}": float(torch.stack([o.get(k).float().mean() for o in outputs]).mean()) for k in keys}


@dataclass
class _Factories:
    """How the trainer makes its envs and collector (built once, rebuilt on resume)."""

    training_env: Callable[[int], EnvBase]
    eval_env: EnvFactory | None
    video_env: EnvFactory | None


class OnlineTrainer:
    """Runs one online GAIL + PPO run batch by batch (see the module docstring).

    Args:
        config: the run's config (`algorithm="gail_ppo"`).
        parts: the algorithm's parts (`parts.loss` is a `GAILPPOLosses`).
        spec: the observation/action specs the networks were built for.
        demonstrations: replay buffer of demonstration steps for the discriminator.
        factories: the training-env (by seed), evaluation-env and video-env factories.
        run_dir: where checkpoints, logs, plots and videos go (None: nothing is written).
        logger: per-batch metrics.
        generators: sampler generators checkpointed with the RNG states.
        callbacks: called as `callback(trainer, epoch, metrics)` after every batch.
    """

    def __init__(
        self,
        config: TrainConfig,
        parts: AlgorithmParts,
        spec: DataSpec,
        *,
        demonstrations: Any,
        factories: _Factories,
        run_dir: Path | None = None,
        logger: RunLogger | None = None,
        generators: Mapping[str, torch.Generator] | None = None,
        callbacks: Sequence[BatchCallback] = (),
    ) -> None:
        self.config = config
        self.algo: GAILPPOConfig = config.algo
        self.parts = parts
        self.losses: GAILPPOLosses = parts.loss
        self.spec = spec
        self.demonstrations = demonstrations
        self.factories = factories
        self.run_dir = run_dir
        self.logger = logger or RunLogger(None)
        self.generators = dict(generators or {})
        self.callbacks = list(callbacks)
        self.groups = {group.name: group for group in parts.optimizers}
        self.selection = PolicySelection()
        self.tracker = EpisodeTracker(self.algo.num_envs)
        self.epoch = 0
        self.frames = 0
        self._eval_env: EnvBase | None = None
        self._eval_stages = torch.zeros(0, dtype=torch.long)

    @property
    def num_batches(self) -> int:
        """Collected batches of the run: `total_frames` rounded up to whole batches."""
        return math.ceil(self.algo.total_frames / self.algo.frames_per_batch)

    # ------------------------------------------------------------------ loop

    def fit(self) -> TrainResult:
        """Collect and train until `algo.total_frames`; evaluate, checkpoint, and report."""
        remaining = (self.num_batches - self.epoch) * self.algo.frames_per_batch
        if remaining > 0:
            self._collect_and_train(remaining)
        self.report()
        return TrainResult(self.run_dir, self.selection, self.logger.history)

    def _collect_and_train(self, remaining: int) -> None:
        seed = derive_seed(self.config.seed, 6, self.epoch)
        collector = make_collector(
            self.config, self.factories.training_env, self.parts.policy, self.losses.reward, total_frames=remaining,
            seed=seed,
        )
        show = self.config.logging.progress
        bar = tqdm(total=self.num_batches * self.algo.frames_per_batch, initial=self.frames, disable=not show,
                   desc=self.config.run_name, unit="frame", dynamic_ncols=True)
        try:
            start = time.perf_counter()
            for batch in collected_batches(collector, self.config):
                collected = time.perf_counter()
                metrics = self.train_batch(batch)
                metrics["time/collect_s"], metrics["time/update_s"] = collected - start, time.perf_counter() - collected
                collector.update_policy_weights_()
                self.end_batch(metrics, bar)
                start = time.perf_counter()
        finally:
            bar.close()
            collector.shutdown()

    def train_batch(self, batch: TensorDictBase) -> dict[str, float]:
        """The updates of one collected `[num_envs, K]` batch; returns its metrics."""
        self.frames += batch.numel()
        self.epoch += 1
        metrics = {"frames": float(self.frames), **self.batch_statistics(batch)}
        metrics.update(self.ppo_updates(batch))
        metrics.update(self.discriminator_updates(batch))
        metrics.update(self.auxiliary_updates(batch))
        return metrics

    def batch_statistics(self, batch: TensorDictBase) -> dict[str, float]:
        """Mean per-step task and GAIL rewards (and share of dropped actions), and the episodes that ended in the batch."""
        nxt = batch.get("next")
        statistics = {
            "train/task_reward": float(nxt.get("reward_task").mean()),
            "train/gail_reward": float(nxt.get("reward_gail").mean()),
            "train/stage": float(nxt.get("stage").float().mean()),
        }
        dropped = nxt.get("action_dropped", None)
        if dropped is not None:
            statistics["train/action_dropped"] = float(dropped.float().mean())
        return {**statistics, **self.tracker.update(batch)}

    def ppo_updates(self, batch: TensorDictBase) -> dict[str, float]:
        """`ppo_updates` policy and value steps on the batch's windows, advantages fixed; then adapt `beta`."""
        ppo = self.losses.ppo
        groups = [self.groups["policy"], self.groups["value"]]
        with torch.no_grad():
            ppo.value_estimator(batch)
        outputs = []
        for _ in range(self.algo.ppo_updates):
            out = ppo(batch)
            _step(groups, out)
            outputs.append(out.detach())
        metrics = _means(outputs, "ppo")
        metrics[TRAIN_KEY] = metrics["ppo/loss_objective"] + metrics["ppo/loss_critic"]
        if hasattr(ppo, "beta"):
            metrics["ppo/beta"] = adapt_kl_beta(ppo, float(outputs[-1].get("kl").mean()))
        return metrics

    def discriminator_updates(self, batch: TensorDictBase) -> dict[str, float]:
        """`discriminator_updates` steps: demonstration batches (expert) against the collected batch (policy)."""
        if self.algo.lam == 0 or self.algo.discriminator_updates == 0:
            return {}
        group, cap = self.groups["discriminator"], self.algo.discriminator_max_accuracy
        outputs, skipped = [], 0
        for _ in range(self.algo.discriminator_updates):
            data = TensorDict(expert=self.demonstrations.sample(), policy=batch, batch_size=[])
            out = self.losses.discriminator_loss(data)
            if cap is not None and float(out["expert_accuracy"] + out["policy_accuracy"]) / 2 >= cap:
                skipped += 1
            else:
                _step([group], out)
            outputs.append(out.detach())
        metrics = _means(outputs, "discriminator")
        if cap is not None:
            metrics["discriminator/skipped"] = skipped / self.algo.discriminator_updates
        return metrics

    def auxiliary_updates(self, batch: TensorDictBase) -> dict[str, float]:
        """`auxiliary_updates` steps of the auxiliary head (and the visual trunk) on the batch."""
        if self.losses.auxiliary is None:
            return {}
        outputs = []
        for _ in range(self.algo.auxiliary_updates):
            out = self.losses.auxiliary(batch)
            _step([self.groups["auxiliary"]], out)
            outputs.append(out.detach())
        return _means(outputs, "auxiliary")

    def end_batch(self, metrics: dict[str, float], bar: tqdm) -> None:
        """Evaluate when due, log, checkpoint."""
        evaluation = self.evaluate_policy() if self._evaluation_due() else None
        if evaluation is not None:
            metrics.update({"eval/success_rate": evaluation.success_rate, "eval/return": evaluation.mean_return,
                            "eval/length": evaluation.mean_length, **stage_rates(self._eval_stages, self._success_stage())})
            bar.set_postfix(success=f"{evaluation.success_rate:.2f}", refresh=False)
        tags = self.selection.update(self.epoch, evaluation=evaluation)
        self.logger.log_epoch(self.epoch, metrics)
        self.save(tags)
        bar.update(self.algo.frames_per_batch)
        for callback in self.callbacks:
            callback(self, self.epoch, metrics)

    # ------------------------------------------------------------------ evaluation

    def _evaluation_due(self) -> bool:
        every = self.config.eval.every_epochs
        if self.factories.eval_env is None or every < 1:
            return False
        return self.epoch % every == 0 or self.epoch == self.num_batches

    def _success_stage(self) -> int:
        """The last stage of the task (read from the evaluation env's `stage` spec)."""
        return int(self._eval_env.observation_spec["stage"].space.high.max())

    def rollout_policy(self) -> RolloutPolicy:
        return RolloutPolicy(self.parts.policy, deterministic=self.config.eval.deterministic)

    def evaluate_policy(self) -> EvalResult:
        """`eval.rollouts` episodes from random initial states, RNGs seeded by the batch index and restored."""
        cfg = self.config
        if self._eval_env is None:
            self._eval_env = self.factories.eval_env()
        saved = capture_rng_state()
        seed_everything(derive_seed(cfg.seed, 3, self.epoch))
        self.parts.policy.eval()
        try:
            result, self._eval_stages = evaluate_stages(
                self._eval_env, self.rollout_policy(), cfg.eval.rollouts, horizon=_episode_length(cfg),
                seed=derive_seed(cfg.seed, 4, self.epoch),
            )
            if cfg.eval.video and self.factories.video_env is not None and self.run_dir is not None:
                self._write_video()
        finally:
            self.parts.policy.train()
            restore_rng_state(saved)
        return result

    def _write_video(self) -> None:
        env = self.factories.video_env()
        try:
            frames = record_video(env, self.rollout_policy(), max_steps=_episode_length(self.config),
                                  frame_key=("observation", "images", self.config.eval.video_camera))
        except RuntimeError as error:  # no offscreen OpenGL context
            print(f"no rollout video: {error}")
            return
        finally:
            env.close()
        write_video(self.run_dir / "videos" / f"epoch_{self.epoch:05d}.mp4", frames)

    def report(self) -> str:
        """The final report: the best-success and last checkpoints' results; printed and written."""
        lines = [f"\n{self.config.run_name}: {self.frames} env frames in {self.epoch} batches"]
        best = self.selection.best_success
        if best is None:
            lines.append("no evaluation was run (eval.every_epochs=0): no best checkpoint")
        else:
            result = self.selection.evaluations[best]
            lines.append(
                f"best checkpoint: batch {best} ({best * self.algo.frames_per_batch} frames), success rate "
                f"{result.success_rate:.3f}, return {result.mean_return:.3f} over {result.num_rollouts} rollouts"
            )
        if self.selection.last in self.selection.evaluations:
            last = self.selection.evaluations[self.selection.last]
            lines.append(f"last checkpoint: batch {self.selection.last}, success rate {last.success_rate:.3f}")
        if self.run_dir is not None:
            lines.append(f"checkpoints:     {self.run_dir / 'checkpoints'}")
            lines.append(f"logs:            {self.run_dir / 'logs'}")
        text = "\n".join(lines)
        print(text)
        self.logger.log_text("report", text)
        if self.run_dir is not None:
            (self.run_dir / "report.txt").write_text(text.lstrip("\n") + "\n")
        return text

    def close(self) -> None:
        self.logger.close()
        if self._eval_env is not None:
            self._eval_env.close()
            self._eval_env = None

    # ------------------------------------------------------------------ checkpoints

    def checkpoint_path(self, tag: str) -> Path:
        if self.run_dir is None:
            raise ValueError("this trainer has no run_dir: it writes no checkpoints")
        return self.run_dir / "checkpoints" / f"{tag}.pt"

    def save(self, tags: Sequence[str]) -> None:
        """Write the checkpoints named by `tags` (`last` only every `train.checkpoint_every` batches and at the end)."""
        if self.run_dir is None:
            return
        tags = set(tags)
        final = self.epoch == self.num_batches
        if "last" in tags and not (final or self.epoch % self.config.train.checkpoint_every == 0):
            tags.discard("last")
        payload = self.state_dict() if tags else None
        for tag in sorted(tags):
            save_checkpoint(self.checkpoint_path(tag), payload)

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint payload (the offline trainer's layout; `epoch` counts batches, `step` frames)."""
        return {
            "config": config_to_dict(self.config),
            "epoch": self.epoch,
            "step": self.frames,
            "model": self.losses.state_dict(),
            "optimizers": {name: g.optimizer.state_dict() for name, g in self.groups.items()},
            "normalizer": None,
            "specs": self.spec.to_dict(),
            "rng": [capture_rng_state(self.generators)],
            "trainer": {"selection": self.selection.state_dict(), "logger": self.logger.state_dict()},
        }

    def load_state_dict(self, payload: Mapping[str, Any]) -> None:
        """Restore a checkpoint written by `save`."""
        self.losses.load_state_dict(payload["model"])
        for name, group in self.groups.items():
            if name not in payload["optimizers"]:
                raise KeyError(f"the checkpoint has no state for optimiser {name!r} (it has {sorted(payload['optimizers'])})")
            group.optimizer.load_state_dict(payload["optimizers"][name])
        restore_rng_state(payload["rng"][0], self.generators)
        self.epoch, self.frames = int(payload["epoch"]), int(payload["step"])
        self.selection.load_state_dict(payload["trainer"]["selection"])
        self.logger.load_state_dict(payload["trainer"]["logger"])


# --------------------------------------------------------------------------- entry points


def _factories(config: TrainConfig, parts: AlgorithmParts, curriculum: Any) -> _Factories:
    eval_env = video_env = None
    if config.eval.every_epochs >= 1:
        eval_env = functools.partial(
            make_online_eval_env, config, parts, num_envs=config.eval.num_envs, obs_mode=config.obs_mode,
            seed=derive_seed(config.seed, 4),
        )
        if config.eval.video:
            video_env = functools.partial(make_online_eval_env, config, parts, num_envs=1, obs_mode="all",
                                          seed=derive_seed(config.seed, 5))
    return _Factories(functools.partial(make_training_env, config, parts, curriculum), eval_env, video_env)


def _probe_spec(config: TrainConfig) -> DataSpec:
    """The env's specs for the networks, read from one training env (curriculum off)."""
    from manipagents.envs.torchrl_env import ManipulationTorchEnv

    algo: GAILPPOConfig = config.algo
    extra = ("privileged",) if algo.value_input == "privileged" else ()
    obs_mode = "all" if config.obs_mode == "image" else config.obs_mode
    env = ManipulationTorchEnv(config.env, num_envs=1, reward=algo.reward, extra_obs=extra, obs_mode=obs_mode)
    try:
        return env_spec(config, env)
    finally:
        env.close()


def train_online(
    config: TrainConfig,
    *,
    source: Any = None,
    checkpoint: Mapping[str, Any] | None = None,
    run_dir: str | Path | None = None,
    callbacks: Sequence[BatchCallback] = (),
) -> TrainResult:
    """Train `config` (`algorithm="gail_ppo"`) online: envs → collector → PPO / GAIL updates → rollouts → checkpoints.

    Args:
        config: the run (e.g. `get_preset("gail_ppo/low_dim/lift")` with `dataset=PATH`).
        source: the opened demonstrations (default: `load_lerobot(config.dataset)`).
        checkpoint: a loaded checkpoint to continue from (see `resume_online`).
        run_dir: the run folder (default: a new `output_dir/run_name/<timestamp>`).
        callbacks: called as `callback(trainer, epoch, metrics)` after every collected batch.
    """
    _, device = training_device(config)
    if device.type != "cpu":
        raise ValueError(f"the online trainer runs on the CPU (device={config.device!r}); set device=cpu")
    source = source if source is not None else load_source(config)
    config = with_dataset_env(config, source)
    spec = _probe_spec(config)
    seed_everything(config.seed)
    parts = build_parts(config, spec, source, device)
    if checkpoint is None and config.train.init_weights is not None:
        parts.loss.load_state_dict(load_checkpoint(config.train.init_weights)["model"])
    demonstrations = demonstration_buffer(config, parts, source, seed=derive_seed(config.seed, 1))
    if checkpoint is None and config.train.init_weights is None:  # else the statistics come with the weights
        standardize_networks(config, parts, spec, source)
    curriculum = make_curriculum(config, source)
    factories = _factories(config, parts, curriculum)
    _check_envs(factories, spec)
    from manipagents.trainers.distributed import DistributedContext

    folder, logger = run_outputs(config, DistributedContext(), run_dir, log_hparams=checkpoint is None)
    if folder is not None:
        start_run_record(folder, config, source, resumed=checkpoint is not None)
    trainer = OnlineTrainer(
        config, parts, spec, demonstrations=demonstrations, factories=factories, run_dir=folder, logger=logger,
        generators={"demonstrations": demonstrations.sampler.generator}, callbacks=callbacks,
    )
    if checkpoint is not None:
        trainer.load_state_dict(checkpoint)
    seed_everything(derive_seed(config.seed, 0, trainer.epoch))
    try:
        result = trainer.fit()
        if folder is not None:
            finish_run_record(folder, result.selection)
        return result
    finally:
        trainer.close()


def _check_envs(factories: _Factories, spec: DataSpec) -> None:
    """The training and evaluation envs take the policy's actions (checked before any rollout)."""
    for what, factory in (("training env", lambda: factories.training_env(seed=0)), ("evaluation env", factories.eval_env)):
        if factory is None:
            continue
        env = factory()
        try:
            check_action_spec(env, spec, what)
        finally:
            env.close()


def resume_online(
    run: str | Path, *, overrides: Sequence[str] = (), source: Any = None, callbacks: Sequence[BatchCallback] = ()
) -> TrainResult:
    """Continue an interrupted online run from its `last` checkpoint (`overrides` on top of its config,
    e.g. `algo.total_frames=2000000` to train longer; `callbacks` as in `train_online`)."""
    run = Path(run)
    path = run / "checkpoints" / "last.pt" if run.is_dir() else run
    payload = load_checkpoint(path)
    config = apply_overrides(config_from_dict(payload["config"]), overrides)
    return train_online(config, source=source, checkpoint=payload, run_dir=path.parent.parent, callbacks=callbacks)
