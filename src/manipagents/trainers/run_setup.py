"""What every trainer does before its first step: seeds, the device and threads, the dataset, the run folder and its logger.

The offline and the online trainer share these steps, so that a run of either lays out
its folder (`config.json`, the logs, the learning curves) and derives its random streams
the same way.
"""

from __future__ import annotations

import random
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import TrainConfig, apply_overrides, config_to_dict, save_config
from .distributed import DistributedContext, init_distributed
from .logging import RunLogger, make_logger

__all__ = ["derive_seed", "seed_everything", "load_source", "training_device", "with_dataset_env", "run_outputs"]


def derive_seed(seed: int, *stream: int) -> int:
    """An independent 31-bit seed for stream `stream` of run seed `seed`."""
    return int(np.random.SeedSequence([seed, *stream]).generate_state(1)[0] & 0x7FFFFFFF)


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and python's RNGs."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def load_source(config: TrainConfig) -> Any:
    """The LeRobot dataset at `config.dataset` (converted into `config.dataset_cache` once)."""
    from manipagents.data import load_lerobot

    if config.dataset is None:
        raise ValueError("no dataset: set dataset=PATH (a LeRobot dataset folder)")
    return load_lerobot(config.dataset, cache_dir=config.dataset_cache)


def _run_dir(config: TrainConfig) -> Path:
    """A new `output_dir/run_name/<date-time>` folder (suffixed when two runs start in the same second)."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    root = Path(config.output_dir) / config.run_name
    run_dir = root / stamp
    suffix = 1
    while run_dir.exists():
        run_dir = root / f"{stamp}-{suffix}"
        suffix += 1
    run_dir.mkdir(parents=True)
    return run_dir


def training_device(config: TrainConfig) -> tuple[DistributedContext, torch.device]:
    """This process's place in a data-parallel run and its device; sets `train.num_threads`."""
    context, device = init_distributed(config.device)
    device = device or torch.device(config.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if config.train.num_threads is not None:
        torch.set_num_threads(config.train.num_threads)
    return context, device


def with_dataset_env(config: TrainConfig, source: Any) -> TrainConfig:
    """`config` with `env` read from the dataset's metadata when it names none."""
    if config.env is not None:
        return config
    name = getattr(source, "meta", {}).get("env", {}).get("name")
    return apply_overrides(config, [f"env={name}"]) if name else config


def run_outputs(
    config: TrainConfig, context: DistributedContext, run_dir: str | Path | None, *, log_hparams: bool
) -> tuple[Path | None, RunLogger]:
    """The run folder (with `config.json`) and the metric logger; nothing is written off rank 0."""
    if not context.is_main:
        return None, RunLogger(None)
    folder = Path(run_dir) if run_dir is not None else _run_dir(config)
    folder.mkdir(parents=True, exist_ok=True)
    save_config(config, folder / "config.json")
    backend = make_logger(config.logging.backend, exp_name="logs", log_dir=folder, project=config.logging.project)
    logger = RunLogger(backend, folder / "learning_curves.png" if config.logging.plot else None)
    if log_hparams:
        logger.log_hparams(config_to_dict(config))
    return folder, logger
