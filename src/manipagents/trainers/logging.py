"""Metric logging through TorchRL loggers, learning-curve plots and rollout videos.

:func:`make_logger` returns a :class:`torchrl.record.loggers.Logger` (CSV by default;
TensorBoard or W&B when installed). :class:`RunLogger` adds what a training run needs on
top: one row of metrics per epoch kept in memory (and in checkpoints), the learning-curve
PNG of robomimic Fig. G.1 (success rate and validation loss vs epoch) and, on resume, the
removal of CSV rows written after the checkpoint being resumed.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from torchrl.record.loggers import CSVLogger, Logger

__all__ = ["make_logger", "RunLogger", "plot_learning_curves", "write_video"]

SUCCESS_KEY = "eval/success_rate"
VALID_KEY = "valid/loss"
TRAIN_KEY = "train/loss"


def make_logger(backend: str, *, exp_name: str, log_dir: str | Path, project: str = "manipagents") -> Logger:
    """A TorchRL logger writing under ``log_dir/exp_name``.

    Args:
        backend: ``"csv"``, ``"tensorboard"`` (needs ``tensorboard``) or ``"wandb"`` (needs ``wandb``).
    """
    log_dir = str(log_dir)
    if backend == "csv":
        return CSVLogger(exp_name=exp_name, log_dir=log_dir)
    if backend == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ImportError("logging.backend=tensorboard needs the tensorboard package (pip install tensorboard)") from None
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=log_dir)
    if backend == "wandb":
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ImportError("logging.backend=wandb needs the wandb package (pip install wandb)") from None
        from torchrl.record.loggers import WandbLogger

        return WandbLogger(exp_name=exp_name, save_dir=log_dir, project=project)
    raise ValueError(f"unknown logging backend {backend!r}: expected 'csv', 'tensorboard' or 'wandb'")


class RunLogger:
    """Per-epoch metrics of a run: to a TorchRL logger, in memory, and as a PNG.

    Args:
        logger: where scalars go (``step`` is the epoch).
        plot_path: the learning-curve PNG rewritten after every evaluation (None: no plot).
    """

    def __init__(self, logger: Logger | None, plot_path: str | Path | None = None) -> None:
        self.logger = logger
        self.plot_path = Path(plot_path) if plot_path is not None else None
        self.history: list[dict[str, float]] = []

    def log_epoch(self, epoch: int, metrics: Mapping[str, float]) -> None:
        """Log ``metrics`` (name -> float) for ``epoch``; replot if it holds an evaluation."""
        row = {"epoch": float(epoch), **{k: float(v) for k, v in metrics.items()}}
        self.history.append(row)
        if self.logger is not None:
            for name, value in metrics.items():
                self.logger.log_scalar(name, float(value), step=epoch)
        if self.plot_path is not None and (SUCCESS_KEY in metrics or VALID_KEY in metrics):
            plot_learning_curves(self.history, self.plot_path)

    def log_text(self, name: str, text: str) -> None:
        """Write a block of text (e.g. the final selection table) through the logger."""
        if self.logger is not None and hasattr(self.logger.experiment, "add_text"):
            self.logger.experiment.add_text(name, text)

    def log_hparams(self, hparams: Mapping[str, Any]) -> None:
        if self.logger is not None:
            self.logger.log_hparams(_flatten(hparams))

    def state_dict(self) -> dict[str, Any]:
        return {"history": [dict(row) for row in self.history]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore the history and drop CSV rows logged after its last epoch."""
        self.history = [dict(row) for row in state["history"]]
        last = int(self.history[-1]["epoch"]) if self.history else 0
        if isinstance(self.logger, CSVLogger):
            _truncate_csv(Path(self.logger.experiment.log_dir) / "scalars", last)


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _truncate_csv(folder: Path, last_step: int) -> None:
    """Keep only rows with ``step <= last_step`` in every ``step,value`` CSV under ``folder``."""
    for path in folder.rglob("*.csv"):
        with open(path, newline="") as handle:
            rows = [row for row in csv.reader(handle) if row and int(float(row[0])) <= last_step]
        with open(path, "w", newline="") as handle:
            csv.writer(handle).writerows(rows)


def plot_learning_curves(history: Sequence[Mapping[str, float]], path: str | Path, *, title: str | None = None) -> Path:
    """Success rate vs epoch and validation loss vs epoch, side by side (robomimic Fig. G.1).

    The training loss is drawn (dashed) next to the validation loss when present.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(key: str) -> tuple[np.ndarray, np.ndarray]:
        points = [(row["epoch"], row[key]) for row in history if key in row and math.isfinite(row[key])]
        return (np.array([p[0] for p in points]), np.array([p[1] for p in points]))

    fig, (ax_success, ax_loss) = plt.subplots(1, 2, figsize=(10, 3.8))
    epochs, success = series(SUCCESS_KEY)
    ax_success.plot(epochs, success, marker="o", markersize=3)
    ax_success.set(xlabel="epoch", ylabel="success rate", ylim=(-0.02, 1.02), title="Success rate")
    for key, style, label in ((VALID_KEY, "-", "validation"), (TRAIN_KEY, "--", "training")):
        x, y = series(key)
        if len(x):
            ax_loss.plot(x, y, style, label=label)
    ax_loss.set(xlabel="epoch", ylabel="loss", title="Validation loss")
    if ax_loss.lines:
        ax_loss.legend()
    for ax in (ax_success, ax_loss):
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_video(path: str | Path, frames: np.ndarray, *, fps: int = 20) -> Path:
    """Encode ``frames`` (uint8 ``[T, H, W, 3]``) as an H.264 mp4 with PyAV."""
    import av

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"video frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames.shape[1] // 2 * 2, frames.shape[2] // 2 * 2  # yuv420p needs even sizes
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for frame in frames:
            packet = stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame[:height, :width]), format="rgb24"))
            container.mux(packet)
        container.mux(stream.encode())
    return path
