"""Plot per-seed training-loss curves of study runs, one panel per variant.

    python docs/scripts/plot_loss_curves.py docs/results/bc_rnn_lift_mh_clipping \
        --out docs/images/bc_rnn-lift_mh-clipping.png

Reads, under each variant folder of the given root (`<root>/<variant>/<run>/`), the
files a training run writes itself: `run.json` (seed, config and every evaluation) and
the CSV log `logs/scalars/train/loss.csv` (epoch, mean training loss of the epoch). Each
panel draws one line per seed, labelled with the seed's success rate at each evaluated
epoch ("stopped" for a run ended before its first evaluation).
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
    }


def plot(root: Path) -> plt.Figure:
    """One panel per variant folder of `root`, one line per seed."""
    variants = sorted(path for path in root.iterdir() if path.is_dir())
    if not variants:
        raise FileNotFoundError(f"{root} holds no variant folders (expected <root>/<variant>/<run>/run.json)")
    figure, axes = plt.subplots(1, len(variants), figsize=(4.2 * len(variants), 3.2), squeeze=False, sharey=True)
    for axis, variant in zip(axes[0], variants):
        runs = sorted((read_run(p.parent) for p in variant.glob("*/run.json")), key=lambda r: r["seed"])
        for run in runs:
            epochs, losses = zip(*run["loss"])
            success = ", ".join(f"{epoch}: {rate:.0f}%" for epoch, rate in run["success"].items())
            axis.plot(epochs, losses, label=f"seed {run['seed']} ({success})" if success else f"seed {run['seed']} (stopped)")
        axis.set_title(variant.name)
        axis.set_xlabel("epoch")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8, title="seed (epoch: success rate)", title_fontsize=8)
    axes[0][0].set_ylabel("training loss (GMM NLL)")
    figure.tight_layout()
    return figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, help="folder of variant folders of run folders")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = parser.parse_args()
    plot(args.root).savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
