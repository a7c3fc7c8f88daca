"""Offline training: configs and presets, the training loop, evaluation, checkpoints, logging.

For example:

```python
from manipagents.trainers import apply_overrides, get_preset, train

config = apply_overrides(get_preset("bc_rnn/low_dim/ph"), ["dataset=data/lift_ph", "env=Lift"])
result = train(config)  # prints the best-success / lowest-valid-loss / last table
```

"""

from manipagents.trainers.algorithms import algorithm_builders, algorithm_names, build_algorithm, get_algorithm
from manipagents.trainers.algorithms.bc import BCConfig
from manipagents.trainers.algorithms.bc_rnn import BCRNNConfig
from manipagents.trainers.algorithms.bcq import BCQConfig
from manipagents.trainers.algorithms.cql import CQLConfig
from manipagents.trainers.algorithms.gail_ppo import GAILPPOConfig
from manipagents.trainers.algorithms.hbc import HBCConfig, PlannerConfig
from manipagents.trainers.algorithms.iris import IRISConfig
from manipagents.trainers.builders import ActorConfig, RNNConfig, optimizer_group
from manipagents.trainers.checkpoint import load_checkpoint, save_checkpoint
from manipagents.trainers.config import (
    CollectorConfig,
    ConfigError,
    EvalConfig,
    LoggingConfig,
    ObservationConfig,
    TrainConfig,
    TrainingConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from manipagents.trainers.arguments import add_budget_arguments, add_run_arguments, budget_overrides, run_overrides
from manipagents.trainers.cores import Bf16UnsupportedError, configure_cores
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
from manipagents.trainers.online import OnlineTrainer, resume_online, train_online
from manipagents.trainers.parts import Algorithm, AlgorithmParts, DataSpec, OptimizerGroup
from manipagents.trainers.presets import get_preset, preset_names, rollout_horizon
from manipagents.trainers.selection import EvalResult, PolicySelection

__all__ = [
    "Bf16UnsupportedError",
    "ActorConfig",
    "Algorithm",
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
    "GAILPPOConfig",
    "HBCConfig",
    "IRISConfig",
    "LoadedPolicy",
    "LoggingConfig",
    "CollectorConfig",
    "ObservationConfig",
    "OfflineTrainer",
    "OnlineTrainer",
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
    "algorithm_names",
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
    "get_algorithm",
    "get_preset",
    "init_distributed",
    "load_checkpoint",
    "load_config",
    "load_policy",
    "make_eval_env",
    "make_logger",
    "observation_keys",
    "optimizer_group",
    "plot_learning_curves",
    "preset_names",
    "record_video",
    "resume",
    "resume_online",
    "rollout_horizon",
    "save_checkpoint",
    "save_config",
    "train",
    "train_online",
    "write_video",
]
