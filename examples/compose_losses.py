"""Compose two algorithms in a training loop of your own: a BC-RNN actor ranked by a BCQ critic.

The script reads top to bottom, with no trainer class:

1. load a LeRobot dataset and build two views of it: `[B, 10]` windows for the
   BC-RNN actor and `(s, a, r, s')` transitions for the critics;
2. one observation encoder shared by both: it writes `"features"`, which the
   actor and the critics read; the BC-RNN term trains it and the critics read it
   detached (with the critics' TD gradients in it as well, the actor alone failed
   every rollout after 1,500 steps);
3. two losses from different algorithms: `BCRNNLoss` (robomimic App. C.1) trains the
   GMM actor, the critic term of `BCQLoss` (App. C.2) trains a Q ensemble whose
   target ranks 10 actions drawn from that same actor at `s'`;
4. one optimiser per owner of a `loss_*` term (actor and shared encoder:
   `loss_actor`; critics: `loss_qvalue`), soft target updates;
5. rollouts in the simulator with a policy that uses both parts: draw N actions
   from the BC-RNN's GMM (its LSTM state refreshed every 10 steps; in `eval()` mode
   the GMM samples with low noise, close to its mode means, as BCQ's GMM sampler
   does in robomimic) and act with the one the first critic values most — next to
   the BC-RNN actor alone, on the same initial states.

    python examples/compose_losses.py                      # a few minutes on a CPU
    python examples/compose_losses.py --steps 4000 --rollouts 50

The paper finds that value-based selection pays off on suboptimal (MG) data, not on
proficient data: where every demonstration succeeds, a critic trained on sparse rewards
has little to rank the actor's own modes by. The script prints both success rates on
the same initial states; compare them on the default proficient data and on
`--dataset` MG data.
    python examples/compose_losses.py --dataset PATH --env Lift

With no `--dataset`, a proficient-operator (`ph`) low-dim Lift dataset is generated
by the scripted demonstrators, or reused from the cache (`$MANIPAGENTS_CACHE`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential, set_interaction_type
from torchrl.modules import MLP
from torchrl.objectives import SoftUpdate

from manipagents.data import load_lerobot
from manipagents.data.replay import make_replay_buffer
from manipagents.envs import make_env
from manipagents.envs.collect import cached_demonstrations
from manipagents.losses import BCQLoss, BCRNNLoss
from manipagents.modules import (
    ArgmaxQPolicy,
    ObservationEncoder,
    PolicySampler,
    RNNHorizonPolicy,
    make_actor,
    make_qvalue_ensemble,
)
from manipagents.trainers import evaluate


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000, help="gradient steps")
    parser.add_argument("--rollouts", type=int, default=20, help="evaluation rollouts of each policy")
    parser.add_argument("--dataset", type=Path, help="a LeRobot dataset (default: generated Lift demonstrations)")
    parser.add_argument("--env", default="Lift", help="simulated task of the rollouts")
    parser.add_argument("--episodes", type=int, default=100, help="episodes of the generated dataset")
    parser.add_argument("--num-samples", type=int, default=20, help="actions drawn from the GMM per rollout step")
    parser.add_argument("--horizon", type=int, default=150, help="rollout length (Table 5: 400)")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()




def main() -> None:
    args = parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # small networks: one thread is fastest on a shared CPU

    # 1. One dataset, two views: windows for the actor, transitions for the critics.
    source = load_lerobot(args.dataset or cached_demonstrations("Lift", "ph", args.episodes, seed=args.seed))
    obs_shapes = {f.key: f.shape for f in source.features.values() if f.name.startswith("observation.")}
    action_dim = source.features["action"].shape[-1]
    windows = make_replay_buffer(source, "sequence", batch_size=64, seq_len=10, split="train", seed=args.seed)
    transitions = make_replay_buffer(source, "transition", batch_size=256, split="train", seed=args.seed)

    # 2. A shared encoder: observations -> "features", read by the actor and the critics.
    observation_encoder = ObservationEncoder(obs_shapes)
    encoder = TensorDictSequential(
        TensorDictModule(observation_encoder, in_keys=observation_encoder.in_keys, out_keys=["observation_vector"]),
        TensorDictModule(
            MLP(out_features=64, num_cells=[256], activate_last_layer=True), in_keys=["observation_vector"],
            out_keys=["features"],
        ),
    )
    features = {"features": (64,)}

    # 3. Two losses from two algorithms.
    actor = make_actor(features, action_dim, head="gmm", mlp_dims=(), rnn={"hidden_size": 128}, min_std=0.01)
    critics = make_qvalue_ensemble(features, action_dim, num_critics=2, hidden_dims=(300, 400))
    bc_rnn = BCRNNLoss(actor)
    bcq = BCQLoss(PolicySampler(actor), critics, num_action_samples=10)  # its sampler is the BC-RNN actor
    target_critics = SoftUpdate(bcq, tau=5e-3)

    # 4. One optimiser per owner of a loss_* term.
    optimisers = [
        torch.optim.Adam([*actor.parameters(), *encoder.parameters()], lr=1e-3),  # loss_actor
        torch.optim.Adam(critics.parameters(), lr=1e-3),  # loss_qvalue
    ]
    for step in range(1, args.steps + 1):
        window, transition = windows.sample(), transitions.sample()
        encoder(window)
        with torch.no_grad():  # the critics read the actor's features
            encoder(transition)
            encoder(transition["next"])
        loss_actor = bc_rnn(window)["loss_actor"]
        loss_qvalue, info = bcq.qvalue_loss(transition)  # BCQ's critic term only: BC-RNN trains the sampler
        (loss_actor + loss_qvalue).backward()
        for optimiser in optimisers:
            optimiser.step()
            optimiser.zero_grad()
        target_critics.step()
        if step % 100 == 0 or step == args.steps:
            print(
                f"step {step:5d}  loss_actor {loss_actor.item():8.3f}  loss_qvalue {loss_qvalue.item():.4f}"
                f"  Q(s, a) {info['q_pred'].item():.3f}"
            )

    # 5. Roll out: N actions from the BC-RNN's GMM, the first critic picks one; the actor alone beside it.
    policies = {
        "BC-RNN actor alone": actor,
        f"BC-RNN samples ranked by the BCQ critic (N={args.num_samples})": ArgmaxQPolicy(
            PolicySampler(actor), critics, num_samples=args.num_samples
        ),
    }
    for name, head in policies.items():
        policy = RNNHorizonPolicy(TensorDictSequential(encoder, head), rnn_horizon=10).eval()
        env = make_env(args.env, num_envs=min(args.rollouts, 5), horizon=args.horizon, seed=args.seed)
        env.append_transform(policy.make_tensordict_primer())
        with set_interaction_type(InteractionType.RANDOM):  # the GMM draws (low-noise in eval())
            result = evaluate(env, policy, args.rollouts, max_steps=args.horizon, seed=args.seed)
        env.close()
        print(f"{name}: success rate {result.success_rate:.2f} over {args.rollouts} rollouts "
              f"(return {result.mean_return:.2f})")


if __name__ == "__main__":
    main()
