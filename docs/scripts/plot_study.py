"""Plot the study's learning curves: success rate against gradient steps, mean over seeds.

    python docs/scripts/plot_study.py docs/results/lift_study --name offline_rl_lift

Reads the run records that `examples/reproduce_study.py` writes (folders of
`<algorithm>-<dataset>-s<seed>.json`, each with its run's `run.json`) with the study
script's own loader, and draws one panel per dataset, one line per algorithm
(mean over seeds, the band between the lowest and highest seed; bars with the seeds'
range when every run has one evaluation) into `docs/images/study-<name>.png`. Gradient
steps come from each record's `train.steps_per_epoch`.
"""

from __future__ import annotations

import argparse
import runpy
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

IMAGES = Path(__file__).resolve().parents[1] / "images"
STUDY = runpy.run_path(str(Path(__file__).resolve().parents[2] / "examples" / "reproduce_study.py"), run_name="study")


def steps_curve(run: dict) -> dict[int, float]:
    """Gradient steps -> success rate of one run's periodic evaluations, those the study scores
    (not the end-of-run evaluation of the lowest-validation-loss checkpoint)."""
    per_epoch = run["run"]["config"]["train"]["steps_per_epoch"]
    return {epoch * per_epoch: rate for epoch, rate in STUDY["periodic_curve"](run).items()}


def plot(runs: list[dict], title: str) -> plt.Figure:
    """One panel per dataset, one line per algorithm."""
    datasets = list(dict.fromkeys(run["dataset"] for run in runs))
    algorithms = list(dict.fromkeys(run["algorithm"] for run in runs))
    colours = {algorithm: f"C{i}" for i, algorithm in enumerate(algorithms)}  # the same in every panel
    figure, axes = plt.subplots(1, len(datasets), figsize=(max(3.6 * len(datasets), 7.0), 3.0), squeeze=False, sharey=True)
    for axis, dataset in zip(axes[0], datasets):
        curves: dict[str, list[dict]] = defaultdict(list)
        for run in runs:
            if run["dataset"] == dataset:
                curves[run["algorithm"]].append(steps_curve(run))
        single = all(len(seed) == 1 for seeds in curves.values() for seed in seeds)
        for index, (algorithm, seeds) in enumerate(curves.items()):
            steps = sorted(set.intersection(*(set(seed) for seed in seeds)))
            values = 100 * np.array([[seed[step] for step in steps] for seed in seeds])
            if single:  # one evaluation per run: bars with the seeds' range
                mean = values.mean()
                axis.bar(index, mean, color=colours[algorithm], yerr=[[mean - values.min()], [values.max() - mean]],
                         capsize=4)
                continue
            axis.plot(steps, values.mean(0), marker="o", color=colours[algorithm], label=algorithm)
            axis.fill_between(steps, values.min(0), values.max(0), color=colours[algorithm], alpha=0.15)
        axis.set_title(dataset)
        if single:
            axis.set_xticks(range(len(curves)), list(curves), fontsize=8)
        else:
            axis.set_xlabel("gradient steps")
        axis.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate (%)")
    if not single:
        handles = [plt.Line2D([], [], color=colours[a], marker="o", label=a) for a in algorithms]
        axes[0][-1].legend(handles=handles, fontsize=8)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    return figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="reproduce_study.py record folders or files")
    parser.add_argument("--name", help="image name: docs/images/study-<name>.png (default: the first path's stem)")
    parser.add_argument("--title", default="success rate during training (mean over seeds, min-max band)")
    args = parser.parse_args()
    figure = plot(STUDY["load_records"](args.results), args.title)
    out = IMAGES / f"study-{args.name or args.results[0].stem}.png"
    figure.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
