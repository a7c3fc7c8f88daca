"""Zhu et al. 2018's ablation (Fig. 4, Fig. 5a) on our tasks: the full model against RL only,
GAIL only, no curriculum, a value on the policy's inputs and an unmasked discriminator.

Every variant trains the `gail_ppo/low_dim/<task>` preset on the same 30 scripted
demonstrations for the same number of env frames and seeds; a variant is a plain config
override of the full model:

| variant | override |
|---|---|
| `full` | (none: hybrid reward `lam = 0.5`, curriculum, privileged value, object-centric discriminator) |
| `rl_only` | `algo.lam=0` |
| `gail_only` | `algo.lam=1` |
| `no_curriculum` | `algo.curriculum=false` |
| `observation_value` | `algo.value_input=observation` |
| `unmasked_discriminator` | `algo.discriminator_keys=[observation.object, <the arm's keys>]` |

Each run's record goes to `--out/<task>-<variant>-s<seed>.json`: the study's command, the
run folder's `run.json` (command, resolved config, dataset recipe version, commit,
versions, machine; see `manipagents.trainers.provenance`) and the run's evaluations
(success rate, task return and mean highest stage every `--eval-every` collected batches,
from the task's random initial states), with this machine's folders written as names that
hold on every machine (`.` for the working folder, `$MANIPAGENTS_CACHE`, `~`). `--tabulate` prints the table of record files or
folders; `--plot` draws the learning curves of success rate, task return and stage (mean
over seeds, min-max band) against env frames.

    python examples/gail_ppo_study.py                                  # Lift, 6 variants x 3 seeds
    python examples/gail_ppo_study.py --variants full,rl_only --seeds 0 --frames 32768
    python examples/gail_ppo_study.py --tabulate docs/results/gail_ppo_lift --plot curves.png

The default budget (65,536 frames per run, clipped PPO with GAE over 16 envs x 32 steps, a
feed-forward core) is a CPU one: Zhu et al. train for millions of frames.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from manipagents.envs.collect import cached_demonstrations
from manipagents.trainers.algorithms.gail_ppo import ARM_KEYS
from manipagents.trainers.provenance import portable_record, read_run_record

VARIANTS: dict[str, list[str]] = {
    "full": [],
    "rl_only": ["algo.lam=0"],
    "gail_only": ["algo.lam=1"],
    "no_curriculum": ["algo.curriculum=false"],
    "observation_value": ["algo.value_input=observation"],
    "unmasked_discriminator": [f"algo.discriminator_keys=[observation.object,{','.join(ARM_KEYS)}]"],
}
CPU_BUDGET = [
    "algo.num_envs=16", "algo.window=32", "algo.ppo_loss=clip", "algo.estimator=gae", "algo.lstm_hidden=null",
    "algo.policy_lr=3e-4", "algo.ppo_updates=50",
]
LATE_EVALUATIONS = 4  # the table's "late" columns average the last four evaluations of a run
EVAL_KEYS = ("frames", "eval/success_rate", "eval/return", "eval/stage")


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Train one (variant, seed) run in this process; write and return its record."""
    import torch

    from manipagents.trainers import apply_overrides, get_preset
    from manipagents.trainers.online import train_online

    torch.set_num_threads(1)
    config = apply_overrides(
        get_preset(f"gail_ppo/low_dim/{job['task'].lower()}"),
        [
            f"dataset={job['dataset']}", f"env={job['task']}", f"seed={job['seed']}", *CPU_BUDGET,
            f"algo.total_frames={job['frames']}", f"eval.every_epochs={job['eval_every']}", f"eval.rollouts={job['rollouts']}",
            "train.num_threads=1", "logging.progress=false", f"output_dir={job['runs']}",
            f"name={job['task']}-{job['variant']}-s{job['seed']}", *VARIANTS[job["variant"]], *job["overrides"],
        ],
    )
    result = train_online(config)
    evaluations = [{k: row[k] for k in EVAL_KEYS if k in row} for row in result.history if "eval/success_rate" in row]
    record = {
        **{k: job[k] for k in ("task", "variant", "seed")},
        "study_command": job["command"],
        "run_dir": str(result.run_dir),
        "run": read_run_record(result.run_dir),
        "evaluations": evaluations,
    }
    path = job["out"] / f"{job['task']}-{job['variant']}-s{job['seed']}.json"
    path.write_text(json.dumps(portable_record(record, Path.cwd()), indent=1) + "\n")
    return record


def load_records(paths: list[Path]) -> list[dict[str, Any]]:
    """Run records from record files or folders of them."""
    files = [f for p in paths for f in (sorted(p.glob("*.json")) if p.is_dir() else [p])]
    return [json.loads(f.read_text()) for f in files]


