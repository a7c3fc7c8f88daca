"""Run the robomimic study's comparison on our simulated datasets and tabulate it.

For every algorithm × dataset × seed, the `<algorithm>/<obs mode>/<type>` preset (the
paper's hyperparameter tables) is trained with a CPU-sized version of the App. B.2
protocol (N epochs × M gradient steps, R rollouts every E epochs). As in the paper, a
run scores the maximum success rate over its periodic evaluations, and a cell reports the
mean ± population standard deviation (`statistics.pstdev`) over seeds.

Each run's record goes to `--out/<algorithm>-<dataset>-s<seed>.json` (with `--variant V`:
`<algorithm>-V-<dataset>-s<seed>.json`, labelled `<algorithm> (V)`): the study's
command next to the run folder's `run.json` (the run's command, resolved config, dataset
recipe version, commit, versions, machine and every evaluation; see
`manipagents.trainers.provenance`), with this machine's folders written as names that hold
on every machine (`.` for the working folder, `$MANIPAGENTS_CACHE`, `~`). The table is computed from those files only and
written to `--out/<algorithms>_<datasets>.md`; `--tabulate` recomputes it from record
files or folders. Run folders go to `--runs`.

    python examples/reproduce_study.py --algorithms bc,bc_rnn --datasets lift_ph,lift_mh
    python examples/reproduce_study.py --algorithms bc_rnn,hbc,iris --datasets can_paired --jobs 2
    python examples/reproduce_study.py --epochs 60 --steps-per-epoch 50 train.batch_size=64  # every run
    python examples/reproduce_study.py --algorithms bc,bcq bc:algo.lr=1e-3  # only the BC runs
    python examples/reproduce_study.py --algorithms bc_rnn --obs-mode image observation.crop_size=null
    python examples/reproduce_study.py --algorithms bcq --datasets lift_mg --variant rollout_perturbation=false algo.rollout_perturbation=false
    python examples/reproduce_study.py --tabulate docs/results/lift_study --algorithms bc,bc_rnn,cql --datasets lift_ph,lift_mh,lift_mg

Datasets are generated once by the scripted demonstrators (`<task>_<recipe>`, recipes
`ph`, `mh`, `mg`, `paired`) and reused from the cache.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from manipagents.envs.collect import cached_demonstrations
from manipagents.trainers import add_budget_arguments, budget_overrides
from manipagents.trainers.provenance import portable_record, read_run_record

TASKS = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare"}
# the paper uses the PH hyperparameters for its Can-Paired dataset's proficient operator
PRESET_TYPE = {"ph": "ph", "mh": "mh", "mg": "mg", "paired": "ph"}
ALGORITHM_LABELS = {
    "bc": "BC", "bc_rnn": "BC-RNN", "bcq": "BCQ", "cql": "CQL", "hbc": "HBC", "iris": "IRIS",
    "bcq (rollout_perturbation=false)": "BCQ, actor in the target only",
    "bc_rnn (no_crop)": "BC-RNN, no random crop", "bc_rnn (no_wrist_camera)": "BC-RNN, no wrist camera",
    "bc_rnn (flatten)": "BC-RNN, flatten pooling",
}


def algorithm_header(algorithm: str) -> str:
    """A table column's title: `BCQ`, or `BCQ (<variant>)` for `bcq (<variant>)` without a label of its own."""
    name, _, variant = algorithm.partition(" (")
    return ALGORITHM_LABELS.get(algorithm) or (f"{ALGORITHM_LABELS.get(name, name)} ({variant}" if variant else algorithm)


def dataset_path(name: str, episodes: int, obs_mode: str = "low_dim") -> Path:
    """Generate (once) and return the dataset `<task>_<recipe>` (with cameras for `image`)."""
    task, recipe = name.split("_")
    return cached_demonstrations(TASKS[task], recipe, episodes, obs_mode=obs_mode)


def overrides_for(algorithm: str, overrides: list[str]) -> list[str]:
    """The overrides that apply to `algorithm`: unprefixed ones and `<algorithm>:key=value`."""
    selected = []
    for override in overrides:
        prefix, sep, rest = override.partition(":")
        if not sep or "=" in prefix:
            selected.append(override)
        elif prefix == algorithm:
            selected.append(rest)
    return selected


