"""Reproduce Zhu et al. 2018, Fig. 4 (full model vs RL, GAIL, no curriculum) and Fig. 5a (ablations), low-dim, on CPU.

Every variant is one override of the `gail_ppo/low_dim/<task>` preset and trains for the
same number of env steps on the same 30 scripted demonstrations:

    full                    the full model (lam = 0.5, curriculum, privileged value, masked discriminator)
    rl_only                 algo.lam=0 (task reward only)
    gail_only               algo.lam=1 (imitation reward only)
    no_curriculum           algo.curriculum=false (random initial states only)
    value_from_observation  algo.value_input=observation (the value reads the policy's inputs)
    no_discriminator_mask   the discriminator also reads the arm's proprioception

    python examples/reproduce_zhu_study.py                        # the grid: Lift, 6 variants x 3 seeds
    python examples/reproduce_zhu_study.py --variants full rl_only --seeds 0 --frames 20000
    python examples/reproduce_zhu_study.py --plot-only            # replot from the per-run files

Runs go `--jobs` at a time (each a `nice -n 19` subprocess with one torch thread). Each
writes `<out>/<task>_<variant>_seed<k>.json`: the command, the resolved config, the
dataset (path, recipe and recipe version), the commit, the learning curve (evaluations
from the task's random initial states every `--eval-every` batches: return, success and
the share of episodes reaching each stage) and the per-batch training statistics. The
plot (`--plot`, default `docs/images/zhu-<task>.png`) shows mean and population std over
the seeds per variant against env steps, and the summary table is printed as Markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ARM = "observation.robot0_eef_pos,observation.robot0_eef_quat,observation.robot0_gripper_qpos"
VARIANTS: dict[str, list[str]] = {
    "full": [],
    "rl_only": ["algo.lam=0"],
    "gail_only": ["algo.lam=1"],
    "no_curriculum": ["algo.curriculum=false"],
    "value_from_observation": ["algo.value_input=observation"],
    "no_discriminator_mask": [f"algo.discriminator_keys=[observation.object,{ARM}]"],
}
CURVE_KEYS = ("frames", "eval/return", "eval/success_rate", "eval/stage", "eval/stage_1_rate", "eval/stage_2_rate",
              "eval/stage_3_rate")
TRAIN_KEYS = ("frames", "episode/task_return", "episode/gail_return", "episode/stage", "train/gail_reward",
              "discriminator/expert_accuracy", "discriminator/policy_accuracy", "ppo/kl", "ppo/beta")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=None, help="env steps per run (default: the preset's study budget)")
    parser.add_argument("--eval-every", type=int, default=None, help="collected batches between evaluations")
    parser.add_argument("--rollouts", type=int, default=20, help="evaluation episodes (random initial states)")
    parser.add_argument("--episodes", type=int, default=30, help="scripted demonstrations")
    parser.add_argument("--jobs", type=int, default=2, help="runs at once")
    parser.add_argument("--out", type=Path, default=Path("docs/results/zhu"))
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--plot-only", action="store_true")
    parser.add_argument("--one", nargs=2, metavar=("VARIANT", "SEED"), help=argparse.SUPPRESS)
    return parser.parse_args()


def study_budget(task: str) -> dict[str, int]:
    """The env-step budget of one run and the evaluation period (in collected batches) per task."""
    return {"Lift": {"frames": 40_000, "eval_every": 25}, "Stack": {"frames": 40_000, "eval_every": 25}}[task]


def run_one(args: argparse.Namespace, variant: str, seed: int) -> Path:
    """Train one variant on one seed and write its per-run JSON."""
    import torch

    torch.set_num_threads(1)
    from manipagents.data import load_lerobot
    from manipagents.envs.collect import cached_demonstrations
    from manipagents.trainers import apply_overrides, get_preset
    from manipagents.trainers.online import train_online
    from manipagents.trainers.provenance import read_run_record, start_run_record

    budget = study_budget(args.task)
    demos = load_lerobot(cached_demonstrations(args.task, "ph", args.episodes, seed=0))
    overrides = [
        f"dataset={demos.root}", f"seed={seed}", "logging.progress=false", "train.num_threads=1",
        f"algo.total_frames={args.frames or budget['frames']}", f"eval.every_epochs={args.eval_every or budget['eval_every']}",
        f"eval.rollouts={args.rollouts}", *VARIANTS[variant],
    ]
    config = apply_overrides(get_preset(f"gail_ppo/low_dim/{args.task.lower()}"), overrides)
    run_dir = Path(tempfile.mkdtemp(prefix=f"zhu_{variant}_{seed}_"))
    start_run_record(run_dir, config, demos)
    started = time.perf_counter()
    result = train_online(config, source=demos, run_dir=run_dir)
    record = read_run_record(run_dir)
    history = result.history
    payload = {
        "task": args.task, "variant": variant, "seed": seed, "overrides": overrides,
        "command": record["command"], "config": record["config"], "dataset": record["dataset"],
        "code": record["code"], "versions": record["versions"], "machine": record["machine"],
        "wall_s": round(time.perf_counter() - started, 1),
        "curve": [{k: row[k] for k in CURVE_KEYS if k in row} for row in history if "eval/return" in row],
        "train": [{k: row[k] for k in TRAIN_KEYS if k in row} for row in history],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{args.task.lower()}_{variant}_seed{seed}.json"
    path.write_text(json.dumps(payload, indent=1) + "\n")
    return path


def run_grid(args: argparse.Namespace) -> None:
    """All (variant, seed) runs, `--jobs` subprocesses at a time."""
    pending = [(v, s) for s in args.seeds for v in args.variants]
    running: list[subprocess.Popen] = []
    base = [sys.executable, __file__, "--task", args.task, "--out", str(args.out), "--rollouts", str(args.rollouts),
            "--episodes", str(args.episodes)]
    if args.frames:
        base += ["--frames", str(args.frames)]
    if args.eval_every:
        base += ["--eval-every", str(args.eval_every)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    while pending or running:
        while pending and len(running) < args.jobs:
            variant, seed = pending.pop(0)
            print(f"start {variant} seed {seed}", flush=True)
            running.append(subprocess.Popen(["nice", "-n", "19", *base, "--one", variant, str(seed)], env=env))
        time.sleep(2)
        for proc in [p for p in running if p.poll() is not None]:
            running.remove(proc)
            if proc.returncode:
                print(f"a run failed (exit {proc.returncode}): {proc.args}", flush=True)


def load_runs(out: Path, task: str) -> dict[str, list[dict]]:
    runs: dict[str, list[dict]] = {}
    for path in sorted(out.glob(f"{task.lower()}_*_seed*.json")):
        run = json.loads(path.read_text())
        runs.setdefault(run["variant"], []).append(run)
    return runs


def _curves(runs: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    length = min(len(r["curve"]) for r in runs)
    frames = np.array([row["frames"] for row in runs[0]["curve"][:length]])
    return frames, np.array([[row.get(key, 0.0) for row in r["curve"][:length]] for r in runs])


def summary(runs: dict[str, list[dict]]) -> str:
    """Markdown table: final evaluation per variant, mean ± population std over seeds (per-seed values listed)."""
    lines = ["| variant | seeds | env steps | return | success | reach rate (stage ≥ 1) | per-seed reach |",
             "|---|---|---|---|---|---|---|"]
    for variant in VARIANTS:
        if variant not in runs:
            continue
        finals = [r["curve"][-1] for r in runs[variant]]

        def stat(key: str, finals: list[dict] = finals) -> str:
            values = np.array([f.get(key, 0.0) for f in finals])
            return f"{values.mean():.2f} ± {values.std():.2f}"

        per_seed = ", ".join(f"{f.get('eval/stage_1_rate', 0.0):.2f}" for f in finals)
        lines.append(f"| {variant} | {len(finals)} | {int(finals[0]['frames'])} | {stat('eval/return')} | "
                     f"{stat('eval/success_rate')} | {stat('eval/stage_1_rate')} | {per_seed} |")
    return "\n".join(lines)


def plot(runs: dict[str, list[dict]], task: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("eval/return", "return"), ("eval/stage_1_rate", "reach rate (stage ≥ 1)"), ("eval/success_rate", "success rate"))
    fig, axes = plt.subplots(1, len(panels), figsize=(15, 4))
    for ax, (key, label) in zip(axes, panels):
        for variant in VARIANTS:
            if variant not in runs:
                continue
            frames, values = _curves(runs[variant], key)
            mean, std = values.mean(0), values.std(0)
            ax.plot(frames, mean, label=variant, lw=2.5 if variant == "full" else 1.2)
            ax.fill_between(frames, mean - std, mean + std, alpha=0.15)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{task}: evaluation from random initial states (mean ± std over seeds)\n"
                 "Zhu et al. Fig. 4: on lifting, the full model and RL are on par; Fig. 5a: each ablation is worse")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    args = parse_args()
    if args.one:
        print(run_one(args, args.one[0], int(args.one[1])))
        return
    if not args.plot_only:
        run_grid(args)
    runs = load_runs(args.out, args.task)
    if not runs:
        raise SystemExit(f"no per-run files for {args.task} in {args.out}")
    plot(runs, args.task, args.plot or Path(f"docs/images/zhu-{args.task.lower()}.png"))
    print(summary(runs))


if __name__ == "__main__":
    main()
