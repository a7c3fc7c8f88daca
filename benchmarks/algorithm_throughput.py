"""Training-step throughput of HBC, IRIS, BCQ, CQL and image BC-RNN: ours vs robomimic 0.3.0 vs a bare PyTorch step.

One step is everything a trainer does per batch except sampling it: the losses, the
backward passes, every optimiser's step and the target updates —

* ours: :meth:`manipagents.trainers.OfflineTrainer.optimize` with the parts of the
  ``hbc/low_dim/ph`` / ``iris/low_dim/ph`` presets (Tables 12 and 13), of
  ``bcq/low_dim/ph`` and ``bcq/low_dim/mg`` (Table 10; perturbation actor on for MG)
  and of ``cql/low_dim/ph`` (Table 14), set up as ``train()`` does
  (:func:`~manipagents.trainers.cores.configure_cores`), in float32 and, for the
  algorithms with an LSTM (HBC, IRIS), with ``train.precision=bf16`` (the LSTM in
  bfloat16 autocast; left out, with "bf16: unsupported on this CPU", on a CPU without
  bfloat16 matrix support);
* robomimic 0.3.0: ``algo.process_batch_for_training`` + ``algo.train_on_batch`` with the
  same hyperparameters (HBC/IRIS: its paper-config generator's settings, planner latent
  16 as in the tables; BCQ/CQL: every field read from our preset);
* bare: the same layers as plain ``nn.Sequential`` / ``nn.LSTM`` modules with fused Adam
  and the same forward/backward passes: the eager-PyTorch cost of the arithmetic,
  without any library around it (ours passes it where its LSTM layer kernel saves
  more than its bookkeeping costs). HBC/IRIS: 2x400 LSTM + linear head, the planner's
  three 1024x1024 MLPs, for IRIS the BCQ VAE and two 300x400 critics with a 10-sample
  target, squared-error stand-ins for the losses. BCQ: VAE (encoder and decoder
  300x400, latent 14, closed-form KL), two 300x400 critics regressed on a 10-sample
  target from the decoder (through the target perturbation actor for MG, whose actor
  loss reads critic 1 with detached weights). CQL: tanh-Gaussian 300x400 actor with the
  entropy weight alpha, two 300x400 critics with a one-sample deterministic backup and
  the log-sum-exp over 3N = 30 proposals (N uniform, N from pi(.|s), N from pi(.|s')),
  the Lagrange weight alpha'.

* compiled: ours with ``train.compile=true`` (the loss forward and backward and the
  parameter update through ``torch.compile``; it compiles during the warm-up, and its
  compile time is printed); ``--no-compiled`` leaves it out.

The image BC-RNN (``bc_rnn_image``, preset ``bc_rnn/image/ph``, Table 9 shapes) reads
proprioception and two 84x84 uint8 cameras, random-cropped to 76: per camera a ResNet-18
trunk, a 64-keypoint spatial softmax and a linear layer to 64 features, then a 2x1000
LSTM and a 5-mode GMM; on CPU its batch is 4 windows of 10. Its bare step is the same
layers in plain PyTorch (torchvision's ResNet-18 trunk, the crop as one gather, the
spatial softmax written out), its robomimic step robomimic's ``VisualCore`` with
``ResNet18Conv``, ``SpatialSoftmax`` and ``CropRandomizer`` of the same sizes (images as
float CHW, as its loader hands them over). ``ours_chlast`` is ours with the convolution
weights in channels-last memory format (our encoder's images are channels-last already:
it permutes HWC frames to NCHW views).

Shapes are robomimic's Lift low-dim ones (19-D observation in 4 entries, 7-D action).
HBC/IRIS use batches of windows (``[B, T]``, 100 x 10); BCQ/CQL use transition batches
(``[B]``: observation, next observation, action, reward, terminated, done) of the
presets' sizes (BCQ 100, CQL 1024) unless ``--batch-size`` is given. Methods run in
alternating rounds of ``--steps`` steps on pinned threads; per-step medians
(wall-clock and process CPU time, which stays meaningful on a shared machine with one
thread) and the ratios are printed.
Run with ``python benchmarks/algorithm_throughput.py [--algorithms hbc iris bcq cql bc_rnn_image] [--threads 2] [--rounds 7]
[--out benchmarks/results/algorithm_throughput-DATE.txt]``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from itertools import pairwise
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn
from torch.func import functional_call

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import recorded  # noqa: E402

LOW_DIM = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
OBS_DIM, ACTION_DIM = sum(LOW_DIM.values()), 7
# the image agents' observations (robomimic App. E.2): proprioception and two 84x84 cameras
PROPRIO = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
CAMERAS, IMAGE_SIZE, CROP = ("agentview", "robot0_eye_in_hand"), 84, 76
SEQUENCE_ALGORITHMS = ("hbc", "iris", "bc_rnn_image")  # [B, T] windows, an LSTM actor: the bf16 variant applies
DATASETS = {"hbc": ("ph",), "iris": ("ph",), "bcq": ("ph", "mg"), "cql": ("ph",), "bc_rnn_image": ("ph",)}
DEFAULT_BATCH = {"bc_rnn_image": 4}  # the image model on CPU: batches of 4 windows (the preset trains 16 x 10)


def preset_name(algorithm: str, dataset: str) -> str:
    if algorithm == "bc_rnn_image":
        return f"bc_rnn/image/{dataset}"
    return f"{algorithm}/low_dim/{dataset}"


def observation_shapes(algorithm: str) -> dict:
    """The observation entries of `algorithm`'s networks (images HWC uint8)."""
    if algorithm == "bc_rnn_image":
        shapes = {("observation", k): (d,) for k, d in PROPRIO.items()}
        shapes.update({("observation", "images", c): (IMAGE_SIZE, IMAGE_SIZE, 3) for c in CAMERAS})
        return shapes
    return {("observation", k): (d,) for k, d in LOW_DIM.items()}


