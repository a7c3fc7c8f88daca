"""Logging: CSV scalars through TorchRL's CSVLogger, the learning-curve PNG, mp4 videos."""

from __future__ import annotations

import numpy as np
import pytest

from manipagents.trainers.logging import RunLogger, make_logger, plot_learning_curves, write_video


def _rows(path):
    return [tuple(float(x) for x in line.split(",")) for line in path.read_text().split()]


def test_run_logger_writes_csv_and_png_and_truncates_on_resume(tmp_path):
    logger = RunLogger(make_logger("csv", exp_name="logs", log_dir=tmp_path), tmp_path / "curves.png")
    logger.log_epoch(1, {"train/loss": 3.0, "valid/loss": 2.5})
    assert (tmp_path / "curves.png").exists(), "replotted when there is a validation loss"
    logger.log_epoch(2, {"train/loss": 2.0, "valid/loss": 2.0, "eval/success_rate": 0.4})
    state = logger.state_dict()
    logger.log_epoch(3, {"train/loss": 1.0, "valid/loss": 2.2, "eval/success_rate": 0.6})
    scalars = tmp_path / "logs" / "scalars"
    assert _rows(scalars / "train" / "loss.csv") == [(1, 3.0), (2, 2.0), (3, 1.0)]
    assert _rows(scalars / "eval" / "success_rate.csv") == [(2, 0.4), (3, 0.6)]

    import matplotlib.image

    image = matplotlib.image.imread(tmp_path / "curves.png")
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 2 * image.shape[0]  # two panels

    # resuming from the epoch-2 state drops what was logged after it
    again = RunLogger(make_logger("csv", exp_name="logs", log_dir=tmp_path), tmp_path / "curves.png")
    again.load_state_dict(state)
    assert _rows(scalars / "train" / "loss.csv") == [(1, 3.0), (2, 2.0)]
    assert _rows(scalars / "eval" / "success_rate.csv") == [(2, 0.4)]
    again.log_epoch(3, {"train/loss": 0.5})
    # the kept rows are rewritten with the LF endings the logger appends with
    assert (scalars / "train" / "loss.csv").read_bytes() == b"1,3.0\n2,2.0\n3,0.5\n"
    assert [row["epoch"] for row in again.history] == [1, 2, 3]


@pytest.fixture
def plotted_axes(monkeypatch) -> dict:
    """`{"axes": ...}` of the last figure saved (filled when a plot is written)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    captured = {}
    original = plt.Figure.savefig

    def capture(fig, *args, **kwargs):
        captured["axes"] = fig.axes
        return original(fig, *args, **kwargs)

    monkeypatch.setattr(plt.Figure, "savefig", capture)
    return captured


def test_learning_curves_plot_success_and_validation_loss(tmp_path, plotted_axes):
    history = [
        {"epoch": 1.0, "valid/loss": 3.0, "train/loss": 3.5},
        {"epoch": 2.0, "valid/loss": 2.0, "train/loss": 2.5, "eval/success_rate": 0.3},
        {"epoch": 3.0, "valid/loss": 2.5, "train/loss": 1.5, "eval/success_rate": 0.7},
    ]
    plot_learning_curves(history, tmp_path / "c.png")
    success_ax, loss_ax = plotted_axes["axes"]
    (success_line,) = success_ax.lines
    assert list(success_line.get_xdata()) == [2.0, 3.0] and list(success_line.get_ydata()) == [0.3, 0.7]
    labels = {line.get_label(): list(line.get_ydata()) for line in loss_ax.lines}
    assert labels == {"validation": [3.0, 2.0, 2.5], "training": [3.5, 2.5, 1.5]}


def test_online_learning_curves_plot_success_return_and_stage_against_env_frames(tmp_path, plotted_axes):
    history = [
        {"epoch": 1.0, "frames": 400.0, "train/loss": 3.0, "episode/task_return": 0.5},
        {"epoch": 2.0, "frames": 800.0, "episode/task_return": 1.5, "eval/success_rate": 0.1, "eval/return": 0.2, "eval/stage": 0.4},
        {"epoch": 3.0, "frames": 1200.0, "eval/success_rate": 0.3, "eval/return": 0.6, "eval/stage": 1.1},
    ]
    plot_learning_curves(history, tmp_path / "c.png")
    success_ax, return_ax = plotted_axes["axes"]
    (success_line,) = success_ax.lines
    assert list(success_line.get_xdata()) == [800.0, 1200.0] and list(success_line.get_ydata()) == [0.1, 0.3]
    curves = {line.get_label(): (list(line.get_xdata()), list(line.get_ydata())) for line in return_ax.lines}
    assert curves == {
        "evaluation return": ([800.0, 1200.0], [0.2, 0.6]),
        "evaluation mean stage": ([800.0, 1200.0], [0.4, 1.1]),
        "training episodes' return": ([400.0, 800.0], [0.5, 1.5]),
    }
    assert success_ax.get_xlabel() == return_ax.get_xlabel() == "env frames"


def test_unknown_backend_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown logging backend 'mlflw'"):
        make_logger("mlflw", exp_name="x", log_dir=tmp_path)


def test_write_video_encodes_the_frames(tmp_path):
    import av

    frames = np.zeros((6, 32, 48, 3), dtype=np.uint8)
    for t in range(6):
        frames[t, :, :, t % 3] = 40 * t + 20  # one colour channel per frame
    path = write_video(tmp_path / "v.mp4", frames, fps=10)
    with av.open(str(path)) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == 6 and decoded[0].shape == (32, 48, 3)
    for t, frame in enumerate(decoded):
        channel_means = frame.reshape(-1, 3).mean(0)
        assert int(np.argmax(channel_means)) == t % 3
        assert abs(channel_means[t % 3] - (40 * t + 20)) < 12
    with pytest.raises(ValueError, match="uint8"):
        write_video(tmp_path / "w.mp4", frames.astype(np.float32))
