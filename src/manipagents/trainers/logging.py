"""Metric logging through TorchRL loggers, learning-curve plots and rollout videos.

`make_logger` returns a [`Logger`][torchrl.record.loggers.Logger] (CSV by default;
TensorBoard or W&B when installed). `RunLogger` adds what a training run needs on top:
one row of metrics per epoch kept in memory (and in checkpoints), the learning-curve PNG
of robomimic Fig. G.1 (success rate and validation loss vs epoch), hyperparameters in the
form each backend accepts (`csv_hparams`, `tensorboard_hparams`, `wandb_hparams`) and, on
resume, the removal of what was logged after the checkpoint being resumed.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from enum import Enum
from numbers import Integral, Real
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger, WandbLogger

__all__ = [
    "make_logger",
    "RunLogger",
    "plain_hparams",
    "csv_hparams",
    "tensorboard_hparams",
    "wandb_hparams",
    "plot_learning_curves",
    "write_video",
]

SUCCESS_KEY = "eval/success_rate"
VALID_KEY = "valid/loss"
TRAIN_KEY = "train/loss"


def make_logger(backend: str, *, exp_name: str, log_dir: str | Path, project: str = "manipagents") -> Logger:
    """A TorchRL logger writing under `log_dir/exp_name`.

    Args:
        backend: `"csv"`, `"tensorboard"` (needs `tensorboard`) or `"wandb"` (needs `wandb`;
            set `WANDB_MODE=offline` to log without an account or a network).
    """
    log_dir = str(log_dir)
    if backend == "csv":
        return CSVLogger(exp_name=exp_name, log_dir=log_dir)
    if backend == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ImportError("logging.backend=tensorboard needs the tensorboard package (pip install tensorboard)") from None
        return TensorboardLogger(exp_name=exp_name, log_dir=log_dir)
    if backend == "wandb":
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ImportError("logging.backend=wandb needs the wandb package (pip install wandb)") from None
        # TorchRL would record the Python packages under the config key "env", which the
        # run's own `env` (the task) overwrites: keep the config's meaning.
        save_dir = str(Path(log_dir) / exp_name)
        return WandbLogger(exp_name=exp_name, save_dir=save_dir, project=project, log_env_packages=False)
    raise ValueError(f"unknown logging backend {backend!r}: expected 'csv', 'tensorboard' or 'wandb'")


# --------------------------------------------------------------------------- hyperparameters


def plain_hparams(hparams: Mapping[str, Any]) -> dict[str, Any]:
    """`hparams` as JSON data: nested dicts with string keys of None, bool, int, float, str and lists.

    Tuples and lists become lists, paths their strings, enums their values, numpy and
    torch scalars Python numbers, dataclasses dicts, `torch.device`/`torch.dtype` their
    names. Anything else raises `TypeError` naming the key.

    Examples:
        >>> from enum import Enum
        >>> class Head(Enum):
        ...     GMM = "gmm"
        >>> plain_hparams({"dims": (64, 64), "data": Path("/tmp/lift"), "head": Head.GMM, "lr": np.float32(0.5)})
        {'dims': [64, 64], 'data': '/tmp/lift', 'head': 'gmm', 'lr': 0.5}
    """
    return _plain(hparams, "")


def csv_hparams(hparams: Mapping[str, Any]) -> dict[str, str]:
    """The CSV logger's rule: one `key: value` line per flattened key, each value as its JSON text.

    JSON text keeps every value on one line (a string's newlines are escaped) and lets
    `json.loads` read it back exactly.

    Examples:
        >>> csv_hparams({"seed": 0, "dataset": None, "train": {"dims": (300, 400), "split": "train"}})
        {'seed': '0', 'dataset': 'null', 'train.dims': '[300, 400]', 'train.split': '"train"'}
    """
    return {key: json.dumps(value) for key, value in _flatten(plain_hparams(hparams)).items()}


def tensorboard_hparams(hparams: Mapping[str, Any]) -> dict[str, bool | int | float | str]:
    """TensorBoard's rule: HParams hold only bool, int, float and str, under flat keys.

    Nested dicts are flattened with dots; None, lists and empty dicts become their JSON
    text (as in the run's `config.json`). Loggers of other kinds get this form too:
    flat scalars and text are what every hparams API accepts.

    Examples:
        >>> tensorboard_hparams({"seed": 0, "dataset": None, "train": {"dims": (300, 400), "split": "train"}})
        {'seed': 0, 'dataset': 'null', 'train.dims': '[300, 400]', 'train.split': 'train'}
    """
    flat = _flatten(plain_hparams(hparams))
    scalar = (bool, int, float, str)
    return {key: value if isinstance(value, scalar) else json.dumps(value) for key, value in flat.items()}


def wandb_hparams(hparams: Mapping[str, Any]) -> dict[str, Any]:
    """W&B's rule: the run config holds nested dicts of JSON values, so `plain_hparams` as it is.

    Examples:
        >>> wandb_hparams({"dataset": None, "train": {"dims": (300, 400)}})
        {'dataset': None, 'train': {'dims': [300, 400]}}
    """
    return plain_hparams(hparams)


HPARAMS_RULES: dict[type[Logger], Callable[[Mapping[str, Any]], dict[str, Any]]] = {
    CSVLogger: csv_hparams,
    TensorboardLogger: tensorboard_hparams,
    WandbLogger: wandb_hparams,
}


def _hparams_rule(logger: Logger) -> Callable[[Mapping[str, Any]], dict[str, Any]]:
    for kind, rule in HPARAMS_RULES.items():
        if isinstance(logger, kind):
            return rule
    return tensorboard_hparams


def _plain(value: Any, key: str) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v, f"{key}.{k}" if key else str(k)) for k, v in value.items()}
    if isinstance(value, Enum):
        return _plain(value.value, key)
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (np.generic, torch.Tensor)) and np.ndim(value) == 0:
        return _plain(value.item(), key)
    if isinstance(value, Integral):
        return int(value)
    if isinstance(value, Real):
        return float(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (torch.device, torch.dtype)):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_plain(item, f"{key}[{i}]") for i, item in enumerate(value)]
    raise TypeError(
        f"hyperparameter {key!r} is a {type(value).__name__}: expected None, bool, int, float, str, "
        "a path, an enum, a list/tuple or a mapping of these"
    )


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings as one level with dotted keys; an empty mapping stays a value."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


# --------------------------------------------------------------------------- per-run logger


class RunLogger:
    """Per-epoch metrics of a run: to a TorchRL logger, in memory, and as a PNG.

    Args:
        logger: where scalars go (`step` is the epoch).
        plot_path: the learning-curve PNG rewritten after every evaluation (None: no plot).

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> run = RunLogger(make_logger("csv", exp_name="logs", log_dir=folder))
        >>> run.log_hparams({"seed": 0, "train": {"dims": (300, 400)}})
        >>> run.log_epoch(1, {"train/loss": 0.5})
        >>> (folder / "logs" / "scalars" / "train" / "loss.csv").read_text()
        '1,0.5\\n'
        >>> run.close()
    """

    def __init__(self, logger: Logger | None, plot_path: str | Path | None = None) -> None:
        self.logger = logger
        self.plot_path = Path(plot_path) if plot_path is not None else None
        self.history: list[dict[str, float]] = []

    def log_epoch(self, epoch: int, metrics: Mapping[str, float]) -> None:
        """Log `metrics` (name -> float) for `epoch`; replot if it holds an evaluation."""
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
        """Record the run's hyperparameters (e.g. its resolved config) in the backend's accepted form.

        The form is `HPARAMS_RULES`'s rule for the logger's class; other loggers get
        `tensorboard_hparams`'s flat scalars and text.
        """
        if self.logger is not None:
            self.logger.log_hparams(_hparams_rule(self.logger)(hparams))

    def close(self) -> None:
        """Flush and release the backend: close the TensorBoard writer, finish the W&B run.

        CSV rows are flushed as they are written. Closing twice is harmless.
        """
        if isinstance(self.logger, TensorboardLogger):
            self.logger.experiment.close()
        elif isinstance(self.logger, WandbLogger):
            self.logger.experiment.finish()

    def state_dict(self) -> dict[str, Any]:
        return {"history": [dict(row) for row in self.history]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore the history and drop what the backend logged after its last epoch.

        CSV files lose their later rows; TensorBoard gets a purge marker, so that its
        readers hide the earlier events of every later step (TensorBoard's `purge_step`).
        W&B runs are not rewound: a resumed run is logged as a new W&B run.
        """
        self.history = [dict(row) for row in state["history"]]
        last = int(self.history[-1]["epoch"]) if self.history else 0
        if isinstance(self.logger, CSVLogger):
            _truncate_csv(Path(self.logger.experiment.log_dir) / "scalars", last)
        elif isinstance(self.logger, TensorboardLogger):
            _purge_tensorboard(self.logger.experiment, first_step=last + 1)


def _truncate_csv(folder: Path, last_step: int) -> None:
    """Keep only complete rows with `step <= last_step` in every `step,value` CSV under `folder`.

    Rows are rewritten with the LF endings that TorchRL's `CSVExperiment` appends with.
    """
    for path in folder.rglob("*.csv"):
        with open(path, newline="") as handle:
            rows = [row for row in csv.reader(handle) if len(row) == 2 and int(float(row[0])) <= last_step]
        with open(path, "w", newline="") as handle:
            csv.writer(handle, lineterminator="\n").writerows(rows)


def _purge_tensorboard(writer: Any, first_step: int) -> None:
    """Mark events of steps `>= first_step` written before now as orphaned (hidden by readers)."""
    from tensorboard.compat.proto.event_pb2 import Event, SessionLog

    writer.file_writer.add_event(Event(step=first_step, session_log=SessionLog(status=SessionLog.START)))
    writer.flush()


def plot_learning_curves(history: Sequence[Mapping[str, float]], path: str | Path, *, title: str | None = None) -> Path:
    """Success rate and, beside it, the losses (offline) or the returns (online) of a run's history.

    Offline runs (robomimic Fig. G.1): success rate and validation loss against the epoch,
    the training loss dashed beside it. Online runs (their rows hold `frames`, Zhu et al.
    Fig. 4): success rate and the evaluation's task return and mean highest stage against
    env frames, the training episodes' task return (`episode/task_return`) dashed beside them.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    online = any("frames" in row for row in history)
    x_key, x_label = ("frames", "env frames") if online else ("epoch", "epoch")

    def series(key: str) -> tuple[np.ndarray, np.ndarray]:
        points = [(row[x_key], row[key]) for row in history if key in row and x_key in row and math.isfinite(row[key])]
        return (np.array([p[0] for p in points]), np.array([p[1] for p in points]))

    fig, (ax_success, ax_right) = plt.subplots(1, 2, figsize=(10, 3.8))
    x, success = series(SUCCESS_KEY)
    ax_success.plot(x, success, marker="o", markersize=3)
    ax_success.set(xlabel=x_label, ylabel="success rate", ylim=(-0.02, 1.02), title="Success rate")
    if online:
        curves = (("eval/return", "-", "evaluation return"), ("eval/stage", "-", "evaluation mean stage"),
                  ("episode/task_return", "--", "training episodes' return"))
        right = dict(xlabel=x_label, ylabel="task return / stage", title="Task return and stage")
    else:
        curves = ((VALID_KEY, "-", "validation"), (TRAIN_KEY, "--", "training"))
        right = dict(xlabel=x_label, ylabel="loss", title="Validation loss")
    for key, style, label in curves:
        xs, ys = series(key)
        if len(xs):
            ax_right.plot(xs, ys, style, label=label)
    ax_right.set(**right)
    if ax_right.lines:
        ax_right.legend()
    for ax in (ax_success, ax_right):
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
    """Encode `frames` (uint8 `[T, H, W, 3]`) as an H.264 mp4 with PyAV."""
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
