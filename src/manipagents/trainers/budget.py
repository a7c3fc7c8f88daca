"""A training run's budget as command-line flags: the N, M, E and R of robomimic App. B.2.

The paper trains N = 2000 epochs of M = 100 gradient steps and evaluates R = 50
rollouts every E = 50 epochs; the examples default to CPU-sized values and expose the
four numbers (and the rollout horizon) as the same flags.
"""

from __future__ import annotations

import argparse

__all__ = ["add_budget_arguments", "budget_overrides"]


def add_budget_arguments(
    parser: argparse.ArgumentParser,
    *,
    epochs: int,
    steps_per_epoch: int,
    eval_every: int,
    rollouts: int,
    horizon: int | None = None,
) -> None:
    """Add ``--epochs --steps-per-epoch --eval-every --rollouts --horizon`` with these defaults."""
    group = parser.add_argument_group("budget (robomimic App. B.2)")
    group.add_argument("--epochs", type=int, default=epochs, help="training epochs N (paper: 2000)")
    group.add_argument("--steps-per-epoch", type=int, default=steps_per_epoch, help="gradient steps per epoch M (paper: 100)")
    group.add_argument("--eval-every", type=int, default=eval_every, help="epochs between rollout evaluations E (paper: 50)")
    group.add_argument("--rollouts", type=int, default=rollouts, help="rollouts per evaluation R (paper: 50)")
    group.add_argument("--horizon", type=int, default=horizon, help="rollout length (default: robomimic Table 5)")


def budget_overrides(args: argparse.Namespace) -> list[str]:
    """The config overrides for the flags of :func:`add_budget_arguments`.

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