# --------------------------------------------------------------------------- ours


def _observation(shape: tuple, *lead: int) -> torch.Tensor:
    if len(shape) == 3:  # a camera: uint8 HWC, as stored
        return torch.randint(0, 256, (*lead, *shape), dtype=torch.uint8)
    return torch.randn(*lead, *shape)


def sequence_batch(shapes: dict, b: int, t: int) -> TensorDict:
    """Windows ``[B, T]`` with subgoals (the last frame of each window), as HBC/IRIS sample them."""
    obs = {k: _observation(s, b, t) for k, s in shapes.items()}
    return TensorDict(
        {
            **obs,
            **{("goal", *k): v[:, -1:].expand_as(v).clone() for k, v in obs.items()},
            "action": torch.rand(b, t, ACTION_DIM) * 2 - 1,
            "mask": torch.ones(b, t, dtype=torch.bool),
            "is_init": torch.zeros(b, t, 1, dtype=torch.bool).index_fill_(1, torch.tensor([0]), True),
            ("next", "reward"): torch.zeros(b, t, 1),
            ("next", "terminated"): torch.zeros(b, t, 1, dtype=torch.bool),
            ("next", "done"): torch.zeros(b, t, 1, dtype=torch.bool),
        },
        [b, t],
    )


def transition_batch(shapes: dict, b: int) -> TensorDict:
    """Transitions ``[B]`` (no time dim), as the BCQ/CQL samplers give them.

    BCQLoss and CQLLoss declare no ``in_keys``: they read their networks' observation
    entries at ``s`` and under ``"next"``, ``"action"``, ``("next", "reward")`` and the
    bootstrap flag (``("next", "done")`` as built without a dataset, ``("next",
    "terminated")`` for datasets that store it); a missing one raises a ``KeyError``
    naming it at the first step.
    """
    return TensorDict(
        {
            **{k: torch.randn(b, *s) for k, s in shapes.items()},
            **{("next", *k): torch.randn(b, *s) for k, s in shapes.items()},
            "action": torch.rand(b, ACTION_DIM) * 2 - 1,
            ("next", "reward"): torch.zeros(b, 1),
            ("next", "terminated"): torch.zeros(b, 1, dtype=torch.bool),
            ("next", "done"): torch.zeros(b, 1, dtype=torch.bool),
        },
        [b],
    )


def ours_step(
    algorithm: str, dataset: str, batch_size: int, seq_len: int, precision: str, *, compile: bool = False,
    channels_last: bool = False,
) -> Callable[[], object]:
    """Our trainer's step; `compile` sets `train.compile=true` (the step compiles during the
    warm-up; its compile time is printed), `channels_last` stores the convolutions' weights
    channels-last."""
    from manipagents.trainers import OfflineTrainer, build_algorithm, get_preset
    from manipagents.trainers.algorithms import DataSpec
    from manipagents.trainers.config import apply_overrides
    from manipagents.trainers.cores import configure_cores

    config = apply_overrides(
        get_preset(preset_name(algorithm, dataset)),
        [f"train.precision={precision}", f"train.batch_size={batch_size}", *(["train.compile=true"] if compile else [])],
    )
    shapes = observation_shapes(algorithm)
    spec = DataSpec(shapes, {k: "uint8" if len(s) == 3 else "float32" for k, s in shapes.items()}, ACTION_DIM)
    parts = build_algorithm(config, spec, None)
    configure_cores([parts.loss, parts.policy], bf16=precision == "bf16")  # as train() does
    if channels_last:
        parts.loss.to(memory_format=torch.channels_last)
    if algorithm in SEQUENCE_ALGORITHMS:
        batch = sequence_batch(shapes, batch_size, seq_len)
    else:
        batch = transition_batch(shapes, batch_size)
    trainer = OfflineTrainer(config, parts, spec, train_buffer=None)
    parts.loss.train()
    step = lambda: trainer.optimize(batch)  # noqa: E731
    step.trainer = trainer
    return step


# --------------------------------------------------------------------------- robomimic


