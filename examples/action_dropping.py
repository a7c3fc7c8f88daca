"""Fine-tune a policy with action dropping and evaluate it under simulated actuation delay.

Zhu et al. (2018, App. B.A) trained with *action dropping* — each command is executed
with probability 1 - p, otherwise the last executed command runs again — to make a
policy robust to the latency of a real controller, and lifting success on the real
robot went from 48% to 64%. This script reproduces the effect in simulation:

1. train BC (deterministic MSE head) on proficient Lift demonstrations;
2. fine-tune it on demonstrations collected while the operator's commands were dropped
   with probability `--train-p` (`manipagents.envs.collect.collect_dataset`'s
   `action_dropping`: the dataset holds the commands, the states come from the
   delayed execution) and, as the control, for as many steps on as many new
   demonstrations without dropping;
3. evaluate the three (their lowest-validation-loss checkpoints) in envs with an
   `manipagents.envs.transforms.ActionDropping` transform at each
   `--eval-p` (p = 0 is the undisturbed task), on the same initial states.

    python examples/action_dropping.py
    python examples/action_dropping.py --seeds 0,1,2 --rollouts 50 --eval-p 0,0.5,0.9
    python examples/action_dropping.py --tabulate docs/results/action_dropping

It prints success rates (%) per policy and dropping probability, mean ± population std
(`statistics.pstdev`) over seeds. Each seed's record goes to `--results/s<seed>.json`:
the command, the evaluation settings, and per policy its success rate at each p next to
its training run's `run.json` (command, resolved config, dataset recipe version,
commit; see `manipagents.trainers.provenance`). The table is computed from those files
only; `--tabulate` recomputes it from them without training.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import torch

from manipagents.envs.collect import cached_demonstrations
from manipagents.envs.transforms import ActionDropping
from manipagents.trainers import apply_overrides, evaluate, get_preset, load_policy, train
from manipagents.trainers.provenance import portable_record, read_run_record

LABELS = ("trained on clean data", "fine-tuned on clean data", "fine-tuned with dropping")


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
    parser.add_argument("--results", type=Path, default=Path("results/action_dropping"), help="where the per-seed records go")
    parser.add_argument("--tabulate", type=Path, nargs="+", metavar="PATH",
                        help="train nothing: print the table of these record files or folders")
    return parser.parse_args()


def fit(dataset: Path, steps: int, lr: float, seed: int, name: str, args: argparse.Namespace, *extra: str) -> Path:
    """Train BC-MSE on `dataset`; return its lowest-validation-loss checkpoint."""
    config = apply_overrides(get_preset("bc/low_dim/ph"), [
        f"dataset={dataset}", f"seed={seed}", f"name={name}-s{seed}", f"output_dir={args.out}",
        "algo.actor.head=deterministic", f"algo.lr={lr}", "train.batch_size=64",
        f"train.num_epochs={steps // 50}", "train.steps_per_epoch=50", f"train.num_threads={args.threads}",
        "eval.every_epochs=0", f"eval.horizon={args.horizon}", "logging.progress=false", *extra,
    ])
    return train(config).run_dir / "checkpoints" / "best_valid.pt"


def success_under_dropping(checkpoint: Path, p: float, args: argparse.Namespace) -> float:
    """Success rate of `checkpoint`'s policy when each of its actions is dropped with probability `p`."""
    loaded = load_policy(checkpoint)
    env = loaded.make_env(num_envs=min(args.rollouts, 10), seed=0)
    if p > 0:
        env.append_transform(ActionDropping(p=p, seed=1))
    try:
        return evaluate(env, loaded.policy, args.rollouts, max_steps=args.horizon, seed=0).success_rate
    finally:
        env.close()


def run_seed(seed: int, datasets: tuple[Path, Path, Path], args: argparse.Namespace) -> dict[str, Any]:
    """Train the three policies of one seed, evaluate them at every `--eval-p`; write and return the record."""
    clean, more_clean, dropped = datasets
    base = fit(clean, args.steps, 1e-3, seed, "bc", args)
    tuned = [
        fit(data, args.finetune_steps, args.finetune_lr, seed, name, args, f"train.init_weights={base}")
        for data, name in ((more_clean, "bc-clean"), (dropped, "bc-dropping"))
    ]
    policies = {}
    for label, checkpoint in zip(LABELS, (base, *tuned)):
        success = {}
        for p in (float(p) for p in args.eval_p.split(",")):
            success[f"{p:g}"] = success_under_dropping(checkpoint, p, args)
            print(f"seed {seed}  {label:<25} p={p:<5g} success {100 * success[f'{p:g}']:5.1f}%", flush=True)
        policies[label] = {"checkpoint": str(checkpoint), "success": success, "run": read_run_record(checkpoint.parents[1])}
    record = {
        "seed": seed,
        "command": [Path(sys.executable).name, *sys.argv],
        "evaluation": {"rollouts": args.rollouts, "horizon": args.horizon, "env_seed": 0, "dropping_seed": 1},
        "policies": policies,
    }
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / f"s{seed}.json").write_text(json.dumps(portable_record(record, Path.cwd()), indent=1) + "\n")
    return record


def load_records(paths: list[Path]) -> list[dict[str, Any]]:
    """Per-seed records from record files or folders of them."""
    files = [file for path in paths for file in (sorted(path.glob("s*.json")) if path.is_dir() else [path])]
    return [json.loads(file.read_text()) for file in files]


def table(records: list[dict[str, Any]]) -> str:
    """Markdown table: policy × evaluation p, mean ± population std over the records' seeds (%)."""
    ps = list(records[0]["policies"][LABELS[0]]["success"])
    lines = ["| policy | " + " | ".join(f"p = {p}" for p in ps) + " |", "|---|" + "---|" * len(ps)]
    for label in LABELS:
        cells = []
        for p in ps:
            rates = [100 * r["policies"][label]["success"][p] for r in records]
            cells.append(f"{statistics.mean(rates):.1f} ± {statistics.pstdev(rates):.1f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    seeds = ", ".join(str(r["seed"]) for r in records)
    rollouts = sorted({r["evaluation"]["rollouts"] for r in records})
    return (f"success rate (%) under action dropping at evaluation, {'/'.join(map(str, rollouts))} rollouts, "
            f"mean ± population std over seeds {seeds}\n\n" + "\n".join(lines))


def main() -> None:
    args = parse_args()
    if args.tabulate:
        print(table(load_records(args.tabulate)))
        return
    torch.set_num_threads(args.threads)
    datasets = (
        cached_demonstrations("Lift", "ph", args.episodes),
        cached_demonstrations("Lift", "ph", args.episodes, seed=1),  # other initial states
        cached_demonstrations("Lift", "ph", args.episodes, action_dropping=args.train_p),
    )
    seeds = [int(s) for s in args.seeds.split(",")]
    for seed in seeds:
        run_seed(seed, datasets, args)
    print("\n" + table(load_records([args.results / f"s{seed}.json" for seed in seeds])))

if __name__ == "__main__":
    main()
