"""BC-RNN (robomimic App. C.1, Tables 8-9): its config, its builder and its presets.

`seq_len` windows through an LSTM/GRU; the rollout policy resets the hidden state every
`rnn.horizon` steps.

>>> from manipagents.trainers import get_preset
>>> rnn = get_preset("bc_rnn/image/ph").algo.rnn
>>> rnn.hidden_size, rnn.seq_len
(1000, 10)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from torchrl.objectives import LossModule

from ..builders import ActorConfig, RNNConfig, bc_actor, optimizer_group
from ..config import TrainConfig
from ..parts import Algorithm, AlgorithmParts, DataSpec
from ..presets import preset_config, table_presets
from .bc import BCConfig, bc_loss_options

__all__ = ["ALGORITHM", "BCRNNConfig", "bc_rnn_loss", "build_bc_rnn"]


@dataclass
class BCRNNConfig(BCConfig):
    """BC-RNN (robomimic App. C.1, Tables 8-9): BC through a recurrent core on windows.

    Attributes:
        rnn: the recurrent core and the rollout reset horizon.
        count_padding: average the loss over padded window steps too, as robomimic
            does (default: padded steps are masked out).
    """

    actor: ActorConfig = field(default_factory=lambda: ActorConfig(mlp_dims=()))
    rnn: RNNConfig = field(default_factory=RNNConfig)
    count_padding: bool = False


def bc_rnn_loss(actor: Any, algo: BCRNNConfig) -> LossModule:
    """The `BCRNNLoss` of `algo` over a (possibly goal-conditioned) recurrent `actor`."""
    from manipagents.losses import BCRNNLoss

    return BCRNNLoss(actor, count_padding=algo.count_padding, **bc_loss_options(algo))


def build_bc_rnn(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """BC-RNN: windows of `rnn.seq_len` steps, one Adam on the actor, a hidden-state-resetting rollout."""
    from manipagents.modules import RNNHorizonPolicy

    algo: BCRNNConfig = config.algo
    actor = bc_actor(config, spec, algo.actor, rnn=algo.rnn)
    policy = RNNHorizonPolicy(actor, rnn_horizon=algo.rnn.horizon)
    return AlgorithmParts(
        loss=bc_rnn_loss(actor, algo),
        optimizers=[
            optimizer_group("policy", actor, algo.lr, ("loss_actor",), weight_decay=algo.weight_decay, max_grad_norm=algo.max_grad_norm)
        ],
        policy=policy,
        sample_kind="sequence",
        sampler_kwargs={"seq_len": algo.rnn.seq_len},
        env_transforms=[policy.make_tensordict_primer()],
    )


def bc_rnn_preset(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Tables 8 (low-dim) and 9 (image): 2-layer LSTM (400 low-dim / 1000 image), no MLP,
    sequence length 10, GMM with 5 modes, LR 1e-4; MG: no GMM."""
    mg = dataset_type == "mg"
    algo = BCRNNConfig(
        lr=1e-4,
        actor=ActorConfig(head="deterministic" if mg else "gmm", mlp_dims=(), num_modes=5),
        rnn=RNNConfig(hidden_size=1000 if obs_mode == "image" else 400, num_layers=2, seq_len=10, horizon=10),
    )
    return preset_config("bc_rnn", obs_mode, dataset_type, algo)


ALGORITHM = Algorithm("bc_rnn", BCRNNConfig, build_bc_rnn, table_presets("bc_rnn", bc_rnn_preset))
