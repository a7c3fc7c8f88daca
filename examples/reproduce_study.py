"""Run the robomimic study's comparison on our simulated datasets and tabulate it.

For every algorithm × dataset × seed, the ``<algorithm>/<obs mode>/<type>`` preset (the
paper's hyperparameter tables) is trained with a CPU-sized version of the App. B.2
protocol (N epochs × M gradient steps, R rollouts every E epochs). As in the paper, a
run scores the maximum success rate over its evaluations, and a cell reports the mean ±
std over seeds. The table (markdown) and every run's numbers (JSON) are written to
``--out``.

    python examples/reproduce_study.py --algorithms bc,bc_rnn --datasets lift_ph,lift_mh
    python examples/reproduce_study.py --algorithms bc_rnn,hbc,iris --datasets can_paired --jobs 2
    python examples/reproduce_study.py --epochs 60 --steps-per-epoch 50 train.batch_size=64  # every run
    python examples/reproduce_study.py --algorithms bc,bcq bc:algo.lr=1e-3  # only the BC runs
    python examples/reproduce_study.py --algorithms bc_rnn --obs-mode image observation.crop_size=null

Datasets are generated once by the scripted demonstrators (``<task>_<recipe>``, recipes
``ph``, ``mh``, ``mg``, ``paired``) and reused from the cache.
"""

from __future__ import annotations

import argparse
import json
import statistics
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from manipagents.envs.collect import cached_demonstrations
from manipagents.trainers import add_budget_arguments, budget_overrides

TASKS = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare"}
# the paper uses the PH hyperparameters for its Can-Paired dataset's proficient operator
PRESET_TYPE = {"ph": "ph", "mh": "mh", "mg": "mg", "paired": "ph"}


def dataset_path(name: str, episodes: int, obs_mode: str = "low_dim") -> Path:
    """Generate (once) and return the dataset ``<task>_<recipe>`` (with cameras for ``image``)."""
    task, recipe = name.split("_")
    return cached_demonstrations(TASKS[task], recipe, episodes, obs_mode=obs_mode)


def overrides_for(algorithm: str, overrides: list[str]) -> list[str]:
    """The overrides that apply to ``algorithm``: unprefixed ones and ``<algorithm>:key=value``."""
    selected = []
    for override in overrides:
        prefix, sep, rest = override.partition(":")
        if not sep or "=" in prefix:
            selected.append(override)
        elif prefix == algorithm:
            selected.append(rest)
    return selected


def run_one(job: dict) -> dict:
    """Train one (algorithm, dataset, seed) run in this process; return its scores."""
    import torch

    from manipagents.trainers import apply_overrides, get_preset, train

    torch.set_num_threads(1)
    recipe = job["dataset"].split("_")[1]
    config = apply_overrides(
        get_preset(f"{job['algorithm']}/{job['obs_mode']}/{PRESET_TYPE[recipe]}"),
        [
            f"dataset={job['path']}",
            f"seed={job['seed']}",
            *job["budget"],
            "train.num_threads=1",
            "logging.progress=false",
            f"output_dir={job['out'] / 'runs'}",
            f"name={job['algorithm']}-{job['dataset']}-s{job['seed']}",
            *overrides_for(job["algorithm"], job["overrides"]),
        ],
    )
    result = train(config)
    evaluations = result.selection.evaluations
    tagged = result.selection.epochs()
    # the paper's score: the best of the periodic evaluations (not the extra evaluation
    # of the lowest-validation-loss checkpoint made at the end)
    periodic = [e.success_rate for epoch, e in evaluations.items() if epoch % job["eval_every"] == 0]
    return {
        **{k: job[k] for k in ("algorithm", "dataset", "seed")},
        "max_success": max(periodic),
        "selected": {
            tag: evaluations[epoch].success_rate for tag, epoch in tagged.items() if epoch in evaluations
        },
        "curve": {int(epoch): e.success_rate for epoch, e in sorted(evaluations.items())},
        "run_dir": str(result.run_dir),
    }


def table(results: list[dict], algorithms: list[str], datasets: list[str]) -> str:
    """Markdown table: datasets × algorithms, mean ± std (over seeds) of the max success rate."""
    lines = ["| dataset | " + " | ".join(algorithms) + " |", "|---|" + "---|" * len(algorithms)]
    for dataset in datasets:
        cells = []
        for algorithm in algorithms:
            scores = [100 * r["max_success"] for r in results if r["algorithm"] == algorithm and r["dataset"] == dataset]
            if not scores:
                cells.append("–")
                continue
            std = statistics.pstdev(scores) if len(scores) > 1 else 0.0
            cells.append(f"{statistics.mean(scores):.1f} ± {std:.1f} (n={len(scores)})")
        lines.append(f"| {dataset} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algorithms", default="bc,bc_rnn", help="comma-separated preset algorithms")
    parser.add_argument("--datasets", default="lift_ph,lift_mh", help="comma-separated <task>_<recipe>")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per generated dataset")
    parser.add_argument("--obs-mode", default="low_dim", choices=("low_dim", "image"), help="preset family and data")
    add_budget_arguments(parser, epochs=20, steps_per_epoch=100, eval_every=5, rollouts=20)
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one thread each)")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("overrides", nargs="*", help="key=value config overrides for every run, or algorithm:key=value for one algorithm's runs")
    args = parser.parse_intermixed_args()  # overrides may come before and after options

    algorithms, datasets = args.algorithms.split(","), args.datasets.split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    paths = {name: dataset_path(name, args.episodes, args.obs_mode) for name in datasets}
    jobs = [
        {"algorithm": a, "dataset": d, "seed": int(s), "path": paths[d], "budget": budget_overrides(args),
         "eval_every": args.eval_every, "out": args.out, "obs_mode": args.obs_mode, "overrides": args.overrides}
        for d in datasets for a in algorithms for s in args.seeds.split(",")
    ]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(run_one, jobs))
    stem = f"{'-'.join(algorithms)}_{'-'.join(datasets)}" + ("_image" if args.obs_mode == "image" else "")
    (args.out / f"{stem}.json").write_text(json.dumps(results, indent=1))
    markdown = table(results, algorithms, datasets)
    protocol = (f"{args.obs_mode} observations, N={args.epochs} epochs × M={args.steps_per_epoch} steps, R={args.rollouts} rollouts every "
                f"E={args.eval_every} epochs, {args.episodes}-episode datasets, seeds {args.seeds}"
                + (f", overrides: {' '.join(args.overrides)}" if args.overrides else ""))
    (args.out / f"{stem}.md").write_text(f"Max success rate (%) over training; {protocol}.\n\n{markdown}\n")
    print(f"\n{protocol}\n{markdown}")


if __name__ == "__main__":
    main()
