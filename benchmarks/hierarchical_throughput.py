"""Training-step throughput of HBC and IRIS: ours vs robomimic 0.3.0 vs a bare PyTorch step.

One step is everything a trainer does per batch except sampling it: the losses, the
backward passes, every optimiser's step and (IRIS) the target update —

* ours: :meth:`manipagents.trainers.OfflineTrainer.optimize` with the parts of the
  ``hbc/low_dim/ph`` / ``iris/low_dim/ph`` presets (Tables 12 and 13), set up as
  ``train()`` does (:func:`~manipagents.trainers.cores.configure_cores`), in float32 and
  with ``train.precision=bf16`` (the LSTM in bfloat16 autocast);
* robomimic 0.3.0: ``algo.process_batch_for_training`` + ``algo.train_on_batch`` with the
  same hyperparameters (its paper-config generator's HBC/IRIS settings, planner latent
  16 as in the tables);
* bare: the same layers (2x400 LSTM + linear head, the planner's three 1024x1024 MLPs,
  for IRIS the BCQ VAE and two 300x400 critics with a 10-sample target) as plain
  ``nn.Sequential`` / ``nn.LSTM`` modules with squared-error losses and fused Adam: the
  eager-PyTorch cost of the arithmetic, without any library around it.

Shapes are robomimic's Lift low-dim ones (19-D observation in 4 entries, 7-D action),
batches of 100 windows of 10 steps. Methods run in alternating rounds of ``--steps``
steps on pinned threads; per-step medians (wall-clock and process CPU time, which
stays meaningful on a shared machine with one thread) and the ratios are printed.
Run with ``python benchmarks/hierarchical_throughput.py [--threads 2] [--rounds 7]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from itertools import pairwise

import torch
from tensordict import TensorDict
from torch import nn

LOW_DIM = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
OBS_DIM, ACTION_DIM = sum(LOW_DIM.values()), 7


# --------------------------------------------------------------------------- ours


def ours_step(algorithm: str, batch_size: int, seq_len: int, precision: str) -> Callable[[], object]:
    from manipagents.trainers import OfflineTrainer, build_algorithm, get_preset
    from manipagents.trainers.algorithms import DataSpec
    from manipagents.trainers.config import apply_overrides
    from manipagents.trainers.cores import configure_cores

    config = apply_overrides(get_preset(f"{algorithm}/low_dim/ph"), [f"train.precision={precision}"])
    shapes = {("observation", k): (d,) for k, d in LOW_DIM.items()}
    spec = DataSpec(shapes, {k: "float32" for k in shapes}, ACTION_DIM)
    parts = build_algorithm(config, spec, None)
    configure_cores([parts.loss, parts.policy], bf16=precision == "bf16")  # as train() does
    b, t = batch_size, seq_len
    obs = {k: torch.randn(b, t, *s) for k, s in shapes.items()}
    batch = TensorDict(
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
    trainer = OfflineTrainer(config, parts, spec, train_buffer=None)
    parts.loss.train()
    return lambda: trainer.optimize(batch)


# --------------------------------------------------------------------------- robomimic


def robomimic_step(algorithm: str, batch_size: int, seq_len: int) -> Callable[[], object]:
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.algo import algo_factory
    from robomimic.config import config_factory

    config = config_factory(algorithm)
    with config.values_unlocked():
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
        config.train.seq_length = seq_len
        config.train.batch_size = batch_size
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
    ObsUtils.initialize_obs_utils_with_config(config)
    model = algo_factory(algorithm, config, obs_key_shapes={k: (d,) for k, d in LOW_DIM.items()}, ac_dim=ACTION_DIM, device="cpu")
    model.set_train()
    b, t = batch_size, seq_len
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
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def bare_step(algorithm: str, batch_size: int, seq_len: int) -> Callable[[], object]:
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


# --------------------------------------------------------------------------- timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=10, help="steps per method per round")
    parser.add_argument("--batch-size", type=int, default=100)
    parser.add_argument("--seq-len", type=int, default=10)
    parser.add_argument("--algorithms", nargs="+", default=["hbc", "iris"])
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    results = {}
    for algorithm in args.algorithms:
        steps = {
            "ours": ours_step(algorithm, args.batch_size, args.seq_len, "fp32"),
            "ours_bf16": ours_step(algorithm, args.batch_size, args.seq_len, "bf16"),
            "robomimic": robomimic_step(algorithm, args.batch_size, args.seq_len),
            "bare": bare_step(algorithm, args.batch_size, args.seq_len),
        }
        wall: dict[str, list[float]] = {name: [] for name in steps}
        cpu: dict[str, list[float]] = {name: [] for name in steps}
        for step in steps.values():  # warm-up
            for _ in range(3):
                step()
        for _ in range(args.rounds):
            for name, step in steps.items():
                start, start_cpu = time.perf_counter(), time.process_time()
                for _ in range(args.steps):
                    step()
                wall[name].append((time.perf_counter() - start) / args.steps)
                cpu[name].append((time.process_time() - start_cpu) / args.steps)
        results[algorithm] = {}
        print(f"\n{algorithm.upper()} (batch {args.batch_size} x {args.seq_len}, {args.threads} threads, "
              f"median of {args.rounds} rounds x {args.steps} steps)")
        for clock, times in (("wall", wall), ("process CPU", cpu)):
            medians = {name: statistics.median(values) for name, values in times.items()}
            results[algorithm][clock] = {name: 1.0 / value for name, value in medians.items()}
            print(f" {clock} time:")
            for name, value in medians.items():
                print(
                    f"  {name:<10} {1e3 * value:8.1f} ms/step  {1.0 / value:6.2f} steps/s  "
                    f"vs robomimic {medians['robomimic'] / value:.2f}x  vs bare {medians['bare'] / value:.2f}x"
                )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": args.threads, "steps_per_s": results}, f, indent=2)


if __name__ == "__main__":
    main()
