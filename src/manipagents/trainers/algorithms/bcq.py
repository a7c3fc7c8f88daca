"""BCQ (robomimic App. C.2, Tables 10-11, 19): its config, its builder and its presets.

A VAE (or GMM) action sampler, a critic ensemble and an optional perturbation actor, one
Adam each; at rollout the best of `num_eval_action_samples` sampled actions under `Q_1`.

>>> from manipagents.trainers import get_preset
>>> algo = get_preset("bcq/low_dim/mg").algo
>>> algo.perturbation, algo.tau
(True, 0.005)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from torchrl.objectives import SoftUpdate

from ..builders import bootstrap_flag, encoder_kwargs, optimizer_group
from ..config import TrainConfig
from ..parts import Algorithm, AlgorithmParts, DataSpec
from ..presets import preset_config, table_presets

__all__ = ["ALGORITHM", "BCQConfig", "build_bcq"]


@dataclass
class BCQConfig:
    """BCQ (robomimic App. C.2, Tables 10-11, 19).

    Attributes:
        critic_lr: CLR, Adam learning rate of the critic ensemble.
        action_sampler_lr: ASLR, learning rate of the action sampler.
        actor_lr: learning rate of the perturbation actor (robomimic: 1e-3).
        critic_dims: critic MLP hidden sizes.
        num_critics: critics in the ensemble.
        perturbation: use the perturbation actor ("Perturb Actor").
        rollout_perturbation: with the actor, also perturb the rollout policy's candidates
            (robomimic); false keeps the actor in the training target only, and the rollout
            policy ranks the sampler's own proposals.
        actor_dims: perturbation-actor MLP hidden sizes.
        perturbation_scale: bound of the perturbation (0.05).
        action_sampler: `"vae"` or `"gmm"` (Table 19's GMM sampler, a BC-GMM actor).
        vae_kl_weight / vae_dims / vae_latent_dim / vae_prior: the VAE sampler
            (KL weight, encoder/decoder/prior hidden sizes, latent size 14, `"normal"`
            or observation-conditioned `"gmm"` prior).
        gmm_dims / gmm_num_modes: the GMM sampler's MLP hidden sizes and modes (robomimic
            `action_sampler.actor_layer_dims` and `action_sampler.gmm.num_modes`: BC's actor,
            (1024, 1024) and 5, Table 19); `vae_dims` sizes the VAE sampler only.
        tau: target-network soft-update rate.
        num_action_samples: sampler draws per next state in the target (training).
        num_eval_action_samples: candidates of the argmax-Q rollout policy.
        ensemble_weight: lambda of the min/max target mix (0.75).
        gamma: discount.
        n_step: n-step returns.
        infinite_horizon: treat terminal states as absorbing.
        max_grad_norm: gradient-norm clipping of every network (None: none).
    """

    critic_lr: float = 1e-4
    action_sampler_lr: float = 1e-4
    actor_lr: float = 1e-3
    critic_dims: tuple[int, ...] = (300, 400)
    num_critics: int = 2
    perturbation: bool = False
    rollout_perturbation: bool = True
    actor_dims: tuple[int, ...] = (300, 400)
    perturbation_scale: float = 0.05
    action_sampler: Literal["vae", "gmm"] = "vae"
    vae_kl_weight: float = 0.05
    vae_dims: tuple[int, ...] = (300, 400)
    vae_latent_dim: int = 14
    vae_prior: Literal["normal", "gmm"] = "normal"
    gmm_dims: tuple[int, ...] = (1024, 1024)
    gmm_num_modes: int = 5
    tau: float = 5e-4
    num_action_samples: int = 10
    num_eval_action_samples: int = 100
    ensemble_weight: float = 0.75
    gamma: float = 0.99
    n_step: int = 1
    infinite_horizon: bool = False
    max_grad_norm: float | None = None


def _action_sampler(algo: BCQConfig, spec: DataSpec, encoder: dict[str, Any]):
    from manipagents.modules import VAE, PolicySampler, make_actor

    shapes = dict(spec.obs_shapes)
    if algo.action_sampler == "vae":
        return VAE(
            spec.action_dim,
            shapes,
            latent_dim=algo.vae_latent_dim,
            encoder_dims=algo.vae_dims,
            decoder_dims=algo.vae_dims,
            prior=algo.vae_prior,
            prior_dims=algo.vae_dims,
            output_squash="tanh",
            **encoder,
        )
    actor = make_actor(shapes, spec.action_dim, head="gmm", mlp_dims=algo.gmm_dims, num_modes=algo.gmm_num_modes, encoder_kwargs=encoder)
    return PolicySampler(actor)


def build_bcq(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """BCQ: action sampler, critic ensemble and optional perturbation actor; argmax-Q over sampled actions at rollout."""
    from manipagents.losses import BCQLoss
    from manipagents.modules import ArgmaxQPolicy, PerturbationActor, make_qvalue_ensemble

    algo: BCQConfig = config.algo
    shapes, encoder = dict(spec.obs_shapes), encoder_kwargs(config)
    sampler = _action_sampler(algo, spec, encoder)
    critic = make_qvalue_ensemble(shapes, spec.action_dim, num_critics=algo.num_critics, hidden_dims=algo.critic_dims, **encoder)
    actor = None
    if algo.perturbation:
        actor = PerturbationActor(shapes, spec.action_dim, algo.actor_dims, scale=algo.perturbation_scale, **encoder)
    loss = BCQLoss(
        sampler,
        critic,
        actor,
        kl_weight=algo.vae_kl_weight,
        ensemble_weight=algo.ensemble_weight,
        num_action_samples=algo.num_action_samples,
        gamma=algo.gamma,
        infinite_horizon=algo.infinite_horizon,
    )
    loss.set_keys(terminated=bootstrap_flag(source))
    clip = algo.max_grad_norm
    optimizers = [
        optimizer_group("action_sampler", loss.action_sampler_params, algo.action_sampler_lr, ("loss_action_sampler",), max_grad_norm=clip),
        optimizer_group("critic", loss.qvalue_network_params, algo.critic_lr, ("loss_qvalue",), max_grad_norm=clip),
    ]
    if actor is not None:
        optimizers.append(optimizer_group("actor", loss.actor_network_params, algo.actor_lr, ("loss_actor",), max_grad_norm=clip))
    rollout_actor = actor if algo.rollout_perturbation else None
    return AlgorithmParts(
        loss=loss,
        optimizers=optimizers,
        policy=ArgmaxQPolicy(sampler, critic, rollout_actor, num_samples=algo.num_eval_action_samples),
        sample_kind="transition",
        sampler_kwargs={"n_step": algo.n_step, "gamma": algo.gamma},
        validation_keys=("loss_action_sampler", "loss_qvalue"),
        updaters=[SoftUpdate(loss, tau=algo.tau)],
    )


def bcq_preset(obs_mode: str, dataset_type: str) -> TrainConfig:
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
    return preset_config("bcq", obs_mode, dataset_type, algo)


ALGORITHM = Algorithm("bcq", BCQConfig, build_bcq, table_presets("bcq", bcq_preset))
