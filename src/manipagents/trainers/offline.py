"""The offline training loop (robomimic App. B.2) with policy selection (Sec. 4.5).

A run trains for N epochs of M gradient steps on batches from the train split,
computes the validation loss on the held-out split after every epoch, evaluates the
policy with R rollouts every E epochs (and at the last epoch), and keeps three
checkpoints — best success rate, lowest validation loss, last — whose results it prints
side by side at the end (the lowest-validation-loss checkpoint is evaluated then if its
epoch had no rollouts). Everything algorithm-specific comes from
[`AlgorithmParts`][manipagents.trainers.AlgorithmParts]; the replay buffers read the
entries the loss declares in its `in_keys`.

Reproducibility: the replay buffers sample with their own seeded generators,
evaluation seeds the RNGs per epoch and restores them afterwards, and every checkpoint
stores the RNG states, so `resume` continues an interrupted run with the same losses as an
uninterrupted one (on CPU, same seed).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from manipagents.data.errors import DatasetError
from manipagents.data.keys import feature_to_key, key_to_feature
from manipagents.data.normalize import Normalizer

from manipagents.hints import suggest

from .algorithms import build_algorithm
from .compile import CompiledStep
from .checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from .config import TrainConfig, apply_overrides, config_from_dict, config_to_dict
from .distributed import DistributedContext
from .evaluation import RolloutPolicy, evaluate, record_video
from .logging import TRAIN_KEY, VALID_KEY, RunLogger, write_video
from .cores import check_precision, configure_cores
from .parts import AlgorithmParts, DataSpec, OptimizerGroup
from .presets import rollout_horizon
from .run_setup import derive_seed, load_source, run_outputs, seed_everything, training_device, with_dataset_env
from .provenance import finish_run_record, start_run_record
from .schedules import lr_scheduler
from .selection import SELECTION_TAGS, EvalResult, PolicySelection

__all__ = [
    "OfflineTrainer",
    "TrainResult",
    "train",
    "resume",
    "DEFAULT_OBSERVATION_KEYS",
    "observation_keys",
    "data_spec",
    "make_normalizer",
    "make_eval_env",
    "build_parts",
    "load_policy",
    "LoadedPolicy",
]

#: robomimic's observation sets (App. E.2): proprioception (+ object features for
#: low-dim agents, + agent-view and wrist cameras for image agents).
DEFAULT_OBSERVATION_KEYS = {
    "low_dim": (
        "observation.robot0_eef_pos",
        "observation.robot0_eef_quat",
        "observation.robot0_gripper_qpos",
        "observation.object",
    ),
    "image": (
        "observation.robot0_eef_pos",
        "observation.robot0_eef_quat",
        "observation.robot0_gripper_qpos",
        "observation.images.agentview",
        "observation.images.robot0_eye_in_hand",
    ),
}

Callback = Callable[["OfflineTrainer", int, Mapping[str, float]], None]


@dataclass
class TrainResult:
    """What a finished run leaves behind."""

    run_dir: Path | None
    selection: PolicySelection
    history: list[dict[str, float]]


class OfflineTrainer:
    """Runs the epochs of one offline training run.

    Args:
        config: the run's config.
        parts: the algorithm's loss, optimisers, updaters and rollout policy.
        spec: observation/action shapes the networks were built for (saved in checkpoints).
        train_buffer: replay buffer over the training episodes.
        valid_buffer: replay buffer over the validation episodes (None: no validation).
        generators: named sampler generators whose states go into checkpoints.
        normalizer: observation/action normaliser applied to batches (None: raw data).
        env_factory: builds the batched evaluation env (None: no rollouts).
        video_env_factory: builds a one-env env emitting camera frames for videos.
        run_dir: where checkpoints, logs, plots and videos go (None: nothing is written).
        logger: per-epoch metrics.
        context: this process's place in a data-parallel run; the trainer runs the loss
            through `context.data_parallel(parts.loss)` (its `model`).
        device: the training device.
        callbacks: called as `callback(trainer, epoch, metrics)` after every epoch.
    """

    def __init__(
        self,
        config: TrainConfig,
        parts: AlgorithmParts,
        spec: DataSpec,
        *,
        train_buffer: Any,
        valid_buffer: Any = None,
        generators: Mapping[str, torch.Generator] | None = None,
        normalizer: Normalizer | None = None,
        env_factory: Callable[[], EnvBase] | None = None,
        video_env_factory: Callable[[], EnvBase] | None = None,
        run_dir: Path | None = None,
        logger: RunLogger | None = None,
        context: DistributedContext = DistributedContext(),
        device: torch.device | str = "cpu",
        callbacks: Sequence[Callback] = (),
    ) -> None:
        self.config = config
        self.parts = parts
        self.spec = spec
        self.train_buffer = train_buffer
        self.valid_buffer = valid_buffer
        self.generators = dict(generators or {})
        self.normalizer = normalizer
        self.env_factory = env_factory
        self.video_env_factory = video_env_factory
        self.run_dir = run_dir
        self.logger = logger or RunLogger(None)
        self.context = context
        self.model = context.data_parallel(parts.loss)
        self.device = torch.device(device)
        self.callbacks = list(callbacks)
        self.selection = PolicySelection()
        self.epoch = 0
        self.step = 0
        self._env: EnvBase | None = None
        self._terms_checked = False
        self._loss_keys = tuple(key for group in parts.optimizers for key in group.loss_keys)
        self.lr_schedulers = {
            group.name: schedule for group in parts.optimizers
            if (schedule := lr_scheduler(config.train, group.optimizer)) is not None
        }
        self._update_targets = _target_updates(parts.updaters)
        self._compiled = (
            CompiledStep(self._forward, self._update_parameters, config.train.compile_mode) if config.train.compile else None
        )
        self._compile_reported = False
        self._eager_step = True  # whether the last backward ran eagerly (the update then does too)

    # ------------------------------------------------------------------ loop

    def fit(self) -> TrainResult:
        """Train from the current epoch to `train.num_epochs`; report the three checkpoints."""
        cfg = self.config
        total = cfg.train.num_epochs * cfg.train.steps_per_epoch
        show = cfg.logging.progress and self.context.is_main
        with tqdm(total=total, initial=self.step, disable=not show, desc=cfg.run_name, dynamic_ncols=True) as bar:
            for epoch in range(self.epoch + 1, cfg.train.num_epochs + 1):
                metrics = self.train_epoch(bar)
                self.epoch = epoch
                self._step_lr_schedules(metrics)
                tags: list[str] = []
                if self.context.is_main:
                    valid = self.validate()
                    metrics.update(valid)
                    evaluation = self.evaluate_policy(epoch) if self._evaluation_due(epoch) else None
                    if evaluation is not None:
                        metrics.update(_eval_metrics(evaluation))
                        bar.set_postfix(success=f"{evaluation.success_rate:.2f}", refresh=False)
                    tags = self.selection.update(epoch, valid_loss=valid.get(VALID_KEY), evaluation=evaluation)
                    self.logger.log_epoch(epoch, metrics)
                self.save(tags, final=epoch == cfg.train.num_epochs)
                for callback in self.callbacks:
                    callback(self, epoch, metrics)
        if self.context.is_main:
            self._evaluate_selected()
            self._report()
        self.close()
        return TrainResult(self.run_dir, self.selection, self.logger.history)

    def train_epoch(self, bar: tqdm | None = None) -> dict[str, float]:
        """M gradient steps; returns the epoch means of the loss entries and timings."""
        self.parts.loss.train()
        outputs = []
        sample_time = step_time = 0.0
        for _ in range(self.config.train.steps_per_epoch):
            start = time.perf_counter()
            batch = self.train_buffer.sample()
            sampled = time.perf_counter()
            outputs.append(self.optimize(batch))
            step_time += time.perf_counter() - sampled
            sample_time += sampled - start
            self.step += 1
            if bar is not None:
                bar.update(1)
        metrics = {f"train/{k}": v for k, v in _mean_scalars(outputs).items()}
        metrics[TRAIN_KEY] = sum(metrics[f"train/{k}"] for k in self.parts.validation_keys)
        steps = self.config.train.steps_per_epoch
        metrics["time/sample_ms"] = 1e3 * sample_time / steps
        metrics["time/step_ms"] = 1e3 * step_time / steps
        return metrics

    def _step_lr_schedules(self, metrics: dict[str, float]) -> None:
        """End of an epoch: step every learning-rate schedule (robomimic's `on_epoch_end`) and log
        the rate each optimiser trained this epoch with."""
        for group in self.parts.optimizers:
            metrics[f"optim/lr_{group.name}"] = group.optimizer.param_groups[0]["lr"]
        for schedule in self.lr_schedulers.values():
            schedule.step()

    def optimize(self, batch: TensorDictBase) -> TensorDictBase:
        """One gradient step of every optimiser on `batch` (`backward`, then `apply_gradients`);
        returns the detached loss entries."""
        out = self.backward(batch)
        self.apply_gradients()
        return out.detach()

    def backward(self, batch: TensorDictBase) -> TensorDictBase:
        """The loss on `batch` and one backward pass of the sum of every group's terms.

        Every loss isolates its terms (a term that reads another network reads it
        detached or through its target copy), so `d(sum_g L_g)/d theta_g = dL_g/d theta_g`:
        one backward gives each optimiser group exactly the gradient of its own terms.
        The first call checks this (see `check_terms_are_isolated`). In a data-parallel
        run the gradients are averaged across ranks during this backward,
        `g = (1/W) sum_r g_r`.
        """
        groups = self.parts.optimizers
        self._eager_step = not self._terms_checked or self._compiled is None
        if not self._terms_checked:  # eager, whether compiled or not: the check needs the graph twice
            out, total = self._forward(batch)
            check_terms_are_isolated(out, groups)
            self._terms_checked = True
        elif self._compiled is not None:
            out, total = self._compiled.forward(batch)
        else:
            out, total = self._forward(batch)
        for group in groups:
            group.optimizer.zero_grad(set_to_none=True)
        total.backward()
        return out

    def _forward(self, batch: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        """The loss on `batch` and the sum of every group's terms."""
        out = self.model(batch)
        return out, sum(out.get(key) for key in self._loss_keys)

    def apply_gradients(self) -> None:
        """Clip each group's gradient norm (where it has a limit), step its optimiser, then
        soft-update the target networks (compiled with `train.compile`)."""
        if not self._eager_step:
            self._compiled.update()
            self._report_compile_time()
        else:
            self._update_parameters()

    def _update_parameters(self) -> None:
        for group in self.parts.optimizers:
            if group.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(group.parameters, group.max_grad_norm)
            group.optimizer.step()
        self._update_targets()

    @property
    def compile_seconds(self) -> float | None:
        """How long the first compiled step took, compilation included (None: not compiled yet)."""
        return None if self._compiled is None else self._compiled.compile_seconds

    def _report_compile_time(self) -> None:
        if self._compile_reported or self.compile_seconds is None:
            return
        self._compile_reported = True
        text = f"compiled the training step (torch.compile, mode {self._compiled.mode}) in {self.compile_seconds:.1f} s"
        if self.context.is_main:
            print(text)
            self.logger.log_text("compile", text)

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean loss entries over `train.validation_batches` batches of the validation split."""
        if self.valid_buffer is None or self.config.train.validation_batches < 1:
            return {}
        loss = self.parts.loss
        loss.eval()
        try:
            outputs = [loss(self.valid_buffer.sample()).detach() for _ in range(self.config.train.validation_batches)]
        finally:
            loss.train()
        metrics = {f"valid/{k}": v for k, v in _mean_scalars(outputs).items()}
        metrics[VALID_KEY] = sum(metrics[f"valid/{k}"] for k in self.parts.validation_keys)
        return metrics

    def _evaluation_due(self, epoch: int) -> bool:
        every = self.config.eval.every_epochs
        if self.env_factory is None or every < 1:
            return False
        return epoch % every == 0 or epoch == self.config.train.num_epochs

    def evaluate_policy(self, epoch: int) -> EvalResult:
        """R rollouts of the current weights, with RNGs seeded by `epoch`.

        The global RNG states are restored afterwards, so evaluations do not change training.
        """
        cfg = self.config
        if self._env is None:
            self._env = self.env_factory()
        policy = self.rollout_policy()
        saved = capture_rng_state()
        seed_everything(derive_seed(cfg.seed, 3, epoch))
        self.parts.policy.eval()
        try:
            result = evaluate(self._env, policy, cfg.eval.rollouts, max_steps=self.horizon, seed=derive_seed(cfg.seed, 4, epoch))
            if cfg.eval.video and self.video_env_factory is not None and self.run_dir is not None:
                self._write_video(policy, epoch)
        finally:
            self.parts.policy.train()
            restore_rng_state(saved)
        return result

    def _write_video(self, policy: RolloutPolicy, epoch: int) -> None:
        env = self.video_env_factory()
        try:
            frames = record_video(
                env,
                policy,
                max_steps=self.horizon,
                frame_key=("observation", "images", self.config.eval.video_camera),
                seed=derive_seed(self.config.seed, 5, epoch),
            )
        finally:
            env.close()
        write_video(self.run_dir / "videos" / f"epoch_{epoch:05d}.mp4", frames)

    @property
    def horizon(self) -> int:
        """Rollout horizon: `eval.horizon` or robomimic Table 5."""
        return self.config.eval.horizon or rollout_horizon(self.config.env, self.config.dataset_type)

    def rollout_policy(self) -> RolloutPolicy:
        """The policy as the evaluation env runs it (normalisation and device handled)."""
        return RolloutPolicy(
            self.parts.policy, normalizer=self.normalizer, device=self.device, deterministic=self.config.eval.deterministic
        )

    def _evaluate_selected(self) -> None:
        """Evaluate the selected checkpoints whose epochs had no rollouts (e.g. lowest validation loss)."""
        pending = self.selection.unevaluated()
        if not pending or self.env_factory is None or self.config.eval.every_epochs < 1 or self.run_dir is None:
            return
        current = {k: v.clone() for k, v in self.parts.loss.state_dict().items()}
        for tag, epoch in pending.items():
            self.parts.loss.load_state_dict(load_checkpoint(self.checkpoint_path(tag), self.device)["model"])
            self.selection.add_evaluation(epoch, self.evaluate_policy(epoch))
        self.parts.loss.load_state_dict(current)

    def _report(self) -> None:
        table = self.selection.table()
        print(f"\n{self.config.run_name}: policy selection (robomimic Sec. 4.5)\n{table}")
        if self.compile_seconds is not None:
            print(f"compile time: {self.compile_seconds:.1f} s (first training step, torch.compile)")
        self.logger.log_text("selection", table)
        if self.run_dir is not None:
            (self.run_dir / "selection.txt").write_text(table + "\n")
            print(self.outputs())

    def outputs(self) -> str:
        """Where the run's outputs are: the run folder, checkpoints, logs, learning curves and
        the rollout video of the best-success epoch (the last two when they were written)."""
        run = self.run_dir
        lines = [f"run folder:      {run}", f"checkpoints:     {run / 'checkpoints'}", f"logs:            {run / 'logs'}"]
        if (run / "learning_curves.png").is_file():
            lines.append(f"learning curves: {run / 'learning_curves.png'}")
        best = self.selection.best_success
        video = run / "videos" / f"epoch_{best:05d}.mp4" if best is not None else None
        if video is not None and video.is_file():
            lines.append(f"rollout video:   {video} (best success)")
        return "\n".join(lines)

    def close(self) -> None:
        """Close the evaluation env and the logger."""
        self.logger.close()
        if self._env is not None:
            self._env.close()
            self._env = None

    # ------------------------------------------------------------------ checkpoints

    def checkpoint_path(self, tag: str) -> Path:
        if self.run_dir is None:
            raise ValueError("this trainer has no run_dir: it writes no checkpoints")
        return self.run_dir / "checkpoints" / f"{tag}.pt"

    def save(self, tags: Iterable[str], *, final: bool = False) -> None:
        """Write the checkpoints named by `tags` (collective in a data-parallel run)."""
        rng = self.context.all_gather_object(capture_rng_state(self.generators))
        if not self.context.is_main or self.run_dir is None:
            return
        tags = set(tags)
        if "last" in tags and not (final or self.epoch % self.config.train.checkpoint_every == 0):
            tags.discard("last")
        if not tags:
            return
        payload = self.state_dict(rng)
        for tag in sorted(tags, key=SELECTION_TAGS.index):
            save_checkpoint(self.checkpoint_path(tag), payload)

    def state_dict(self, rng: list[dict[str, Any]] | None = None) -> dict[str, Any]:
        """The checkpoint payload (see `manipagents.trainers.checkpoint`)."""
        return {
            "config": config_to_dict(self.config),
            "epoch": self.epoch,
            "step": self.step,
            "model": self.parts.loss.state_dict(),
            "optimizers": {g.name: g.optimizer.state_dict() for g in self.parts.optimizers},
            "lr_schedulers": {name: schedule.state_dict() for name, schedule in self.lr_schedulers.items()},
            "normalizer": normalizer_state(self.normalizer),
            "specs": self.spec.to_dict(),
            "rng": rng if rng is not None else [capture_rng_state(self.generators)],
            "trainer": {"selection": self.selection.state_dict(), "logger": self.logger.state_dict()},
        }

    def load_state_dict(self, payload: Mapping[str, Any]) -> None:
        """Restore a checkpoint written by `save`, RNG states included."""
        self.parts.loss.load_state_dict(payload["model"])
        saved = payload["optimizers"]
        for group in self.parts.optimizers:
            if group.name not in saved:
                raise KeyError(f"the checkpoint has no state for optimiser {group.name!r} (it has {sorted(saved)})")
            group.optimizer.load_state_dict(saved[group.name])
        schedules = payload.get("lr_schedulers", {})
        if set(schedules) != set(self.lr_schedulers):
            raise ValueError(
                f"the checkpoint has learning-rate schedules for {sorted(schedules) or 'no optimiser'} but the "
                f"config schedules {sorted(self.lr_schedulers) or 'none'} (train.lr_epoch_schedule)"
            )
        for name, schedule in self.lr_schedulers.items():
            schedule.load_state_dict(schedules[name])
        if (self.normalizer is None) != (payload["normalizer"] is None):
            raise ValueError("the checkpoint and the config disagree on observation/action normalisation")
        if self.normalizer is not None:
            self.normalizer.load_state_dict(payload["normalizer"]["state"])
        rng = payload["rng"]
        if len(rng) != self.context.world_size:
            raise ValueError(f"the checkpoint was written by {len(rng)} processes, this run has {self.context.world_size}")
        restore_rng_state(rng[self.context.rank], self.generators)
        self.epoch, self.step = int(payload["epoch"]), int(payload["step"])
        self.selection.load_state_dict(payload["trainer"]["selection"])
        self.logger.load_state_dict(payload["trainer"]["logger"])


# ---------------------------------------------------------------------- helpers


def check_terms_are_isolated(out: TensorDictBase, groups: Sequence[OptimizerGroup]) -> None:
    """Raise when a group's `loss_*` terms give a non-zero gradient to another group's parameters.

    The trainer back-propagates the sum of all groups' terms once, which gives each group
    the gradient of its own terms only if no term reaches another group's parameters
    (a term that reads another network must read it detached or through its target copy).
    """
    for group in groups:
        others = {id(p): other.name for other in groups if other is not group for p in other.parameters}
        params = [p for other in groups if other is not group for p in other.parameters]
        if not params:
            continue
        total = sum(out.get(key) for key in group.loss_keys)
        grads = torch.autograd.grad(total, params, retain_graph=True, allow_unused=True)
        reached = sorted({others[id(p)] for p, g in zip(params, grads) if g is not None and bool(g.ne(0).any())})
        if reached:
            raise ValueError(
                f"the terms {list(group.loss_keys)} of optimiser {group.name!r} give gradients to the parameters of "
                f"optimiser(s) {reached}: a term that reads another optimiser's network must read it detached "
                "(or through its target copy), so that one backward of all terms gives each optimiser its own gradient"
            )


def _target_updates(updaters: Sequence[SoftUpdate]) -> Callable[[], None]:
    """One call stepping every target updater: a `SoftUpdate` as one `torch._foreach_lerp_`
    over its target and source tensors (what its `step()` computes, without walking its
    TensorDicts every step), any other updater through its `step()`.

    A `SoftUpdate`'s pairs are its loss's `target_<name>_params` children and their
    `<name>_params` sources, the naming TorchRL's target updaters rely on.
    """
    lerps, others = [], []
    for updater in updaters:
        if type(updater) is not SoftUpdate:
            others.append(updater)
            continue
        loss, target_tensors, source_tensors = updater.loss_module, [], []
        for name, targets in loss.named_children():
            if name.startswith("target_") and name.endswith("_params"):
                sources = getattr(loss, name.removeprefix("target_"))
                for key in sources.keys(True, True):
                    target_tensors.append(targets.get(key))
                    source_tensors.append(sources.get(key))
        lerps.append((target_tensors, source_tensors, 1 - updater.eps))

    def update() -> None:
        with torch.no_grad():
            for target, source, weight in lerps:
                torch._foreach_lerp_(target, source, weight)
        for updater in others:
            updater.step()

    return update


def _mean_scalars(outputs: Sequence[TensorDictBase]) -> dict[str, float]:
    """Mean over a list of loss outputs of every scalar entry."""
    if not outputs:
        return {}
    keys = [k for k, v in outputs[0].items(True, True) if v.ndim == 0]
    return {
        key_to_feature(k).replace(".", "/"): float(torch.stack([o.get(k) for o in outputs]).float().mean())
        for k in keys
    }


def _eval_metrics(result: EvalResult) -> dict[str, float]:
    return {
        "eval/success_rate": result.success_rate,
        "eval/return": result.mean_return,
        "eval/length": result.mean_length,
    }


def observation_keys(config: TrainConfig, source: Any) -> list[str]:
    """The observation feature names the networks read, checked against the dataset."""
    names = list(config.observation.keys or DEFAULT_OBSERVATION_KEYS[config.obs_mode])
    present = {key_to_feature(k) for k in source.as_tensordict().keys(True, True)}
    for name in names:
        if name not in present:
            available = sorted(n for n in present if n.startswith("observation."))
            raise DatasetError(
                f"observation {name!r} is not in the dataset {getattr(source, 'root', '')}{suggest(name, available)}; "
                f"available: {available} (set observation.keys=...)"
            )
    return names


def data_spec(source: Any, obs_names: Sequence[str]) -> DataSpec:
    """Shapes and dtypes of the chosen observations and of the action, from the data itself."""
    data = source.as_tensordict()
    shapes, dtypes = {}, {}
    for name in obs_names:
        value = data.get(feature_to_key(name))
        shapes[feature_to_key(name)] = tuple(value.shape[1:])
        dtypes[feature_to_key(name)] = str(value.dtype).removeprefix("torch.")
    action = data.get("action", None)
    if action is None or action.ndim != 2:
        raise DatasetError(f"dataset {getattr(source, 'root', '')} needs a flat 'action' feature [num_frames, action_dim]")
    return DataSpec(obs_shapes=shapes, obs_dtypes=dtypes, action_dim=int(action.shape[-1]))


def make_normalizer(config: TrainConfig, source: Any, spec: DataSpec) -> Normalizer | None:
    """The normaliser `config.observation` asks for (None if neither observations nor actions)."""
    modes: dict[str, str] = {}
    if config.observation.normalize:
        modes.update({key_to_feature(k): "mean_std" for k, s in spec.obs_shapes.items() if len(s) != 3})
    if config.observation.normalize_actions:
        modes["action"] = "min_max"
    return Normalizer(source.stats, modes) if modes else None


def normalizer_state(normalizer: Normalizer | None) -> dict[str, Any] | None:
    """What a checkpoint keeps of a normaliser: its modes and buffers."""
    if normalizer is None:
        return None
    return {"modes": dict(normalizer.modes), "state": normalizer.state_dict()}


def normalizer_from_state(state: Mapping[str, Any] | None) -> Normalizer | None:
    """Rebuild a normaliser from `normalizer_state` without the dataset."""
    if state is None:
        return None
    modes = dict(state["modes"])
    # placeholder statistics of the right shapes; the saved buffers replace them
    stats = {}
    for index, feature in enumerate(modes):
        shape = tuple(state["state"][f"shift_{index}"].shape)
        zeros, ones = np.zeros(shape), np.ones(shape)
        stats[feature] = {"mean": zeros, "std": ones, "min": -ones, "max": ones}
    normalizer = Normalizer(stats, modes)
    normalizer.load_state_dict(state["state"])
    return normalizer


def make_eval_env(
    config: TrainConfig,
    parts: AlgorithmParts,
    *,
    num_envs: int,
    obs_mode: str,
    seed: int,
    image_size: int = 84,
) -> EnvBase:
    """The evaluation env of `config`: `num_envs` batched tasks with the policy's transforms.

    Episodes end at the rollout horizon (`eval.horizon` or robomimic Table 5) and, with
    `eval.terminate_on_success`, at the first success.
    """
    from manipagents.envs import make_env

    horizon = config.eval.horizon or rollout_horizon(config.env, config.dataset_type)
    env = make_env(
        config.env,
        num_envs,
        obs_mode=obs_mode,
        horizon=horizon,
        seed=seed,
        parallel=config.eval.parallel and num_envs > 1,
        image_size=image_size,
        terminate_on_success=config.eval.terminate_on_success,
    )
    for transform in parts.env_transforms:
        env.append_transform(transform.clone())
    return env


def _image_size(spec: DataSpec) -> int | None:
    """Height of the policy's camera images (None when it reads none)."""
    sizes = {shape[0] for shape in spec.obs_shapes.values() if len(shape) == 3}
    if len(sizes) > 1:
        raise DatasetError(f"camera observations of different sizes {sorted(sizes)} cannot come from one env")
    return sizes.pop() if sizes else None


def build_parts(config: TrainConfig, spec: DataSpec, source: Any, device: torch.device) -> AlgorithmParts:
    """The algorithm's parts for `config`, created on `device`, with the cores set up
    as `train.precision` says ([`configure_cores`][manipagents.trainers.cores.configure_cores])."""
    with device:  # networks and optimiser states are created on the training device
        parts = build_algorithm(config, spec, source)
    configure_cores([parts.loss, parts.policy], bf16=config.train.precision == "bf16")
    return parts


def _replay_buffers(
    config: TrainConfig, parts: AlgorithmParts, source: Any, rank: int, device: torch.device, normalizer: Normalizer | None
):
    """The train (and validation) buffers sampling what the loss reads, normalised as configured,
    and their generators (checkpointed).

    On a CUDA device the entries the loss reads are copied to the device once, so batches
    are gathered there (no host-to-device copy of every batch); on the CPU the buffers read
    the memory-mapped dataset.
    """
    from manipagents.data.replay import make_replay_buffer

    train_cfg = config.train
    keys = parts.sample_keys(source)
    on_device = device.type == "cuda"
    common = dict(
        kind=parts.sample_kind,
        batch_size=train_cfg.batch_size,
        filter_key=train_cfg.filter_key,
        keys=keys,
        device=None if on_device else device,
        storage_device=device if on_device else None,
        **parts.sampler_kwargs,
    )
    if train_cfg.valid_split is not None and train_cfg.valid_split not in source.splits:
        raise DatasetError(
            f"dataset {getattr(source, 'root', '')} has no {train_cfg.valid_split!r} split (splits: {sorted(source.splits)}); "
            "set train.valid_split=none to train on every episode without validation"
        )
    train_buffer = make_replay_buffer(
        source, split=train_cfg.train_split, seed=derive_seed(config.seed, 1, rank), **common
    )
    valid_buffer = None
    if train_cfg.valid_split is not None and train_cfg.validation_batches > 0:
        valid_buffer = make_replay_buffer(source, split=train_cfg.valid_split, seed=derive_seed(config.seed, 2), **common)
    buffers = {"train": train_buffer, "valid": valid_buffer}
    buffers = {name: buffer for name, buffer in buffers.items() if buffer is not None}
    if normalizer is not None:
        normalizer.to(device)
        for buffer in buffers.values():
            buffer.append_transform(normalizer)
    generators = {name: buffer.sampler.generator for name, buffer in buffers.items()}
    return train_buffer, valid_buffer, generators


def _load_source_once_per_machine(config: TrainConfig, context: DistributedContext) -> Any:
    """The dataset, converted into the cache by local rank 0 before the other ranks on its
    machine open the cached copy (so no two processes convert it at once)."""
    if context.local_rank == 0:
        source = load_source(config)
    context.barrier()
    return source if context.local_rank == 0 else load_source(config)


def _shared_result(result: TrainResult, context: DistributedContext) -> TrainResult:
    """`result` with rank 0's run folder on every rank, returned once rank 0 has finished
    its final evaluations and written its report (the gather waits for it)."""
    run_dir = context.all_gather_object(result.run_dir)[0]
    return TrainResult(run_dir, result.selection, result.history)


def _replicated_parts(
    config: TrainConfig, spec: DataSpec, source: Any, device: torch.device, context: DistributedContext, *, init_weights: bool
) -> AlgorithmParts:
    """The parts built under the run's seed (`train.init_weights` loaded when `init_weights`),
    then each rank's RNGs seeded apart (the trainer's data-parallel wrapper copies rank 0's
    weights to every rank)."""
    seed_everything(config.seed)
    parts = build_parts(config, spec, source, device)
    if init_weights and config.train.init_weights is not None:
        parts.loss.load_state_dict(load_checkpoint(config.train.init_weights, device)["model"])
    seed_everything(derive_seed(config.seed, 0, context.rank))
    return parts


def _env_factories(
    config: TrainConfig,
    parts: AlgorithmParts,
    spec: DataSpec,
    env_factory: Callable[[AlgorithmParts], EnvBase] | None,
    *,
    wants_rollouts: bool,
) -> tuple[Callable[[], EnvBase] | None, Callable[[], EnvBase] | None]:
    """The evaluation and video env factories: none without rollouts, the caller's
    `env_factory`, or `config.env` through `make_eval_env`."""
    if config.eval.every_epochs < 1 or not wants_rollouts:
        return None, None
    if env_factory is not None:
        return (lambda: env_factory(parts)), None
    if config.env is None:
        raise ValueError(
            "no evaluation env: set env=... (e.g. env=Lift), or eval.every_epochs=0 to train without rollouts"
        )
    image_size = _image_size(spec)

    def evaluation_env() -> EnvBase:
        return make_eval_env(
            config, parts, num_envs=config.eval.num_envs, obs_mode=config.obs_mode,
            seed=derive_seed(config.seed, 4), image_size=image_size or 84,
        )

    def video_env() -> EnvBase:
        return make_eval_env(
            config, parts, num_envs=1, obs_mode="all", seed=derive_seed(config.seed, 5),
            image_size=image_size or config.eval.video_size,
        )

    return evaluation_env, video_env if config.eval.video else None


def train(
    config: TrainConfig,
    *,
    source: Any = None,
    env_factory: Callable[[AlgorithmParts], EnvBase] | None = None,
    callbacks: Sequence[Callback] = (),
    checkpoint: Mapping[str, Any] | None = None,
    run_dir: str | Path | None = None,
) -> TrainResult:
    """Train `config` end to end: dataset → replay buffer → loss → rollouts → checkpoints.

    Args:
        config: the run (see [`get_preset`][manipagents.trainers.get_preset] and
            [`apply_overrides`][manipagents.trainers.apply_overrides]).
        source: an opened dataset (default: `load_lerobot(config.dataset)`).
        env_factory: `env_factory(parts) -> EnvBase` building the batched evaluation
            env (default: `config.env` through `make_eval_env`; rollouts are
            skipped when there is no env and `eval.every_epochs` is 0).
        callbacks: called as `callback(trainer, epoch, metrics)` after every epoch.
        checkpoint: a loaded checkpoint to continue from (see `resume`).
        run_dir: the run folder (default: a new `output_dir/run_name/<timestamp>`).

    Runs data-parallel when launched by `torchrun` (see
    `manipagents.trainers.distributed`).
    """
    context, device = training_device(config)
    check_precision(config.train.precision, device)
    source = source if source is not None else _load_source_once_per_machine(config, context)
    config = with_dataset_env(config, source)
    spec = data_spec(source, observation_keys(config, source))
    parts = _replicated_parts(config, spec, source, device, context, init_weights=checkpoint is None)
    normalizer = make_normalizer(config, source, spec)
    train_buffer, valid_buffer, generators = _replay_buffers(config, parts, source, context.rank, device, normalizer)
    folder, logger = run_outputs(config, context, run_dir, log_hparams=checkpoint is None)
    if folder is not None:
        start_run_record(folder, config, source, resumed=checkpoint is not None)
    factory, video_factory = _env_factories(config, parts, spec, env_factory, wants_rollouts=context.is_main)
    trainer = OfflineTrainer(
        config,
        parts,
        spec,
        train_buffer=train_buffer,
        valid_buffer=valid_buffer,
        generators=generators,
        normalizer=normalizer,
        env_factory=factory,
        video_env_factory=video_factory,
        run_dir=folder,
        logger=logger,
        context=context,
        device=device,
        callbacks=callbacks,
    )
    if checkpoint is not None:
        trainer.load_state_dict(checkpoint)
    try:
        result = trainer.fit()
        if folder is not None:
            finish_run_record(folder, result.selection)
    finally:
        trainer.close()
    return _shared_result(result, context)


def resume(
    run: str | Path,
    *,
    overrides: Sequence[str] = (),
    source: Any = None,
    env_factory: Callable[[AlgorithmParts], EnvBase] | None = None,
    callbacks: Sequence[Callback] = (),
) -> TrainResult:
    """Continue an interrupted run from its `last` checkpoint.

    Args:
        run: the run folder (holding `checkpoints/last.pt`) or a checkpoint file.
        overrides: `key=value` changes on top of the saved config (e.g.
            `train.num_epochs=3000` to train longer).
        source, env_factory, callbacks: as in `train`.
    """
    run = Path(run)
    path = run / "checkpoints" / "last.pt" if run.is_dir() else run
    payload = load_checkpoint(path)
    config = apply_overrides(config_from_dict(payload["config"]), overrides)
    run_dir = path.parent.parent
    return train(config, source=source, env_factory=env_factory, callbacks=callbacks, checkpoint=payload, run_dir=run_dir)


@dataclass
class LoadedPolicy:
    """A trained policy rebuilt from a checkpoint, ready for rollouts.

    Attributes:
        policy: the rollout policy in `eval()` mode (normalisation included).
        parts: the algorithm's parts (`parts.env_transforms` must be added to the env).
        config: the run's config.
        epoch: the epoch the checkpoint was written at.
        spec: the observation/action specs the networks were built for.
    """

    policy: RolloutPolicy
    parts: AlgorithmParts
    config: TrainConfig
    epoch: int
    spec: dict[str, Any]

    def make_env(self, num_envs: int = 1, *, seed: int = 0) -> EnvBase:
        """The run's evaluation env with the transforms this policy needs."""
        spec = DataSpec.from_dict(self.spec)
        return make_eval_env(
            self.config, self.parts, num_envs=num_envs, obs_mode=self.config.obs_mode, seed=seed,
            image_size=_image_size(spec) or 84,
        )


def load_policy(path: str | Path, *, device: str | torch.device = "cpu") -> LoadedPolicy:
    """Rebuild the networks of a checkpoint from its config and specs (no dataset needed)."""
    payload = load_checkpoint(path, device)
    config = config_from_dict(payload["config"])
    parts = build_parts(config, DataSpec.from_dict(payload["specs"]), None, torch.device(device))
    parts.loss.load_state_dict(payload["model"])
    parts.policy.eval()
    normalizer = normalizer_from_state(payload["normalizer"])
    if normalizer is not None:
        normalizer.to(device)
    policy = RolloutPolicy(parts.policy, normalizer=normalizer, device=device, deterministic=config.eval.deterministic)
    return LoadedPolicy(policy=policy, parts=parts, config=config, epoch=int(payload["epoch"]), spec=payload["specs"])
