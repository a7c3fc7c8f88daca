"""One ``torchrl.objectives.LossModule`` per algorithm."""

from manipagents.losses.bc import LOSS_FUNCTIONS, BCLoss
from manipagents.losses.bc_rnn import BCRNNLoss

__all__ = ["BCLoss", "BCRNNLoss", "LOSS_FUNCTIONS"]