def late(record: dict[str, Any], key: str) -> float:
    """Mean of `key` over the last `LATE_EVALUATIONS` evaluations of a run."""
    values = [e[key] for e in record["evaluations"]][-LATE_EVALUATIONS:]
    return sum(values) / len(values)


def _cell(values: list[float], scale: float = 1.0, digits: int = 1) -> str:
    mean, std = statistics.fmean(values) * scale, statistics.pstdev(values) * scale
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def table(records: list[dict[str, Any]], variants: list[str]) -> str:
    """Markdown table: per variant, the late success rate (%) and mean highest stage and the best
    evaluation's success rate, mean ± population std over seeds, then the per-seed late success."""
    lines = [
        "| variant | late success (%) | late mean stage | best success (%) | late success per seed (%) | seeds |",
        "|---|---|---|---|---|---|",
    ]
    for variant in variants:
        runs = sorted((r for r in records if r["variant"] == variant), key=lambda r: r["seed"])
        if not runs:
            continue
        success = [late(r, "eval/success_rate") for r in runs]
        stage = [late(r, "eval/stage") for r in runs]
        best = [max(e["eval/success_rate"] for e in r["evaluations"]) for r in runs]
        per_seed = " / ".join(f"{100 * s:.1f}" for s in success)
        seeds = ",".join(str(r["seed"]) for r in runs)
        lines.append(f"| {variant} | {_cell(success, 100)} | {_cell(stage, digits=2)} | {_cell(best, 100)} | {per_seed} | {seeds} |")
    return "\n".join(lines)


def plot(records: list[dict[str, Any]], variants: list[str], path: Path) -> Path:
    """Success rate, task return and mean highest stage against env frames: per variant the mean
    over seeds and the min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    panels = (("eval/success_rate", "success rate"), ("eval/return", "task return"), ("eval/stage", "mean highest stage"))
    fig, axes = plt.subplots(1, len(panels), figsize=(15, 4))
    for variant in variants:
        runs = [r for r in records if r["variant"] == variant]
        if not runs:
            continue
        length = min(len(r["evaluations"]) for r in runs)
        frames = np.array([e["frames"] for e in runs[0]["evaluations"][:length]])
        for ax, (key, _) in zip(axes, panels):
            values = np.array([[e[key] for e in r["evaluations"][:length]] for r in runs])
            (line,) = ax.plot(frames, values.mean(0), label=variant)
            ax.fill_between(frames, values.min(0), values.max(0), color=line.get_color(), alpha=0.15)
    task = records[0]["task"]
    for ax, (_, label) in zip(axes, panels):
        ax.set(xlabel="env frames", ylabel=label, title=f"{task}: {label}")
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Lift", choices=("Lift", "Stack"))
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--episodes", type=int, default=30, help="scripted demonstrations (Zhu et al.: 30)")
    parser.add_argument("--frames", type=int, default=65_536, help="env frames per run")
    parser.add_argument("--eval-every", type=int, default=16, help="collected batches between evaluations")
    parser.add_argument("--rollouts", type=int, default=20, help="episodes per evaluation")
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one thread each)")
    parser.add_argument("--out", type=Path, default=Path("results/gail_ppo"), help="where the run records and the table go")
    parser.add_argument("--runs", type=Path, default=Path("runs/gail_ppo_study"), help="where the run folders go")
    parser.add_argument("--tabulate", type=Path, nargs="+", metavar="PATH", help="train nothing: tabulate these records")
    parser.add_argument("--plot", type=Path, metavar="PNG", help="also draw the learning curves into PNG")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides for every run")
    args = parser.parse_intermixed_args()

    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}; expected some of {', '.join(VARIANTS)}")
    if args.tabulate:
        records = load_records(args.tabulate)
    else:
        args.out.mkdir(parents=True, exist_ok=True)
        dataset = cached_demonstrations(args.task, "ph", args.episodes, seed=0)
        jobs = [
            {"task": args.task, "variant": v, "seed": int(s), "dataset": str(dataset), "frames": args.frames,
             "eval_every": args.eval_every, "rollouts": args.rollouts, "out": args.out, "runs": args.runs,
             "overrides": args.overrides, "command": [Path(sys.executable).name, *sys.argv]}
            for s in args.seeds.split(",") for v in variants
        ]
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            records = list(pool.map(run_one, jobs))
    text = table(records, variants)
    print(text)
    if not args.tabulate:
        protocol = (f"{args.task}, {args.episodes} demonstrations, {args.frames} env frames per run, {args.rollouts} rollouts every "
                    f"{args.eval_every} batches, seeds {args.seeds}" + (f", overrides: {' '.join(args.overrides)}" if args.overrides else ""))
        (args.out / f"{args.task.lower()}_ablation.md").write_text(f"{protocol}.\n\n{text}\n")
    if args.plot:
        print(f"learning curves: {plot(records, variants, args.plot)}")


if __name__ == "__main__":
    main()
