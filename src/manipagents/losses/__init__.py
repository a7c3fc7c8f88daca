"""One ``torchrl.objectives.LossModule`` per algorithm."""

from manipagents.losses.bc import LOSS_FUNCTIONS, BCLoss
from manipagents.losses.bc_rnn import BCRNNLoss
from manipagents.losses.bcq import BCQLoss
from manipagents.losses.cql import CQLLoss, CQLPolicy, TanhGaussianHead, make_tanh_gaussian_actor

__all__ = [
    "BCLoss",
    "BCQLoss",
    "BCRNNLoss",
    "CQLLoss",
    "CQLPolicy",
    "LOSS_FUNCTIONS",
    "TanhGaussianHead",
    "make_tanh_gaussian_actor",
]
