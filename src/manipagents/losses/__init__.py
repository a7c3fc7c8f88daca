"""One ``torchrl.objectives.LossModule`` per algorithm."""

from manipagents.losses.bc import LOSS_FUNCTIONS, BCLoss
from manipagents.losses.bc_rnn import BCRNNLoss
from manipagents.losses.bcq import BCQLoss
from manipagents.losses.cql import CQLLoss, CQLPolicy, TanhGaussianHead, make_tanh_gaussian_actor
from manipagents.losses.hbc import HBC_MODES, HBCLoss
from manipagents.losses.iris import IRISLoss

__all__ = [
    "BCLoss",
    "BCQLoss",
    "BCRNNLoss",
    "CQLLoss",
    "CQLPolicy",
    "HBCLoss",
    "HBC_MODES",
    "IRISLoss",
    "LOSS_FUNCTIONS",
    "TanhGaussianHead",
    "make_tanh_gaussian_actor",
]
