"""Offline training: configs and presets, the training loop, evaluation, checkpoints, logging.

Example::

    from manipagents.trainers import apply_overrides, get_preset, train

    config = apply_overrides(get_preset("bc_rnn/low_dim/ph"), ["dataset=data/lift_ph", "env=Lift"])
    result = train(config)  # prints the best-success / lowest-valid-loss / last table
"""

from manipagents.trainers.algorithms import (
    AlgorithmParts,
    DataSpec,
    OptimizerGroup,
    algorithm_builders,
    build_algorithm,
    register_algorithm,
)
from manipagents.trainers.checkpoint import load_checkpoint, save_checkpoint
from manipagents.trainers.config import (
    ActorConfig,
    BCConfig,
    BCQConfig,
    BCRNNConfig,
    ConfigError,
    CQLConfig,
    EvalConfig,
    LoggingConfig,
    ObservationConfig,
    RNNConfig,
    TrainConfig,
    TrainingConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    register_algorithm_config,
    save_config,
)
from manipagents.trainers.arguments import add_budget_arguments, add_run_arguments, budget_overrides, run_overrides
from manipagents.trainers.cores import configure_cores
from manipagents.trainers.distributed import DistributedContext, init_distributed
from manipagents.trainers.evaluation import RolloutPolicy, evaluate, record_video
from manipagents.trainers.logging import RunLogger, make_logger, plot_learning_curves, write_video
from manipagents.trainers.offline import (
    LoadedPolicy,
    OfflineTrainer,
    TrainResult,
    build_parts,
    data_spec,
    load_policy,
    make_eval_env,
    observation_keys,
    resume,
    train,
)
from manipagents.trainers.presets import get_preset, preset_names, register_preset, rollout_horizon
from manipagents.trainers.hierarchical import HBCConfig, IRISConfig, PlannerConfig  # registers hbc and iris
from manipagents.trainers.selection import EvalResult, PolicySelection

__all__ = [
    "ActorConfig",
    "AlgorithmParts",
    "BCConfig",
    "BCQConfig",
    "BCRNNConfig",
    "CQLConfig",
    "ConfigError",
    "DataSpec",
    "DistributedContext",
    "EvalConfig",
    "EvalResult",
    "HBCConfig",
    "IRISConfig",
    "LoadedPolicy",
    "LoggingConfig",
    "ObservationConfig",
    "OfflineTrainer",
    "OptimizerGroup",
    "PlannerConfig",
    "PolicySelection",
    "RNNConfig",
    "RolloutPolicy",
    "RunLogger",
    "TrainConfig",
    "TrainResult",
    "TrainingConfig",
    "algorithm_builders",
    "apply_overrides",
    "build_algorithm",
    "build_parts",
    "config_from_dict",
    "config_to_dict",
    "configure_cores",
    "add_budget_arguments",
    "budget_overrides",
    "add_run_arguments",
    "run_overrides",
    "data_spec",
    "evaluate",
    "get_preset",
    "init_distributed",
    "load_checkpoint",
    "load_config",
    "load_policy",
    "make_eval_env",
    "make_logger",
    "observation_keys",
    "plot_learning_curves",
    "preset_names",
    "record_video",
    "register_algorithm",
    "register_algorithm_config",
    "register_preset",
    "resume",
    "rollout_horizon",
    "save_checkpoint",
    "save_config",
    "train",
    "write_video",
]
