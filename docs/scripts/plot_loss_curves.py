"""Plot per-seed training-loss curves of study runs, one panel per variant.

    python docs/scripts/plot_loss_curves.py docs/results/bc_rnn_lift_mh_clipping \
        --out docs/images/bc_rnn-lift_mh-clipping.png
    python docs/scripts/plot_loss_curves.py docs/results/bc_rnn_lift_mh_eval_every_5/run_folders --success \
        --out docs/images/bc_rnn-lift_mh-eval_every_5.png

Reads, under each variant folder of the given root (`<root>/<variant>/<run>/`), the
files a training run writes itself: `run.json` (seed, config and every evaluation) and
the CSV log `logs/scalars/train/loss.csv` (epoch, mean training loss of the epoch). Each
panel draws one line per seed, labelled with the seed's success rate at each evaluated
epoch ("stopped" for a run ended before its first evaluation). With `--success` a second
row of panels draws each seed's success rate at every periodic evaluation, and the legend
gives each seed's best of them (the study's score).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def read_run(folder: Path) -> dict:
    """Seed, per-epoch training loss and success rates (%) by epoch of the run in `folder`."""
    record = json.loads((folder / "run.json").read_text())
    with (folder / "logs" / "scalars" / "train" / "loss.csv").open(newline="") as handle:
        rows = [(int(float(epoch)), float(value)) for epoch, value in csv.reader(handle)]
    evaluations = (record.get("scores") or {}).get("evaluations", {})  # none in a run stopped early
    return {
        "seed": record["config"]["seed"],
        "loss": rows,
        "success": {int(epoch): 100 * e["success_rate"] for epoch, e in sorted(evaluations.items(), key=lambda i: int(i[0]))},
        "every": record["config"]["eval"]["every_epochs"],
    }


def periodic(run: dict) -> dict[int, float]:
    """The run's periodic evaluations (every `eval.every_epochs`), without the end-of-run
    evaluations of checkpoints from other epochs: the study's score is their best."""
    return {epoch: rate for epoch, rate in run["success"].items() if epoch % run["every"] == 0}


def plot(root: Path, success: bool = False) -> plt.Figure:
    """One panel per variant folder of `root`, one line per seed; with `success`, a second
    row with the success rate at every evaluation."""
    variants = sorted(path for path in root.iterdir() if path.is_dir())
    if not variants:
        raise FileNotFoundError(f"{root} holds no variant folders (expected <root>/<variant>/<run>/run.json)")
    rows = 2 if success else 1
    figure, axes = plt.subplots(rows, len(variants), figsize=(4.2 * len(variants), 3.2 * rows), squeeze=False,
                                sharey="row", sharex="col")
    for column, variant in enumerate(variants):
        runs = sorted((read_run(p.parent) for p in variant.glob("*/run.json")), key=lambda r: r["seed"])
        for run in runs:
            epochs, losses = zip(*run["loss"])
            if not run["success"]:
                label = f"seed {run['seed']} (stopped)"
            elif success:
                label = f"seed {run['seed']} (best {max(periodic(run).values()):.0f}%)"
            else:
                label = f"seed {run['seed']} ({', '.join(f'{e}: {r:.0f}%' for e, r in run['success'].items())})"
            line, = axes[0][column].plot(epochs, losses, label=label)
            if success and run["success"]:
                points = periodic(run)
                axes[1][column].plot(list(points), list(points.values()), marker="o", color=line.get_color())
        axes[0][column].set_title(variant.name)
        axes[0][column].legend(fontsize=8, title="seed (best success)" if success else "seed (epoch: success rate)",
                               title_fontsize=8)
        axes[-1][column].set_xlabel("epoch")
        for axis in axes[:, column]:
            axis.grid(alpha=0.3)
    axes[0][0].set_ylabel("training loss (GMM NLL)")
    if success:
        axes[1][0].set_ylabel("success rate (%)")
    figure.tight_layout()
    return figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, help="folder of variant folders of run folders")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--success", action="store_true", help="add a row with every evaluation's success rate")
    args = parser.parse_args()
    plot(args.root, success=args.success).savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
