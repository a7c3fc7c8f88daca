"""Train BC-RNN-GMM on scripted Lift demonstrations and evaluate it in simulation.

BC-RNN (robomimic App. C.1, Table 8) clones the demonstrators' actions with a 2-layer
LSTM unrolled over windows of 10 steps and a 5-mode GMM head; at rollout time the
LSTM's state is refreshed every 10 steps and actions come from the low-noise GMM
(App. J).

    python examples/train_bc_rnn.py                  # a few minutes on a laptop CPU
    python examples/train_bc_rnn.py --epochs 2000 --steps-per-epoch 100 --eval-every 50 --rollouts 50
    python examples/train_bc_rnn.py --dataset PATH --preset mh --precision bf16

With no `--dataset`, a proficient-operator (`ph`) low-dim Lift dataset is generated
by the scripted demonstrators, or reused from the cache (`$MANIPAGENTS_CACHE`).
Training follows the `bc_rnn/low_dim/<preset>` preset on a CPU-sized budget: 3,000
gradient steps instead of 200,000, so a smaller LSTM (`--hidden 400` for Table 8's),
a 10x learning rate, a 0.01 floor on the GMM scales (`--min-std 1e-4` for Table 8's;
robomimic found the two equivalent at full length, but in a short run the 1e-4 floor
spends the steps on near-constant action dimensions) and rollouts that act with the
most likely GMM mode (`--sample-modes` for robomimic's low-noise sampling). It
evaluates rollouts as it goes and ends with the table of the best-success,
lowest-validation-loss and last checkpoints (robomimic Sec. 4.5). Success rates of
BC-RNN on scripted Lift data, each with its run record, are in docs/robomimic-study.md
(records in docs/results/). The run folder holds the
checkpoints, CSV logs, the learning curves and, when MuJoCo can render offscreen,
rollout videos.
"""

from __future__ import annotations

import argparse

from manipagents.envs import can_render_offscreen
from manipagents.envs.collect import cached_demonstrations
from manipagents.trainers import (
    add_budget_arguments,
    add_run_arguments,
    apply_overrides,
    budget_overrides,
    get_preset,
    run_overrides,
    train,
)
from manipagents.trainers.cores import Bf16UnsupportedError, require_cpu_bf16


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_budget_arguments(parser, epochs=60, steps_per_epoch=50, eval_every=15, rollouts=20, horizon=120)
    add_run_arguments(parser, preset="ph", table="Table 8")
    parser.add_argument("--hidden", type=int, default=128, help="LSTM hidden units (Table 8: 400)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (Table 8: 1e-4)")
    parser.add_argument("--batch-size", type=int, default=64, help="windows per batch (paper: 100)")
    parser.add_argument("--min-std", type=float, default=0.01, help="floor of the GMM scales (Table 8: 1e-4)")
    parser.add_argument("--sample-modes", action="store_true", help="roll out with low-noise mode sampling (App. J)")
    parser.add_argument("--precision", default="fp32", choices=("fp32", "bf16"), help="bf16: LSTM in bfloat16 autocast")
    args = parser.parse_args()
    if args.precision == "bf16":
        try:
            require_cpu_bf16()  # before the demonstrations are generated
        except Bf16UnsupportedError as error:
            parser.error(str(error))
    return args


def main() -> None:
    args = parse_args()
    dataset = args.dataset or cached_demonstrations("Lift", args.preset, args.episodes, seed=args.seed)
    overrides = [
        *run_overrides(args, dataset),
        *budget_overrides(args),
        f"train.batch_size={args.batch_size}",
        f"train.precision={args.precision}",
        f"algo.lr={args.lr}",
        f"algo.rnn.hidden_size={args.hidden}",
        f"algo.actor.min_std={args.min_std}",
        f"eval.deterministic={not args.sample_modes}",
        f"eval.video={can_render_offscreen()}",
    ]
    train(apply_overrides(get_preset(f"bc_rnn/low_dim/{args.preset}"), overrides))  # prints the 3 checkpoints


if __name__ == "__main__":
    main()