def _configure_hierarchical(config, algorithm: str) -> None:
    algo = config.algo
    if algorithm == "hbc":
        planner, obs_groups = algo.planner, [config.observation.actor, config.observation.planner]
        subgoal_groups = [config.observation.planner.modalities.subgoal]
    else:
        planner = algo.value_planner.planner
        obs_groups = [
            config.observation.actor, config.observation.value_planner.planner, config.observation.value_planner.value,
        ]
        subgoal_groups = [config.observation.value_planner.planner.modalities.subgoal]
    for group in [g.modalities.obs for g in obs_groups] + subgoal_groups:
        group.low_dim, group.rgb = list(LOW_DIM), []
    # robomimic 0.3.0 writes the actor's goal keys to obs_config.actor["goal"] instead of
    # ["modalities"]["goal"], so its HBC/IRIS actor silently ignores the subgoal; declare
    # them where the actor reads them, for the goal-conditioned actor of the paper (App. C.1)
    config.observation.actor.modalities.goal.low_dim = list(LOW_DIM)
    algo.actor.optim_params.policy.learning_rate.initial = 1e-3
    algo.actor.rnn.hidden_dim = 400
    algo.actor.actor_layer_dims = ()
    planner.optim_params.goal_network.learning_rate.initial = 1e-3
    vae = planner.vae
    vae.enabled, vae.kl_weight, vae.latent_dim = True, 5e-4, 16
    vae.prior.learn = vae.prior.is_conditioned = vae.prior.use_gmm = vae.prior.gmm_learn_weights = True
    vae.prior.gmm_num_modes = 10
    vae.encoder_layer_dims = vae.decoder_layer_dims = vae.prior_layer_dims = (1024, 1024)
    if algorithm == "iris":
        value = algo.value_planner.value
        value.optim_params.critic.learning_rate.initial = 1e-3
        value.optim_params.action_sampler.learning_rate.initial = 1e-4
        value.target_tau = 5e-4
        value.action_sampler.vae.kl_weight = 0.5
        value.action_sampler.vae.latent_dim = 16


def _configure_bcq(config, ours) -> None:
    """robomimic's BCQ settings from our ``BCQConfig`` (Table 10)."""
    if ours.action_sampler != "vae" or ours.vae_prior != "normal":
        raise ValueError("the robomimic BCQ mapping covers the VAE sampler with a N(0, I) prior (low-dim PH / MG presets)")
    algo = config.algo
    algo.optim_params.critic.learning_rate.initial = ours.critic_lr
    algo.optim_params.action_sampler.learning_rate.initial = ours.action_sampler_lr
    algo.optim_params.actor.learning_rate.initial = ours.actor_lr
    algo.discount, algo.n_step, algo.target_tau = ours.gamma, ours.n_step, ours.tau
    algo.infinite_horizon = ours.infinite_horizon
    algo.critic.layer_dims = tuple(ours.critic_dims)
    algo.critic.ensemble.n, algo.critic.ensemble.weight = ours.num_critics, ours.ensemble_weight
    algo.critic.num_action_samples = ours.num_action_samples
    algo.critic.num_action_samples_rollout = ours.num_eval_action_samples
    algo.critic.max_gradient_norm = ours.max_grad_norm
    vae = algo.action_sampler.vae
    vae.latent_dim, vae.kl_weight = ours.vae_latent_dim, ours.vae_kl_weight
    vae.encoder_layer_dims = vae.decoder_layer_dims = vae.prior_layer_dims = tuple(ours.vae_dims)
    vae.prior.learn = False
    algo.actor.enabled = ours.perturbation
    algo.actor.perturbation_scale, algo.actor.layer_dims = ours.perturbation_scale, tuple(ours.actor_dims)


def _configure_cql(config, ours) -> None:
    """robomimic's CQL settings from our ``CQLConfig`` (Table 14)."""
    algo = config.algo
    algo.optim_params.critic.learning_rate.initial = ours.critic_lr
    algo.optim_params.actor.learning_rate.initial = ours.actor_lr
    algo.discount, algo.n_step, algo.target_tau = ours.gamma, ours.n_step, ours.tau
    algo.actor.bc_start_steps = ours.bc_start_steps
    algo.actor.target_entropy = "default" if ours.target_entropy == "auto" else ours.target_entropy
    algo.actor.layer_dims = tuple(ours.actor_dims)
    algo.actor.max_gradient_norm = algo.critic.max_gradient_norm = ours.max_grad_norm
    algo.critic.layer_dims = tuple(ours.critic_dims)
    algo.critic.ensemble.n = ours.num_critics
    algo.critic.num_random_actions = ours.num_random
    algo.critic.deterministic_backup = ours.deterministic_backup
    algo.critic.target_q_gap = ours.lagrange_threshold  # None or negative: fixed cql_weight
    algo.critic.cql_weight = ours.cql_weight


