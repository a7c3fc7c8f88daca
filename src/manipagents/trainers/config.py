"""Typed run configurations, `key=value` overrides and their (de)serialisation: the machinery shared by all algorithms.

A run is described by one `TrainConfig`: the dataset, the evaluation env, the protocol
of robomimic App. B.2 (`train.num_epochs` N x `train.steps_per_epoch` M, evaluation every
`eval.every_epochs` E epochs with `eval.rollouts` R rollouts), the observation pipeline
and an algorithm section `algo` whose dataclass is the algorithm's own (declared in its
file under `manipagents/trainers/algorithms/` and listed by the registry). Configs are
plain dataclasses: they are saved in every checkpoint as a dict (`config_to_dict`) and
rebuilt strictly (`config_from_dict`), and command-line overrides use dotted `key=value`
pairs (`apply_overrides`). Unknown keys and ill-typed values are rejected with the key
at fault and a suggestion.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from manipagents.hints import suggest

__all__ = [
    "ConfigError",
    "TrainConfig",
    "ObservationConfig",
    "TrainingConfig",
    "EvalConfig",
    "LoggingConfig",
    "CollectorConfig",
    "algorithm_config_class",
    "apply_overrides",
    "config_to_dict",
    "config_from_dict",
    "load_config",
    "save_config",
]


class ConfigError(ValueError):
    """A configuration key or value is not what the config schema expects."""


# --------------------------------------------------------------------------- sections


@dataclass
class ObservationConfig:
    """Which observations the networks read and how they are encoded (robomimic App. D.1).

    Attributes:
        keys: LeRobot feature names (`"observation.robot0_eef_pos"`, ...); empty means
            the defaults of `obs_mode` (robomimic's low-dim set: end-effector position
            and quaternion, gripper joints and the object features; for images the same
            proprioception plus the agent-view and wrist cameras).
        normalize: standardise low-dim observations with the dataset statistics
            (robomimic's low-dim default is no normalisation).
        normalize_actions: map actions from their dataset range to `[-1, 1]` (and
            back at rollout); off by default since the datasets store `[-1, 1]` actions.
        image_core: `"resnet18"` (+ SpatialSoftmax + linear) or `"shallow_conv"`.
        image_pool: `"spatial_softmax"` or `"flatten"`; None for the core's own
            (ResNet-18: spatial softmax, shallow convolutions: flatten).
        image_feature_dim: output size of each image encoder.
        num_keypoints: SpatialSoftmax keypoints per image.
        learnable_temperature: learn the SpatialSoftmax temperature.
        crop_size: random-crop size in training (centre crop in evaluation), None for none.
    """

    keys: tuple[str, ...] = ()
    normalize: bool = False
    normalize_actions: bool = False
    image_core: Literal["resnet18", "shallow_conv"] = "resnet18"
    image_pool: Literal["spatial_softmax", "flatten"] | None = None
    image_feature_dim: int = 64
    num_keypoints: int = 32
    learnable_temperature: bool = False
    crop_size: int | None = 76


@dataclass
class TrainingConfig:
    """The optimisation protocol (robomimic App. B.2) and the data it samples.

    Attributes:
        num_epochs: N.
        steps_per_epoch: M gradient steps per epoch.
        batch_size: samples per gradient step (windows for sequence models).
        validation_batches: batches of the validation split averaged into the
            validation loss after each epoch (robomimic uses 10).
        train_split / valid_split: dataset splits to train and validate on; None trains
            on every episode / skips validation (the MG presets: robomimic trains on
            all of an MG dataset, App. B.2).
        filter_key: restrict both splits to a named subset of episodes.
        checkpoint_every: epochs between two writes of the resumable `last` checkpoint.
        num_threads: torch intra-op threads (None leaves torch's default).
        precision: `"fp32"`, or `"bf16"` to run the recurrent cores and image trunks
            in bfloat16 autocast (heads, losses and optimiser states stay float32; see
            `manipagents.trainers.cores`).
        init_weights: a checkpoint whose network weights the run starts from (fine-tuning:
            epochs, optimisers and RNG streams start afresh; the networks must match).
        compile: run the loss forward and backward and the optimiser steps through
            `torch.compile` (see `manipagents.trainers.compile`); the first step
            compiles (seconds to minutes, reported at the end of the run). Off by
            default: on the CPUs measured it made no step faster (benchmarks/README.md).
        compile_mode: `torch.compile`'s mode with `compile`: `"default"`, or
            `"reduce-overhead"` to replay the step as CUDA graphs on a GPU (no launch
            cost per kernel; the same as `"default"` on a CPU), `"max-autotune"`,
            `"max-autotune-no-cudagraphs"`.
        lr_schedule / lr_epoch_schedule / lr_decay_factor: robomimic's per-epoch
            learning-rate schedule of every optimiser (`learning_rate.scheduler_type`,
            `epoch_schedule`, `decay_factor`; see `manipagents.trainers.schedules`):
            an empty `lr_epoch_schedule` keeps the rates constant (robomimic's
            default); `"multistep"` multiplies them by the factor at each listed epoch;
            `"linear"` takes them down to `factor x` their initial value by the one
            listed epoch.
    """

    num_epochs: int = 2000
    steps_per_epoch: int = 100
    batch_size: int = 100
    validation_batches: int = 10
    train_split: str | None = "train"
    valid_split: str | None = "valid"
    filter_key: str | None = None
    checkpoint_every: int = 1
    num_threads: int | None = None
    precision: Literal["fp32", "bf16"] = "fp32"
    init_weights: str | None = None
    compile: bool = False
    compile_mode: Literal["default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"] = "default"
    lr_schedule: Literal["multistep", "linear"] = "multistep"
    lr_epoch_schedule: tuple[int, ...] = ()
    lr_decay_factor: float = 0.1

    def __post_init__(self) -> None:
        epochs = list(self.lr_epoch_schedule)
        if any(e < 1 for e in epochs) or epochs != sorted(set(epochs)):
            raise ConfigError(f"train.lr_epoch_schedule must list increasing epochs from 1, got {epochs}")
        if self.lr_schedule == "linear" and len(epochs) > 1:
            raise ConfigError(
                f"train.lr_schedule=linear takes one epoch, where the rate reaches its final value; got {epochs}"
            )
        if not 0.0 < self.lr_decay_factor:
            raise ConfigError(f"train.lr_decay_factor must be positive, got {self.lr_decay_factor}")
        if epochs and self.compile:
            raise ConfigError(
                "train.compile with a learning-rate schedule (train.lr_epoch_schedule) is not supported: the "
                "compiled optimiser step would recompile at every change of the rate; drop one of the two"
            )


@dataclass
class EvalConfig:
    """Evaluation rollouts in the simulator.

    Attributes:
        every_epochs: E (0 disables rollouts during training).
        rollouts: R rollouts per evaluation.
        horizon: maximum rollout length; None uses robomimic Table 5 for `env` and
            `dataset_type`.
        num_envs: environments stepped together (R is split across them).
        parallel: step the environments in worker processes (`ParallelEnv`).
        terminate_on_success: end an episode at the first success (robomimic's default).
        deterministic: act with the policy's deterministic sample (for a GMM, the most
            likely mode's mean) instead of sampling (robomimic samples a mode, with
            low-noise scales: App. J).
        video: write an mp4 of the first rollout of each evaluation when rendering works.
        video_camera: camera rendered into the video.
        video_size: video frame size when the policy reads no camera (image policies'
            videos show their own input size).
    """

    every_epochs: int = 50
    rollouts: int = 50
    horizon: int | None = None
    num_envs: int = 10
    parallel: bool = False
    terminate_on_success: bool = True
    deterministic: bool = False
    video: bool = False
    video_camera: str = "agentview"
    video_size: int = 256


@dataclass
class LoggingConfig:
    """Where metrics go.

    Attributes:
        backend: `"csv"` (always available), `"tensorboard"` or `"wandb"`.
        plot: write the learning-curve PNG (success rate and validation loss vs epoch).
        progress: show tqdm progress bars.
        project: project name for W&B.
    """

    backend: Literal["csv", "tensorboard", "wandb"] = "csv"
    plot: bool = True
    progress: bool = True
    project: str = "manipagents"


@dataclass
class CollectorConfig:
    """Where online trainers step their envs: TorchRL collectors in this process, in worker
    processes, or on the machines of a Ray cluster (read by online algorithms only).

    A collected batch holds the algorithm's `num_envs` envs whatever the backend: the
    workers split them (`envs_per_worker = num_envs / num_workers`), so the learning
    problem is the same on every backend and only where the envs step changes.

    Attributes:
        backend: `"local"` (one TorchRL `Collector` in the learner's process),
            `"multiprocess"` (a `MultiSyncCollector`: one process per worker on this
            machine) or `"ray"` (a `RayCollector`: one Ray actor per worker, on any node
            of a Ray cluster; needs the `distributed` extra).
        num_workers: collector workers; each steps its envs as one batched env. 1 with
            `backend="local"`.
        envs_per_worker: envs per worker; None splits the algorithm's `num_envs`
            evenly. When set, `num_workers * envs_per_worker` must equal it.
        address: the Ray cluster to join: None starts a Ray instance on this machine
            only (bound to 127.0.0.1), `"auto"` joins the cluster that `ray start` runs on
            this machine, `"HOST:PORT"` joins the cluster of that head node.
        cpus_per_worker: CPUs Ray reserves for each worker (Ray only).
    """

    backend: Literal["local", "multiprocess", "ray"] = "local"
    num_workers: int = 1
    envs_per_worker: int | None = None
    address: str | None = None
    cpus_per_worker: float = 1.0

    def __post_init__(self) -> None:
        if self.num_workers < 1:
            raise ConfigError(f"collector.num_workers must be at least 1, got {self.num_workers}")
        if self.backend == "local" and self.num_workers != 1:
            raise ConfigError(
                f"collector.backend=local steps every env in the learner's process (one worker), got "
                f"collector.num_workers={self.num_workers}: use collector.backend=multiprocess or ray for several"
            )
        if self.envs_per_worker is not None and self.envs_per_worker < 1:
            raise ConfigError(f"collector.envs_per_worker must be at least 1 or none, got {self.envs_per_worker}")
        if self.cpus_per_worker <= 0:
            raise ConfigError(f"collector.cpus_per_worker must be positive, got {self.cpus_per_worker}")


# --------------------------------------------------------------------------- algorithm sections


def algorithm_config_class(name: str) -> type:
    """The dataclass of `TrainConfig.algo` for algorithm `name` (from the algorithm registry)."""
    from .algorithms import get_algorithm

    return get_algorithm(name).config


def _default_algo() -> Any:
    return algorithm_config_class(TrainConfig.algorithm)()


# --------------------------------------------------------------------------- the run


@dataclass
class TrainConfig:
    """Everything that defines one offline training run.

    Attributes:
        algorithm: registered algorithm name (`"bc"`, `"bc_rnn"`, ...); selects the
            type of `algo`.
        dataset: LeRobot dataset folder.
        dataset_cache: memory-map cache folder for the dataset (None: the reader's default).
        env: evaluation task (`"Lift"`, ...); None reads it from the dataset metadata.
        dataset_type: `"ph"`, `"mh"` or `"mg"` (rollout horizons of Table 5).
        obs_mode: `"low_dim"` or `"image"`.
        seed: seeds torch, numpy, python, the samplers and the evaluation envs.
        device: training device (`"cpu"`, `"cuda"`, `"cuda:1"`); None picks CUDA
            when available.
        output_dir / name: the run is written to `output_dir/name`.
        observation / train / eval / logging / collector: see their classes.
        algo: the algorithm's hyperparameters.
    """

    algorithm: str = "bc_rnn"
    dataset: str | None = None
    dataset_cache: str | None = None
    env: str | None = None
    dataset_type: Literal["ph", "mh", "mg"] = "ph"
    obs_mode: Literal["low_dim", "image"] = "low_dim"
    seed: int = 0
    device: str | None = "cpu"
    output_dir: str = "runs"
    name: str | None = None
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    train: TrainingConfig = field(default_factory=TrainingConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    algo: Any = field(default_factory=_default_algo)

    def __post_init__(self) -> None:
        expected = algorithm_config_class(self.algorithm)
        if type(self.algo) is not expected:
            raise ConfigError(
                f"algo must be a {expected.__name__} for algorithm={self.algorithm!r}, "
                f"got {type(self.algo).__name__}"
            )

    @property
    def run_name(self) -> str:
        """`name`, or `<algorithm>_<obs_mode>_<dataset_type>_seed<seed>`."""
        return self.name or f"{self.algorithm}_{self.obs_mode}_{self.dataset_type}_seed{self.seed}"


# --------------------------------------------------------------------------- (de)serialisation


def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-compatible dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def config_from_dict(data: Mapping[str, Any]) -> TrainConfig:
    """Rebuild a `TrainConfig` from `config_to_dict`'s output, strictly.

    Missing keys take their defaults; unknown keys raise `ConfigError`.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"a config must be a mapping, got {type(data).__name__}")
    algorithm = data.get("algorithm", TrainConfig.algorithm)
    algo = _build(algorithm_config_class(algorithm), data.get("algo", {}), "algo")
    return _build(TrainConfig, data, "", algo=algo)


def _build(cls: type, data: Any, where: str, **fixed: Any) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'config'} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = dict(fixed)
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in names:
            raise ConfigError(f"unknown config key {path!r}{suggest(key, names)}; {_valid_keys(cls, where)}")
        if key in fixed:
            continue
        kwargs[key] = _coerce(hints[key], value, path)
    return cls(**kwargs)


def _valid_keys(cls: type, where: str) -> str:
    names = [f.name for f in dataclasses.fields(cls)]
    return f"valid keys{' under ' + repr(where) if where else ''}: {names}"


def _coerce(hint: Any, value: Any, path: str) -> Any:
    """Check / convert a parsed value (JSON scalars, lists, dicts) against a type hint."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return value if isinstance(value, hint) else _build(hint, value, path)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(option, value, path)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: {value!r} matches none of {args}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{path} must be one of {list(args)}, got {value!r}{suggest(str(value), map(str, args))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} must be a list, got {value!r}")
        item = args[0]
        return tuple(_coerce(item, v, f"{path}[{i}]") for i, v in enumerate(value))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported config type {hint!r}")


# --------------------------------------------------------------------------- overrides


def apply_overrides(config: TrainConfig, overrides: Iterable[str]) -> TrainConfig:
    """Return a copy of `config` with dotted `key=value` overrides applied.

    Values are parsed against the field's type: numbers, `true`/`false`,
    `none`/`null`, lists as `[1024,1024]`, `1024,1024` or `[]`, strings as is.
    `algorithm=NAME` is applied first and resets `algo` to that algorithm's defaults.

    >>> cfg = apply_overrides(TrainConfig(), ["train.batch_size=32", "algo.actor.mlp_dims=[64,64]"])
    >>> cfg.train.batch_size, cfg.algo.actor.mlp_dims
    (32, (64, 64))
    >>> apply_overrides(TrainConfig(), ["train.batchsize=32"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    manipagents.trainers.config.ConfigError: unknown config key 'train.batchsize' (did you mean 'batch_size'?); ...
    """
    pairs = []
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must be key=value (e.g. train.batch_size=100)")
        pairs.append((key.strip(), raw.strip()))
    data = config_to_dict(config)
    for key, raw in sorted(pairs, key=lambda kv: kv[0] != "algorithm"):
        if key == "algorithm":
            data["algo"] = config_to_dict(algorithm_config_class(raw)())
        _set_path(data, config, key, raw)
    return config_from_dict(data)


def _set_path(data: dict[str, Any], config: TrainConfig, key: str, raw: str) -> None:
    parts = key.split(".")
    cls: Any = TrainConfig
    node = data
    for depth, part in enumerate(parts):
        if cls is TrainConfig and part == "algo" and depth == 0:
            hint: Any = algorithm_config_class(data["algorithm"])
        else:
            names = [f.name for f in dataclasses.fields(cls)]
            if part not in names:
                where = ".".join(parts[:depth])
                raise ConfigError(
                    f"unknown config key {key!r}{suggest(part, names)}; {_valid_keys(cls, where)}"
                )
            hint = typing.get_type_hints(cls)[part]
        if depth == len(parts) - 1:
            if dataclasses.is_dataclass(hint):
                raise ConfigError(f"{key!r} is a config section; set one of its keys, e.g. {key}.{dataclasses.fields(hint)[0].name}=...")
            node[part] = _coerce(hint, _parse(hint, raw), key)
            return
        if not dataclasses.is_dataclass(hint):
            raise ConfigError(f"{'.'.join(parts[: depth + 1])!r} is a value, not a config section")
        node, cls = node[part], hint


def _parse(hint: Any, raw: str) -> Any:
    """Parse a command-line string according to the type hint it will be checked against."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if raw.lower() in ("none", "null") and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        return _parse(options[0], raw) if len(options) == 1 else _parse_scalar(raw)
    if origin is tuple:
        body = raw.strip()
        if body[:1] in "[(" and body[-1:] in "])":
            body = body[1:-1]
        items = [s.strip() for s in body.split(",") if s.strip()]
        return [_parse(args[0], s) for s in items]
    if hint is str or origin is Literal and all(isinstance(a, str) for a in args):
        return raw
    if hint is bool:
        lowered = raw.lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        return raw
    return _parse_scalar(raw)


def _parse_scalar(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        try:
            return float(raw)
        except ValueError:
            return raw


# --------------------------------------------------------------------------- files


def save_config(config: TrainConfig, path: str | Path) -> Path:
    """Write `config` as JSON."""
    path = Path(path)
    path.write_text(json.dumps(config_to_dict(config), indent=2) + "\n")
    return path


def load_config(path: str | Path) -> TrainConfig:
    """Read a config written by `save_config` (`.json`) or a `.yaml` file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ConfigError(f"{path} is not valid JSON: {error}") from None
    try:
        return config_from_dict(data)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