def algorithm_label(job: dict) -> str:
    """The algorithm as its records name it: `<algorithm>`, or `<algorithm> (<variant>)`."""
    return f"{job['algorithm']} ({job['variant']})" if job["variant"] else job["algorithm"]


def record_stem(job: dict) -> str:
    """`<algorithm>[-<variant>]-<dataset>-s<seed>`: the run's name and its record's file name."""
    variant = f"-{re.sub(r'[^A-Za-z0-9_.=-]+', '_', job['variant'])}" if job["variant"] else ""
    return f"{job['algorithm']}{variant}-{job['dataset']}-s{job['seed']}"


def run_one(job: dict) -> dict:
    """Train one (algorithm, dataset, seed) run in this process; write and return its record."""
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
            f"output_dir={job['runs']}",
            f"name={record_stem(job)}",
            *overrides_for(job["algorithm"], job["overrides"]),
        ],
    )
    result = train(config)
    record = {
        "algorithm": algorithm_label(job),
        **{k: job[k] for k in ("dataset", "seed")},
        "study_command": job["command"],
        "run_dir": str(result.run_dir),
        "run": read_run_record(result.run_dir),
    }
    path = job["out"] / f"{record_stem(job)}.json"
    path.write_text(json.dumps(portable_record(record, Path.cwd()), indent=1) + "\n")
    return record


def curve(record: dict[str, Any]) -> dict[int, float]:
    """Success rate at every evaluated epoch of a run record."""
    evaluations = record["run"]["scores"]["evaluations"]
    return {int(epoch): e["success_rate"] for epoch, e in sorted(evaluations.items(), key=lambda item: int(item[0]))}


def periodic_curve(record: dict[str, Any]) -> dict[int, float]:
    """The periodic evaluations of `curve` (every `eval.every_epochs` epochs), without the extra
    evaluation of the lowest-validation-loss checkpoint at the end."""
    every = record["run"]["config"]["eval"]["every_epochs"]
    return {epoch: rate for epoch, rate in curve(record).items() if epoch % every == 0}


def max_success(record: dict[str, Any]) -> float:
    """The paper's score: the best of the periodic evaluations (`periodic_curve`)."""
    periodic = periodic_curve(record)
    if not periodic:
        every = record["run"]["config"]["eval"]["every_epochs"]
        raise ValueError(f"{record['run_dir']}: no periodic evaluation (every {every} epochs) in its run record")
    return max(periodic.values())


def load_records(paths: list[Path]) -> list[dict[str, Any]]:
    """Run records from record files or folders of them."""
    records = []
    for path in paths:
        for file in sorted(path.glob("*.json")) if path.is_dir() else [path]:
            record = json.loads(file.read_text())
            if not isinstance(record, dict) or "run" not in record:
                raise ValueError(f"{file} is not a run record of this script: it has no 'run' entry")
            records.append(record)
    return records


def cell_runs(records: list[dict], algorithm: str, dataset: str) -> list[dict]:
    """The run records of one cell."""
    return [r for r in records if r["algorithm"] == algorithm and r["dataset"] == dataset]


def dataset_label(name: str) -> str:
    """`lift_ph` -> `Lift (PH)`, `can_paired` -> `Can (Paired)`."""
    task, _, recipe = name.partition("_")
    return f"{task.capitalize()} ({recipe.upper() if len(recipe) == 2 else recipe.capitalize()})" if recipe else name


