"""One `torchrl.objectives.LossModule` per algorithm."""

from manipagents.losses._utils import bellman_target
from manipagents.losses.auxiliary import AuxiliaryStateLoss
from manipagents.losses.bc import LOSS_FUNCTIONS, BCLoss
from manipagents.losses.bc_rnn import BCRNNLoss
from manipagents.losses.bcq import BCQLoss
from manipagents.losses.cql import CQLLoss
from manipagents.losses.gail import GAILDiscriminatorLoss, HybridReward, gail_reward
from manipagents.losses.hbc import HBC_MODES, HBCLoss
from manipagents.losses.iris import IRISLoss
from manipagents.losses.ppo import KL_BETA_BOUNDS, PPO_LOSSES, PPO_VALUE_ESTIMATORS, adapt_kl_beta, make_ppo_loss

__all__ = [
    "AuxiliaryStateLoss",
    "KL_BETA_BOUNDS",
    "PPO_LOSSES",
    "PPO_VALUE_ESTIMATORS",
    "adapt_kl_beta",
    "make_ppo_loss",
    "BCLoss",
    "BCQLoss",
    "BCRNNLoss",
    "CQLLoss",
    "GAILDiscriminatorLoss",
    "HBCLoss",
    "HBC_MODES",
    "HybridReward",
    "IRISLoss",
    "LOSS_FUNCTIONS",
    "bellman_target",
    "gail_reward",
]
