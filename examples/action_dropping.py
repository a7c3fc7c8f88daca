"""Fine-tune a policy with action dropping and evaluate it under simulated actuation delay.

Zhu et al. (2018, App. B.A) trained with *action dropping* — each command is executed
with probability 1 - p, otherwise the last executed command runs again — to make a
policy robust to the latency of a real controller, and lifting success on the real
robot went from 48% to 64%. This script reproduces the effect in simulation:

1. train BC (deterministic MSE head) on proficient Lift demonstrations;
2. fine-tune it on demonstrations collected while the operator's commands were dropped
   with probability ``--train-p`` (:func:`~manipagents.envs.collect.collect_dataset`'s
   ``action_dropping``: the dataset holds the commands, the states come from the
   delayed execution) and, as the control, for as many steps on as many new
   demonstrations without dropping;
3. evaluate the three (their lowest-validation-loss checkpoints) in envs with an
   :class:`~manipagents.envs.transforms.ActionDropping` transform at each
   ``--eval-p`` (p = 0 is the undisturbed task), on the same initial states.

    python examples/action_dropping.py                      # about 5 minutes per seed on 2 CPU cores
    python examples/action_dropping.py --seeds 0,1,2 --rollouts 50 --eval-p 0,0.5,0.9

It prints success rates (%) per policy and dropping probability, mean ± std over seeds.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch

from manipagents.envs.collect import cached_demonstrations
from manipagents.envs.transforms import ActionDropping
from manipagents.trainers import apply_overrides, evaluate, get_preset, load_policy, train


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0", help="comma-separated training seeds")
    parser.add_argument("--episodes", type=int, default=100, help="episodes of each generated dataset")
    parser.add_argument("--steps", type=int, default=3000, help="gradient steps of the first training")
    parser.add_argument("--finetune-steps", type=int, default=1000, help="gradient steps of the fine-tuning")
    parser.add_argument("--finetune-lr", type=float, default=1e-4, help="Adam learning rate of the fine-tuning")
    parser.add_argument("--train-p", type=float, default=0.5, help="dropping probability of the fine-tuning data")
    parser.add_argument("--eval-p", default="0,0.5,0.75,0.9", help="comma-separated dropping probabilities to evaluate at")
    parser.add_argument("--rollouts", type=int, default=50, help="rollouts per policy and probability")
    parser.add_argument("--horizon", type=int, default=200, help="rollout length")
    parser.add_argument("--threads", type=int, default=min(2, torch.get_num_threads()), help="torch threads")
    parser.add_argument("--out", type=Path, default=Path("runs/action_dropping"), help="where the run folders go")
    return parser.parse_args()


def fit(dataset: Path, steps: int, lr: float, seed: int, name: str, args: argparse.Namespace, *extra: str) -> Path:
    """Train BC-MSE on ``dataset``; return its lowest-validation-loss checkpoint."""
    config = apply_overrides(get_preset("bc/low_dim/ph"), [
        f"dataset={dataset}", f"seed={seed}", f"name={name}-s{seed}", f"output_dir={args.out}",
        "algo.actor.head=deterministic", f"algo.lr={lr}", "train.batch_size=64",
        f"train.num_epochs={steps // 50}", "train.steps_per_epoch=50", f"train.num_threads={args.threads}",
        "eval.every_epochs=0", f"eval.horizon={args.horizon}", "logging.progress=false", *extra,
    ])
    return train(config).run_dir / "checkpoints" / "best_valid.pt"


def success_under_dropping(checkpoint: Path, p: float, args: argparse.Namespace) -> float:
    """Success rate of ``checkpoint``'s policy when each of its actions is dropped with probability ``p``."""
    loaded = load_policy(checkpoint)
    env = loaded.make_env(num_envs=min(args.rollouts, 10), seed=0)
    if p > 0:
        env.append_transform(ActionDropping(p=p, seed=1))
    try:
        return evaluate(env, loaded.policy, args.rollouts, max_steps=args.horizon, seed=0).success_rate
    finally:
        env.close()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    eval_ps = [float(p) for p in args.eval_p.split(",")]
    clean = cached_demonstrations("Lift", "ph", args.episodes)
    more_clean = cached_demonstrations("Lift", "ph", args.episodes, seed=1)  # other initial states
    dropped = cached_demonstrations("Lift", "ph", args.episodes, action_dropping=args.train_p)
    labels = ("trained on clean data", "fine-tuned on clean data", "fine-tuned with dropping")
    scores: dict[str, dict[float, list[float]]] = {label: {} for label in labels}
    for seed in (int(s) for s in args.seeds.split(",")):
        base = fit(clean, args.steps, 1e-3, seed, "bc", args)
        tuned = [
            fit(data, args.finetune_steps, args.finetune_lr, seed, name, args, f"train.init_weights={base}")
            for data, name in ((more_clean, "bc-clean"), (dropped, "bc-dropping"))
        ]
        for label, checkpoint in zip(labels, (base, *tuned)):
            for p in eval_ps:
                rate = success_under_dropping(checkpoint, p, args)
                scores[label].setdefault(p, []).append(100 * rate)
                print(f"seed {seed}  {label:<25} p={p:<5g} success {100 * rate:5.1f}%", flush=True)

    header = "| policy | " + " | ".join(f"p = {p:g}" for p in eval_ps) + " |"
    print(f"\nsuccess rate (%) under action dropping at evaluation, {args.rollouts} rollouts, seeds {args.seeds}")
    print(header + "\n|---|" + "---|" * len(eval_ps))
    for label, by_p in scores.items():
        cells = [f"{statistics.mean(v):.1f} ± {statistics.pstdev(v):.1f}" for v in by_p.values()]
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