def table(records: list[dict], algorithms: list[str], datasets: list[str]) -> str:
    """Markdown table: datasets × algorithms, mean ± population std (over seeds) of the max
    success rate (%)."""
    header = [algorithm_header(a) for a in algorithms]
    lines = ["| dataset | " + " | ".join(header) + " |", "|---|" + "---|" * len(algorithms)]
    for dataset in datasets:
        cells = []
        for algorithm in algorithms:
            runs = cell_runs(records, algorithm, dataset)
            if not runs:
                cells.append("–")
                continue
            scores = [100 * max_success(r) for r in runs]
            cells.append(f"{statistics.mean(scores):.1f} ± {statistics.pstdev(scores):.1f} (n={len(scores)})")
        lines.append(f"| {dataset_label(dataset)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_seed(records: list[dict], algorithms: list[str], datasets: list[str]) -> str:
    """Markdown table of each run's max success rate (%), seeds in increasing order."""
    lines = ["| dataset | " + " | ".join(algorithm_header(a) for a in algorithms) + " |",
             "|---|" + "---|" * len(algorithms)]
    for dataset in datasets:
        cells = []
        for algorithm in algorithms:
            runs = sorted(cell_runs(records, algorithm, dataset), key=lambda r: r["seed"])
            cells.append(" / ".join(f"{100 * max_success(r):.0f}" for r in runs) or "–")
        lines.append(f"| {dataset_label(dataset)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def tables(records: list[dict], algorithms: list[str], datasets: list[str]) -> str:
    """The mean ± std table and the per-seed table."""
    return f"{table(records, algorithms, datasets)}\n\nPer seed:\n\n{per_seed(records, algorithms, datasets)}"


def _order(records: list[dict], key: str, given: str | None) -> list[str]:
    return given.split(",") if given else list(dict.fromkeys(r[key] for r in records))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algorithms", help="comma-separated preset algorithms (default: bc,bc_rnn; with --tabulate: all)")
    parser.add_argument("--datasets", help="comma-separated <task>_<recipe> (default: lift_ph,lift_mh; with --tabulate: all)")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per generated dataset")
    parser.add_argument("--obs-mode", default="low_dim", choices=("low_dim", "image"), help="preset family and data")
    add_budget_arguments(parser, epochs=20, steps_per_epoch=100, eval_every=5, rollouts=20)
    parser.add_argument("--variant", metavar="NAME",
                        help="label these runs `<algorithm> (NAME)` (their own record files), e.g. the overrides they differ by")
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one thread each)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="where the run records and the table go")
    parser.add_argument("--runs", type=Path, default=Path("runs/study"), help="where the run folders go")
    parser.add_argument("--tabulate", type=Path, nargs="+", metavar="PATH",
                        help="train nothing: print the tables of these record files or folders")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides for every run, or algorithm:key=value for one algorithm's runs")
    args = parser.parse_intermixed_args()  # overrides may come before and after options

    if args.tabulate:
        records = load_records(args.tabulate)
        print(tables(records, _order(records, "algorithm", args.algorithms), _order(records, "dataset", args.datasets)))
        return
    algorithms = (args.algorithms or "bc,bc_rnn").split(",")
    datasets = (args.datasets or "lift_ph,lift_mh").split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    paths = {name: dataset_path(name, args.episodes, args.obs_mode) for name in datasets}
    jobs = [
        {"algorithm": a, "dataset": d, "seed": int(s), "path": paths[d], "budget": budget_overrides(args),
         "variant": args.variant, "out": args.out, "runs": args.runs, "obs_mode": args.obs_mode, "overrides": args.overrides,
         "command": [Path(sys.executable).name, *sys.argv]}
        for d in datasets for a in algorithms for s in args.seeds.split(",")
    ]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(run_one, jobs))
    records = load_records([args.out / f"{record_stem(j)}.json" for j in jobs])
    protocol = (f"{args.obs_mode} observations, N={args.epochs} epochs × M={args.steps_per_epoch} steps, R={args.rollouts} rollouts every "
                f"E={args.eval_every} epochs, {args.episodes}-episode datasets, seeds {args.seeds}"
                + (f", overrides: {' '.join(args.overrides)}" if args.overrides else ""))
    text = tables(records, list(dict.fromkeys(algorithm_label(j) for j in jobs)), datasets)
    stem = f"{'-'.join(algorithms)}_{'-'.join(datasets)}" + (f"_{args.variant}" if args.variant else "") + ("_image" if args.obs_mode == "image" else "")
    (args.out / f"{stem}.md").write_text(f"Max success rate (%) over training, mean ± population std over seeds; {protocol}.\n\n{text}\n")
    print(f"\n{protocol}\n{text}")


if __name__ == "__main__":
    main()
