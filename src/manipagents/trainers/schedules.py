"""Per-epoch learning-rate schedules, as robomimic 0.3.0 builds them (`lr_scheduler_from_optim_params`).

`train.lr_epoch_schedule` empty keeps every learning rate constant (robomimic's default).
Otherwise every optimiser's rate follows `train.lr_schedule`, stepped once at the end of
every epoch (robomimic's `Algo.on_epoch_end`), from its initial rate `lr_0`:

- `"multistep"`: `lr_0 * decay_factor ** (number of milestones <= epoch)`, the milestones
  being `lr_epoch_schedule` (`torch.optim.lr_scheduler.MultiStepLR`);
- `"linear"`: from `lr_0` down to `lr_0 * decay_factor` at epoch `E`, the schedule's one
  entry, then constant: `lr_0 * (1 + (decay_factor - 1) * min(epoch, E) / E)`
  (`torch.optim.lr_scheduler.LinearLR`).
"""

from __future__ import annotations

import torch

from .config import TrainingConfig

__all__ = ["lr_scheduler"]


def lr_scheduler(train: TrainingConfig, optimizer: torch.optim.Optimizer) -> torch.optim.lr_scheduler.LRScheduler | None:
    """The per-epoch schedule of `train` for `optimizer` (None: constant rates).

    Examples:
        >>> from manipagents.trainers.config import TrainingConfig
        >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
        >>> schedule = lr_scheduler(TrainingConfig(lr_schedule="linear", lr_epoch_schedule=(4,)), opt)
        >>> for _ in range(2):
        ...     schedule.step()
        >>> round(opt.param_groups[0]["lr"], 6)  # halfway down to 0.1 x 1e-3
        0.00055
    """
    milestones = list(train.lr_epoch_schedule)
    if not milestones:
        return None
    if train.lr_schedule == "linear":
        (end,) = milestones
        return torch.optim.lr_scheduler.LinearLR(optimizer, start_factor=1.0, end_factor=train.lr_decay_factor, total_iters=end)
    return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=milestones, gamma=train.lr_decay_factor)