def robomimic_image_step(batch_size: int, seq_len: int, device: str = "cpu") -> Callable[[], object]:
    """robomimic 0.3.0's image BC-RNN-GMM (Table 9 shapes, every size read from our preset):
    ResNet-18 + SpatialSoftmax + linear per camera, crop randomizer, 2-layer LSTM, 5-mode GMM.

    Its images are float CHW in [0, 1], as its dataset loader hands them over.
    """
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.algo import algo_factory
    from robomimic.config import config_factory

    from manipagents.trainers import get_preset

    ours = get_preset(preset_name("bc_rnn_image", "ph"))
    config = config_factory("bc")
    cameras = [f"{c}_image" for c in CAMERAS]
    with config.values_unlocked():
        config.observation.modalities.obs.low_dim, config.observation.modalities.obs.rgb = list(PROPRIO), cameras
        rgb = config.observation.encoder.rgb
        rgb.core_kwargs.feature_dimension = ours.observation.image_feature_dim
        rgb.core_kwargs.backbone_class = "ResNet18Conv"
        rgb.core_kwargs.backbone_kwargs.pretrained = False
        rgb.core_kwargs.backbone_kwargs.input_coord_conv = False
        rgb.core_kwargs.pool_class = "SpatialSoftmax"
        rgb.core_kwargs.pool_kwargs.num_kp = ours.observation.num_keypoints
        rgb.core_kwargs.pool_kwargs.learnable_temperature = False
        rgb.core_kwargs.pool_kwargs.temperature = 1.0
        rgb.core_kwargs.pool_kwargs.noise_std = 0.0
        rgb.obs_randomizer_class = "CropRandomizer"
        rgb.obs_randomizer_kwargs.crop_height = rgb.obs_randomizer_kwargs.crop_width = ours.observation.crop_size
        rgb.obs_randomizer_kwargs.num_crops = 1
        rgb.obs_randomizer_kwargs.pos_enc = False
        algo = config.algo
        algo.optim_params.policy.learning_rate.initial = ours.algo.lr
        algo.actor_layer_dims = tuple(ours.algo.actor.mlp_dims)
        algo.gmm.enabled, algo.gmm.num_modes = True, ours.algo.actor.num_modes
        algo.rnn.enabled, algo.rnn.horizon = True, ours.algo.rnn.horizon
        algo.rnn.hidden_dim, algo.rnn.num_layers = ours.algo.rnn.hidden_size, ours.algo.rnn.num_layers
        config.train.seq_length, config.train.batch_size = seq_len, batch_size
    ObsUtils.initialize_obs_utils_with_config(config)
    shapes = {**{k: (d,) for k, d in PROPRIO.items()}, **{c: (3, IMAGE_SIZE, IMAGE_SIZE) for c in cameras}}
    model = algo_factory("bc", config, obs_key_shapes=shapes, ac_dim=ACTION_DIM, device=device)
    model.set_train()
    b, t = batch_size, seq_len
    batch = {
        "obs": {k: torch.rand(b, t, *s) if len(s) == 3 else torch.randn(b, t, *s) for k, s in shapes.items()},
        "actions": torch.rand(b, t, ACTION_DIM) * 2 - 1,
    }
    return lambda: model.train_on_batch(model.process_batch_for_training(batch), epoch=0)


def robomimic_step(algorithm: str, dataset: str, batch_size: int, seq_len: int, device: str = "cpu") -> Callable[[], object]:
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.algo import algo_factory
    from robomimic.config import config_factory

    from manipagents.trainers import get_preset

    if algorithm == "bc_rnn_image":
        return robomimic_image_step(batch_size, seq_len, device)
    config = config_factory(algorithm)
    t = seq_len if algorithm in SEQUENCE_ALGORITHMS else 1  # BCQ/CQL take index 0 of a length-1 sequence
    with config.values_unlocked():
        config.train.seq_length = t
        config.train.batch_size = batch_size
        if algorithm in SEQUENCE_ALGORITHMS:
            _configure_hierarchical(config, algorithm)
        else:
            config.observation.modalities.obs.low_dim, config.observation.modalities.obs.rgb = list(LOW_DIM), []
            configure = _configure_bcq if algorithm == "bcq" else _configure_cql
            configure(config, get_preset(preset_name(algorithm, dataset)).algo)
    ObsUtils.initialize_obs_utils_with_config(config)
    model = algo_factory(algorithm, config, obs_key_shapes={k: (d,) for k, d in LOW_DIM.items()}, ac_dim=ACTION_DIM, device=device)
    model.set_train()
    b = batch_size
    batch = {
        "obs": {k: torch.randn(b, t, d) for k, d in LOW_DIM.items()},
        "next_obs": {k: torch.randn(b, t, d) for k, d in LOW_DIM.items()},
        "actions": torch.rand(b, t, ACTION_DIM) * 2 - 1,
        "rewards": torch.zeros(b, t),
        "dones": torch.zeros(b, t),
        "goal_obs": None,
    }
    return lambda: model.train_on_batch(model.process_batch_for_training(batch), epoch=0)


# --------------------------------------------------------------------------- bare PyTorch


def _mlp(sizes: list[int]) -> nn.Sequential:
    # ours' ReLU (in place where autograd allows it), so both sides allocate alike
    from manipagents.modules.heads import ReLU

    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(ReLU())
    return nn.Sequential(*layers)


