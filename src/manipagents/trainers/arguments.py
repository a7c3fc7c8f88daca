"""Command-line flags shared by training scripts: the data, seed and output of a run, and its budget.

The budget is robomimic App. B.2's protocol: N = 2000 epochs of M = 100 gradient steps,
R = 50 rollouts every E = 50 epochs; the examples default to CPU-sized values and expose
the four numbers (and the rollout horizon) as the same flags.
"""

from __future__ import annotations

import argparse
import typing
from pathlib import Path

import torch

from .config import LoggingConfig

__all__ = ["add_run_arguments", "run_overrides", "add_budget_arguments", "budget_overrides"]

LOGGERS = typing.get_args(typing.get_type_hints(LoggingConfig)["backend"])


def add_run_arguments(parser: argparse.ArgumentParser, *, preset: str, table: str, episodes: int = 100) -> None:
    """Add `--preset --dataset --env --episodes --seed --threads --out --logger` (`preset`: the default column).

    `--logger` sets `logging.backend`: `csv` unless given, whichever packages are installed.
    """
    parser.add_argument("--preset", default=preset, choices=("ph", "mh", "mg"), help=f"{table} column")
    parser.add_argument("--dataset", type=Path, help="a LeRobot dataset (default: generated Lift demonstrations)")
    parser.add_argument("--env", help="evaluation task (default: the dataset's)")
    parser.add_argument("--episodes", type=int, default=episodes, help="episodes of the generated dataset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=min(2, torch.get_num_threads()), help="torch threads")
    parser.add_argument("--out", type=Path, default=Path("runs"), help="where the run folder is created")
    parser.add_argument(
        "--logger",
        default="csv",
        choices=LOGGERS,
        help="where metrics go: csv files (default), tensorboard or wandb (each needs its package; "
        "WANDB_MODE=offline logs W&B without an account)",
    )


def run_overrides(args: argparse.Namespace, dataset: Path) -> list[str]:
    """The config overrides for the flags of `add_run_arguments`, training on `dataset`.

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> add_run_arguments(parser, preset="mh", table="Table 13")
        >>> run_overrides(parser.parse_args(["--threads", "1", "--logger", "tensorboard"]), Path("lift"))
        ['dataset=lift', 'seed=0', 'output_dir=runs', 'train.num_threads=1', 'logging.backend=tensorboard']
    """
    overrides = [
        f"dataset={dataset}",
        f"seed={args.seed}",
        f"output_dir={args.out}",
        f"train.num_threads={args.threads}",
        f"logging.backend={args.logger}",
    ]
    return overrides + ([f"env={args.env}"] if args.env else [])


def add_budget_arguments(
    parser: argparse.ArgumentParser,
    *,
    epochs: int,
    steps_per_epoch: int,
    eval_every: int,
    rollouts: int,
    horizon: int | None = None,
) -> None:
    """Add `--epochs --steps-per-epoch --eval-every --rollouts --horizon` with these defaults."""
    group = parser.add_argument_group("budget (robomimic App. B.2)")
    group.add_argument("--epochs", type=int, default=epochs, help="training epochs N (paper: 2000)")
    group.add_argument("--steps-per-epoch", type=int, default=steps_per_epoch, help="gradient steps per epoch M (paper: 100)")
    group.add_argument("--eval-every", type=int, default=eval_every, help="epochs between rollout evaluations E (paper: 50)")
    group.add_argument("--rollouts", type=int, default=rollouts, help="rollouts per evaluation R (paper: 50)")
    group.add_argument("--horizon", type=int, default=horizon, help="rollout length (default: robomimic Table 5)")


def budget_overrides(args: argparse.Namespace) -> list[str]:
    """The config overrides for the flags of `add_budget_arguments`.

    Rollouts run in batches of at most 10 envs.

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> add_budget_arguments(parser, epochs=60, steps_per_epoch=50, eval_every=30, rollouts=20)
        >>> budget_overrides(parser.parse_args(["--rollouts", "4"]))
        ['train.num_epochs=60', 'train.steps_per_epoch=50', 'eval.every_epochs=30', 'eval.rollouts=4', 'eval.num_envs=4']
    """
    overrides = [
        f"train.num_epochs={args.epochs}",
        f"train.steps_per_epoch={args.steps_per_epoch}",
        f"eval.every_epochs={args.eval_every}",
        f"eval.rollouts={args.rollouts}",
        f"eval.num_envs={min(args.rollouts, 10)}",
    ]
    if args.horizon is not None:
        overrides.append(f"eval.horizon={args.horizon}")
    return overrides
