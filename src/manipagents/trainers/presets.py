"""Named configurations from the robomimic paper's hyperparameter tables.

Preset names are ``<algorithm>/<obs_mode>/<dataset_type>``: ``bc/low_dim/ph`` is Table 6's
PH column, ``bc_rnn/image/mh`` Table 9's MH column, and so on. Every preset starts from
the protocol of App. B.2 for its observation mode (low-dim: N=2000 epochs of M=100
steps, evaluation every E=50 epochs; image: N=600, M=500, E=20; R=50 rollouts, horizons
from Table 5) and applies its table's column. New algorithms add theirs with
:func:`register_preset`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from manipagents.data.errors import suggest

# The hierarchical algorithms (HBC, Table 12; IRIS, Table 13) register their presets
# from their own module with ``register_preset("hbc/low_dim/ph", factory)``.

from .config import (
    ActorConfig,
    BCConfig,
    BCQConfig,
    BCRNNConfig,
    CQLConfig,
    ConfigError,
    EvalConfig,
    ObservationConfig,
    RNNConfig,
    TrainConfig,
    TrainingConfig,
)

__all__ = ["get_preset", "preset_names", "register_preset", "protocol", "rollout_horizon", "DATASET_TYPES"]

DATASET_TYPES = ("ph", "mh", "mg")

_PRESETS: dict[str, Callable[[], TrainConfig]] = {}

# robomimic Table 5: evaluation rollout horizon by task and dataset type.
_HORIZONS = {
    "Lift": {"ph": 400, "mh": 500, "mg": 400},
    "PickPlaceCan": {"ph": 400, "mh": 500, "mg": 400},
    "NutAssemblySquare": {"ph": 400, "mh": 500},
    "Transport": {"ph": 700, "mh": 1100},
    "ToolHang": {"ph": 700},
}
_ALIASES = {"Can": "PickPlaceCan", "Square": "NutAssemblySquare"}
_DEFAULT_HORIZON = {"ph": 400, "mh": 500, "mg": 400}


def rollout_horizon(env: str | None, dataset_type: str) -> int:
    """Evaluation rollout length for ``env`` and ``dataset_type`` (robomimic Table 5).

    Tasks outside the table use the Lift/Can row.
    """
    row = _HORIZONS.get(_ALIASES.get(env or "", env or ""), {})
    return row.get(dataset_type, _DEFAULT_HORIZON[dataset_type])


def protocol(obs_mode: str) -> tuple[TrainingConfig, EvalConfig]:
    """The training/evaluation protocol of App. B.2 for ``obs_mode``."""
    if obs_mode == "image":
        return TrainingConfig(num_epochs=600, steps_per_epoch=500), EvalConfig(every_epochs=20, rollouts=50)
    return TrainingConfig(num_epochs=2000, steps_per_epoch=100), EvalConfig(every_epochs=50, rollouts=50)


def register_preset(name: str, factory: Callable[[], TrainConfig]) -> None:
    """Register ``factory`` (a function returning a fresh config) under ``name``."""
    _PRESETS[name] = factory


def preset_names() -> list[str]:
    """All registered preset names."""
    return sorted(_PRESETS)


def get_preset(name: str) -> TrainConfig:
    """A fresh copy of preset ``name``."""
    try:
        factory = _PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}{suggest(name, _PRESETS)}; available: {preset_names()}") from None
    return factory()


def _base(algorithm: str, obs_mode: str, dataset_type: str, algo, **train_overrides) -> TrainConfig:
    train, evaluation = protocol(obs_mode)
    if dataset_type == "mg":  # App. B.2: MG datasets are not split
        train_overrides = {"train_split": None, "valid_split": None, **train_overrides}
    observation = ObservationConfig(num_keypoints=64 if obs_mode == "image" else 32)
    return TrainConfig(
        algorithm=algorithm,
        obs_mode=obs_mode,
        dataset_type=dataset_type,
        observation=observation,
        train=dataclasses.replace(train, **train_overrides),
        eval=evaluation,
        algo=algo,
    )


def _bc(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Tables 6 (low-dim) and 7 (image): MLP [1024, 1024], GMM with 5 modes, LR 1e-4;
    MG: no GMM, and LR 1e-3 for low-dim."""
    mg = dataset_type == "mg"
    algo = BCConfig(
        lr=1e-3 if mg and obs_mode == "low_dim" else 1e-4,
        actor=ActorConfig(head="deterministic" if mg else "gmm", mlp_dims=(1024, 1024), num_modes=5),
    )
    return _base("bc", obs_mode, dataset_type, algo)


def _bc_rnn(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Tables 8 (low-dim) and 9 (image): 2-layer LSTM (400 low-dim / 1000 image), no MLP,
    sequence length 10, GMM with 5 modes, LR 1e-4; MG: no GMM."""
    mg = dataset_type == "mg"
    algo = BCRNNConfig(
        lr=1e-4,
        actor=ActorConfig(head="deterministic" if mg else "gmm", mlp_dims=(), num_modes=5),
        rnn=RNNConfig(hidden_size=1000 if obs_mode == "image" else 400, num_layers=2, seq_len=10, horizon=10),
    )
    return _base("bc_rnn", obs_mode, dataset_type, algo)


def _bcq(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Tables 10 (low-dim) and 11 (image): VAE sampler (latent 14), 2 critics, lambda 0.75,
    [10, 100] action samples; MH: [1024, 1024] networks and a GMM prior; MG: LRs 1e-3,
    tau 5e-3 (low-dim MG: perturbation actor on)."""
    image, mh, mg = obs_mode == "image", dataset_type == "mh", dataset_type == "mg"
    big = (1024, 1024)
    algo = BCQConfig(
        critic_lr=1e-3 if mg or (image and dataset_type == "ph") else 1e-4,
        action_sampler_lr=1e-3 if mg else 1e-4,
        critic_dims=big if mh else (300, 400),
        actor_dims=big if mh else (300, 400),
        perturbation=mg and not image,
        vae_kl_weight=0.5 if mg or (mh and not image) else 0.05,
        vae_dims=big if image or mh else (300, 400),
        vae_prior="gmm" if mh else "normal",
        tau=5e-3 if mg else 5e-4,
        num_action_samples=10,
        num_eval_action_samples=100,
    )
    return _base("bcq", obs_mode, dataset_type, algo)


def _cql(obs_mode: str, dataset_type: str) -> TrainConfig:
    """Tables 14 (low-dim) and 15 (image): Q LR 1e-3 / policy LR 3e-4 (image: 1e-4 both),
    deterministic backup, Lagrange with tau=5, actor [300, 400], batch 1024 (image: 8)."""
    image = obs_mode == "image"
    algo = CQLConfig(
        critic_lr=1e-4 if image else 1e-3,
        actor_lr=1e-4 if image else 3e-4,
        actor_dims=(300, 400),
        critic_dims=(300, 400),
        deterministic_backup=True,
        bc_start_steps=0,
        lagrange_threshold=5.0,
    )
    return _base("cql", obs_mode, dataset_type, algo, batch_size=8 if image else 1024)


for _obs_mode in ("low_dim", "image"):
    for _dataset_type in DATASET_TYPES:
        for _algorithm, _factory in (("bc", _bc), ("bc_rnn", _bc_rnn), ("bcq", _bcq), ("cql", _cql)):
            register_preset(
                f"{_algorithm}/{_obs_mode}/{_dataset_type}",
                lambda f=_factory, o=_obs_mode, d=_dataset_type: f(o, d),
            )