def _adam(groups: list[tuple[list[nn.Module | torch.Tensor], float]]) -> list[torch.optim.Adam]:
    """One fused Adam per ``(modules or tensors, lr)`` group."""
    optimizers = []
    for members, lr in groups:
        params = [p for m in members for p in (m.parameters() if isinstance(m, nn.Module) else [m])]
        optimizers.append(torch.optim.Adam(params, lr=lr, fused=True))
    return optimizers


def _soft_update(pairs: list[tuple[nn.Module, nn.Module]], tau: float) -> None:
    with torch.no_grad():
        for target, source in pairs:
            torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def _frozen(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``module(x)`` with detached parameters (gradients reach ``x`` only)."""
    return functional_call(module, {k: v.detach() for k, v in module.named_parameters()}, (x,))


def bare_hierarchical_step(algorithm: str, batch_size: int, seq_len: int) -> Callable[[], object]:
    b, t, latent, modes = batch_size, seq_len, 16, 10
    lstm, head = nn.LSTM(2 * OBS_DIM, 400, 2, batch_first=True), nn.Linear(400, ACTION_DIM)
    encoder = _mlp([2 * OBS_DIM, 1024, 1024, 2 * latent])
    decoder = _mlp([latent + OBS_DIM, 1024, 1024, OBS_DIM])
    prior = _mlp([OBS_DIM, 1024, 1024, modes * (2 * latent + 1)])
    groups = [[lstm, head], [encoder, decoder, prior]]
    if algorithm == "iris":
        sampler_encoder = _mlp([ACTION_DIM + OBS_DIM, 300, 400, 2 * latent])
        sampler_decoder = _mlp([latent + OBS_DIM, 300, 400, ACTION_DIM])
        critics = [_mlp([OBS_DIM + ACTION_DIM, 300, 400, 1]) for _ in range(2)]
        targets = [_mlp([OBS_DIM + ACTION_DIM, 300, 400, 1]) for _ in range(2)]
        groups += [[sampler_encoder, sampler_decoder], critics]
    optimizers = [torch.optim.Adam([p for m in g for p in m.parameters()], lr=1e-3, fused=True) for g in groups]
    obs, goal = torch.randn(b, t, OBS_DIM), torch.randn(b, OBS_DIM)
    action, next_obs = torch.rand(b, t, ACTION_DIM) * 2 - 1, torch.randn(b, OBS_DIM)

    def step() -> None:
        for optimizer in optimizers:
            optimizer.zero_grad(set_to_none=True)
        out, _ = lstm(torch.cat([obs, goal.unsqueeze(1).expand(b, t, OBS_DIM)], -1))
        loss = (head(out) - action).square().mean()
        s0 = obs[:, 0]
        mean, logvar = encoder(torch.cat([goal, s0], -1)).chunk(2, -1)
        z = mean + (0.5 * logvar).exp() * torch.randn_like(mean)
        loss = loss + (decoder(torch.cat([z, s0], -1)) - goal).square().mean() + 5e-4 * (prior(s0).square().mean() + logvar.mean())
        if algorithm == "iris":
            a0 = action[:, 0]
            mean, logvar = sampler_encoder(torch.cat([a0, s0], -1)).chunk(2, -1)
            z = mean + (0.5 * logvar).exp() * torch.randn_like(mean)
            loss = loss + (sampler_decoder(torch.cat([z, s0], -1)).tanh() - a0).square().mean() + 0.5 * logvar.mean()
            with torch.no_grad():
                nxt = next_obs.unsqueeze(1).expand(b, 10, OBS_DIM)
                candidates = sampler_decoder(torch.cat([torch.randn(b, 10, latent), nxt], -1)).tanh()
                q = torch.stack([q(torch.cat([nxt, candidates], -1)) for q in targets]).amax(0).amax(1)
            for critic in critics:
                loss = loss + (critic(torch.cat([s0, a0], -1)) - q).square().mean()
        loss.backward()
        for optimizer in optimizers:
            optimizer.step()
        if algorithm == "iris":
            with torch.no_grad():
                for target, critic in zip(targets, critics):
                    torch._foreach_lerp_(list(target.parameters()), list(critic.parameters()), 5e-4)

    return step


def bare_bcq_step(dataset: str, batch_size: int) -> Callable[[], object]:
    """BCQ's passes with the preset's sizes: VAE loss, 10-sample target, critic regression, (MG) actor."""
    from manipagents.trainers import get_preset

    cfg = get_preset(preset_name("bcq", dataset)).algo
    b, k, latent = batch_size, cfg.num_action_samples, cfg.vae_latent_dim
    encoder = _mlp([ACTION_DIM + OBS_DIM, *cfg.vae_dims, 2 * latent])
    decoder = _mlp([latent + OBS_DIM, *cfg.vae_dims, ACTION_DIM])
    critics = [_mlp([OBS_DIM + ACTION_DIM, *cfg.critic_dims, 1]) for _ in range(cfg.num_critics)]
    targets = [copy.deepcopy(c) for c in critics]
    groups = [([encoder, decoder], cfg.action_sampler_lr), (critics, cfg.critic_lr)]
    pairs = list(zip(targets, critics))
    if cfg.perturbation:
        actor = _mlp([OBS_DIM + ACTION_DIM, *cfg.actor_dims, ACTION_DIM])
        target_actor = copy.deepcopy(actor)
        groups.append(([actor], cfg.actor_lr))
        pairs.append((target_actor, actor))
    optimizers = _adam(groups)
    obs, next_obs = torch.randn(b, OBS_DIM), torch.randn(b, OBS_DIM)
    action = torch.rand(b, ACTION_DIM) * 2 - 1
    reward, not_done = torch.zeros(b, 1), torch.ones(b, 1)
    lam = cfg.ensemble_weight

    def perturb(net: nn.Module, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (a + cfg.perturbation_scale * net(torch.cat([s, a], -1)).tanh()).clamp(-1.0, 1.0)

    def step() -> None:
        for optimizer in optimizers:
            optimizer.zero_grad(set_to_none=True)
        mean, logvar = encoder(torch.cat([action, obs], -1)).chunk(2, -1)
        z = mean + (0.5 * logvar).exp() * torch.randn_like(mean)
        kl = 0.5 * (mean.square() + logvar.exp() - 1.0 - logvar).sum(-1)
        loss = (decoder(torch.cat([z, obs], -1)).tanh() - action).square().mean() + cfg.vae_kl_weight * kl.mean()
        with torch.no_grad():
            nxt = next_obs.unsqueeze(1).expand(b, k, OBS_DIM)
            candidates = decoder(torch.cat([torch.randn(b, k, latent), nxt], -1)).tanh()
            if cfg.perturbation:
                candidates = perturb(target_actor, nxt, candidates)
            q = torch.stack([target(torch.cat([nxt, candidates], -1)) for target in targets])  # [N, B, K, 1]
            y = reward + not_done * cfg.gamma * (lam * q.amin(0) + (1 - lam) * q.amax(0)).amax(1)
        state_action = torch.cat([obs, action], -1)
        for critic in critics:
            loss = loss + (critic(state_action) - y).square().mean()
        if cfg.perturbation:
            with torch.no_grad():
                sampled = decoder(torch.cat([torch.randn(b, latent), obs], -1)).tanh()
            loss = loss - _frozen(critics[0], torch.cat([obs, perturb(actor, obs, sampled)], -1)).mean()
        loss.backward()
        for optimizer in optimizers:
            optimizer.step()
        _soft_update(pairs, cfg.tau)

    return step


def bare_cql_step(batch_size: int) -> Callable[[], object]:
    """CQL-Lagrange's passes with the preset's sizes: SAC actor + alpha, backup, 3N-sample log-sum-exp, alpha'."""
    from manipagents.trainers import get_preset

    cfg = get_preset(preset_name("cql", "ph")).algo
    b, m = batch_size, cfg.num_random
    actor = _mlp([OBS_DIM, *cfg.actor_dims, 2 * ACTION_DIM])
    critics = [_mlp([OBS_DIM + ACTION_DIM, *cfg.critic_dims, 1]) for _ in range(cfg.num_critics)]
    targets = [copy.deepcopy(c) for c in critics]
    log_alpha, log_alpha_prime = torch.zeros((), requires_grad=True), torch.zeros((), requires_grad=True)
    optimizers = _adam(
        [([actor], cfg.actor_lr), (critics, cfg.critic_lr), ([log_alpha], cfg.actor_lr), ([log_alpha_prime], cfg.critic_lr)]
    )
    obs, next_obs = torch.randn(b, OBS_DIM), torch.randn(b, OBS_DIM)
    action = torch.rand(b, ACTION_DIM) * 2 - 1
    reward, not_done = torch.zeros(b, 1), torch.ones(b, 1)
    target_entropy, threshold = -float(ACTION_DIM), cfg.lagrange_threshold
    uniform_log_density = ACTION_DIM * math.log(0.5)
    half_log_2pi = 0.5 * math.log(2 * math.pi)

    def distribution(s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, log_scale = actor(s).chunk(2, -1)
        return loc.clamp(-9.0, 9.0), log_scale.exp().clamp(0.007, 7.5)

    def sample(loc: torch.Tensor, scale: torch.Tensor, n: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """tanh-Gaussian ``rsample`` ``[B, (n,) A]`` and log-density ``[B, (n)]``."""
        if n is not None:
            loc, scale = loc.unsqueeze(1).expand(b, n, ACTION_DIM), scale.unsqueeze(1).expand(b, n, ACTION_DIM)
        eps = torch.randn_like(loc)
        u = loc + scale * eps
        log_jacobian = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
        return u.tanh(), (-0.5 * eps.square() - scale.log() - half_log_2pi - log_jacobian).sum(-1)

    def step() -> None:
        for optimizer in optimizers:
            optimizer.zero_grad(set_to_none=True)
        loc, scale = distribution(obs)
        with torch.no_grad():
            next_loc, next_scale = distribution(next_obs)
        sampled, log_prob = sample(loc, scale)
        q_pi = torch.stack([_frozen(c, torch.cat([obs, sampled], -1)) for c in critics]).amin(0).squeeze(-1)
        loss = (log_alpha.detach().exp() * log_prob - q_pi).mean() - (log_alpha * (log_prob.detach() + target_entropy)).mean()
        with torch.no_grad():
            next_action, _ = sample(next_loc, next_scale)
            next_q = torch.stack([t(torch.cat([next_obs, next_action], -1)) for t in targets]).amin(0)
            y = reward + not_done * cfg.gamma * next_q
            current, current_log_prob = sample(loc, scale, m)
            following, following_log_prob = sample(next_loc, next_scale, m)
            proposals = torch.cat([torch.rand(b, m, ACTION_DIM) * 2 - 1, current, following], 1)
            log_densities = torch.cat([torch.full((b, m), uniform_log_density), current_log_prob, following_log_prob], 1)
        inputs = torch.cat([obs.unsqueeze(1).expand(b, 3 * m + 1, OBS_DIM), torch.cat([action.unsqueeze(1), proposals], 1)], -1)
        alpha_prime = log_alpha_prime.exp().clamp(0.0, 1e6)
        conservative = []
        for critic in critics:
            q = critic(inputs).squeeze(-1)  # [B, 3N + 1]
            gap = torch.logsumexp(q[:, 1:] - log_densities, -1).mean() - q[:, 0].mean()
            loss = loss + (q[:, :1] - y).square().mean() + alpha_prime.detach() * (gap - threshold)
            conservative.append(gap.detach())
        loss = loss - (alpha_prime * (torch.stack(conservative) - threshold)).mean()
        loss.backward()
        for optimizer in optimizers:
            optimizer.step()
        _soft_update(list(zip(targets, critics)), cfg.tau)

    return step


def bare_image_step(batch_size: int, seq_len: int) -> Callable[[], object]:
    """Image BC-RNN-GMM with our preset's sizes in plain PyTorch: per camera a random 76x76 crop
    (one gather), torchvision's ResNet-18 trunk, a 1x1 keypoint convolution with a spatial
    softmax and a linear layer; the 2-layer LSTM (native CPU kernels), the linear GMM head,
    the closed-form GMM NLL and fused Adam."""
    import torchvision

    from manipagents.trainers import get_preset

    ours = get_preset(preset_name("bc_rnn_image", "ph"))
    obs, rnn, k = ours.observation, ours.algo.rnn, ours.algo.actor.num_modes
    b, t, n = batch_size, seq_len, batch_size * seq_len
    trunks = [nn.Sequential(*list(torchvision.models.resnet18(weights=None).children())[:-2]) for _ in CAMERAS]
    side = math.ceil(obs.crop_size / 32)  # the trunk's output size
    keypoints = [nn.Conv2d(512, obs.num_keypoints, 1) for _ in CAMERAS]
    projections = [nn.Linear(2 * obs.num_keypoints, obs.image_feature_dim) for _ in CAMERAS]
    lin = torch.linspace(-1.0, 1.0, side)
    grid = torch.stack([lin.repeat(side), lin.repeat_interleave(side)], -1)  # (x, y) per flattened pixel
    low_dim = sum(PROPRIO.values())
    lstm = nn.LSTM(low_dim + len(CAMERAS) * obs.image_feature_dim, rnn.hidden_size, rnn.num_layers, batch_first=True)
    head = nn.Linear(rnn.hidden_size, k * (2 * ACTION_DIM + 1))
    (optimizer,) = _adam([([*trunks, *keypoints, *projections, lstm, head], ours.algo.lr)])
    proprio = torch.randn(b, t, low_dim)
    images = [torch.randint(0, 256, (n, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=torch.uint8) for _ in CAMERAS]
    action = torch.rand(b, t, ACTION_DIM) * 2 - 1
    span = torch.arange(obs.crop_size)
    half_log_2pi = 0.5 * math.log(2 * math.pi)

    def crop(x: torch.Tensor) -> torch.Tensor:
        top = torch.randint(0, IMAGE_SIZE - obs.crop_size + 1, (n, 1))
        left = torch.randint(0, IMAGE_SIZE - obs.crop_size + 1, (n, 1))
        return x[torch.arange(n).view(n, 1, 1), (top + span).unsqueeze(-1), (left + span).unsqueeze(-2)]

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        features = [proprio]
        for x, trunk, keypoint, project in zip(images, trunks, keypoints, projections):
            x = crop(x).permute(0, 3, 1, 2).float() / 255.0
            attention = torch.softmax(keypoint(trunk(x)).flatten(-2), -1)
            features.append(project((attention @ grid).flatten(1)).view(b, t, -1))
        torch.backends.mkldnn.enabled = False  # PyTorch's native LSTM kernels, as ours
        out = lstm(torch.cat(features, -1))[0]
        torch.backends.mkldnn.enabled = True
        loc, scale, logits = head(out).split((k * ACTION_DIM, k * ACTION_DIM, k), -1)
        loc = torch.tanh(loc).unflatten(-1, (k, ACTION_DIM))
        scale = (nn.functional.softplus(scale) + 1e-4).unflatten(-1, (k, ACTION_DIM))
        z = (action.unsqueeze(-2) - loc) / scale
        component = -(0.5 * z.square() + scale.log()).sum(-1) - ACTION_DIM * half_log_2pi
        nll = -torch.logsumexp(component + torch.log_softmax(logits, -1), -1).mean()
        nll.backward()
        optimizer.step()

    return step


def bare_step(algorithm: str, dataset: str, batch_size: int, seq_len: int) -> Callable[[], object]:
    if algorithm == "bc_rnn_image":
        return bare_image_step(batch_size, seq_len)
    if algorithm in SEQUENCE_ALGORITHMS:
        return bare_hierarchical_step(algorithm, batch_size, seq_len)
    if algorithm == "bcq":
        return bare_bcq_step(dataset, batch_size)
    return bare_cql_step(batch_size)


# --------------------------------------------------------------------------- timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=10, help="steps per method per round")
    parser.add_argument(
        "--batch-size", type=int, help="samples per batch (default: the preset's, 100 or 1024 for CQL; 4 for bc_rnn_image)"
    )
    parser.add_argument("--no-compiled", action="store_true", help="leave out the compiled step (train.compile=true)")
    parser.add_argument("--seq-len", type=int, default=10, help="window length of HBC/IRIS batches")
    parser.add_argument("--algorithms", nargs="+", default=list(DATASETS), choices=list(DATASETS))
    parser.add_argument("--json", help="also write the results to this file")
    parser.add_argument("--out", type=Path, help="also write the output, with its provenance header, to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with recorded(args.out, extra=f"{args.threads} threads"):
        run(args)


def run(args: argparse.Namespace) -> None:
    """Time every algorithm's methods in alternating rounds; print (and with `--json` write) the medians."""
    from manipagents.trainers import get_preset
    from manipagents.trainers.cores import cpu_bf16_unsupported_reason

    bf16 = cpu_bf16_unsupported_reason() is None
    if not bf16:
        print(f"bf16: unsupported on this CPU ({torch.backends.cpu.get_cpu_capability()})")
    results = {}
    for algorithm in args.algorithms:
        for dataset in DATASETS[algorithm]:
            name = preset_name(algorithm, dataset)
            batch_size = args.batch_size or DEFAULT_BATCH.get(algorithm) or get_preset(name).train.batch_size
            steps = {"ours": ours_step(algorithm, dataset, batch_size, args.seq_len, "fp32")}
            if not args.no_compiled:
                steps["compiled"] = ours_step(algorithm, dataset, batch_size, args.seq_len, "fp32", compile=True)
            if algorithm == "bc_rnn_image":
                steps["ours_chlast"] = ours_step(algorithm, dataset, batch_size, args.seq_len, "fp32", channels_last=True)
            if algorithm in SEQUENCE_ALGORITHMS and bf16:
                steps["ours_bf16"] = ours_step(algorithm, dataset, batch_size, args.seq_len, "bf16")
            steps["robomimic"] = robomimic_step(algorithm, dataset, batch_size, args.seq_len)
            steps["bare"] = bare_step(algorithm, dataset, batch_size, args.seq_len)
            wall: dict[str, list[float]] = {method: [] for method in steps}
            cpu: dict[str, list[float]] = {method: [] for method in steps}
            for step in steps.values():  # warm-up (the compiled step compiles on its second call)
                for _ in range(3):
                    step()
            if "compiled" in steps:
                print(f"{name}: compile time {steps['compiled'].trainer.compile_seconds:.1f} s (first compiled step)")
            for _ in range(args.rounds):
                for method, step in steps.items():
                    start, start_cpu = time.perf_counter(), time.process_time()
                    for _ in range(args.steps):
                        step()
                    wall[method].append((time.perf_counter() - start) / args.steps)
                    cpu[method].append((time.process_time() - start_cpu) / args.steps)
            results[name] = {"batch_size": batch_size}
            shape = f"{batch_size} x {args.seq_len}" if algorithm in SEQUENCE_ALGORITHMS else f"{batch_size} transitions"
            print(f"\n{name} (batch {shape}, {args.threads} threads, median of {args.rounds} rounds x {args.steps} steps)")
            for clock, times in (("wall", wall), ("process CPU", cpu)):
                medians = {method: statistics.median(values) for method, values in times.items()}
                results[name][clock] = {method: 1.0 / value for method, value in medians.items()}
                print(f" {clock} time:")
                for method, value in medians.items():
                    print(
                        f"  {method:<10} {1e3 * value:8.1f} ms/step  {1.0 / value:6.2f} steps/s  "
                        f"vs robomimic {medians['robomimic'] / value:.2f}x  vs bare {medians['bare'] / value:.2f}x",
                        flush=True,
                    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": args.threads, "steps_per_s": results}, f, indent=2)


if __name__ == "__main__":
    main()
