"""`examples/train_bc_rnn.py` end to end on a tiny budget: its flags reach the checkpointed config and network."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from manipagents.trainers import load_checkpoint

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "train_bc_rnn.py"


@pytest.mark.slow
def test_train_bc_rnn_checkpoints_the_configured_lstm(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    command = [
        sys.executable, str(EXAMPLE), "--epochs", "2", "--steps-per-epoch", "3", "--eval-every", "2",
        "--rollouts", "1", "--horizon", "10", "--episodes", "4", "--threads", "1", "--out", str(tmp_path / "runs"),
        "--hidden", "8", "--batch-size", "4", "--lr", "0.003", "--min-std", "0.05", "--sample-modes",
    ]
    result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    (run,) = (tmp_path / "runs" / "bc_rnn_low_dim_ph_seed0").iterdir()
    assert f"run folder:      {run}" in result.stdout  # the trainer's report
    for row in ("best success", "lowest valid loss", "last"):
        assert row in result.stdout
    assert (run / "learning_curves.png").is_file()

    checkpoint = load_checkpoint(run / "checkpoints" / "last.pt")
    assert (checkpoint["epoch"], checkpoint["step"]) == (2, 6)
    config = checkpoint["config"]
    (dataset,) = (tmp_path / "cache" / "demonstrations").iterdir()
    assert dataset.name == "Lift-ph-low_dim-4ep-seed0" and config["dataset"] == str(dataset)
    assert config["algorithm"] == "bc_rnn" and config["env"] == "Lift"
    assert config["algo"]["rnn"]["hidden_size"] == 8 and config["algo"]["lr"] == 0.003
    assert config["algo"]["actor"]["min_std"] == 0.05 and config["eval"]["deterministic"] is False
    assert config["train"]["batch_size"] == 4 and config["train"]["num_threads"] == 1
    assert (config["train"]["num_epochs"], config["train"]["steps_per_epoch"]) == (2, 3)
    assert (config["eval"]["every_epochs"], config["eval"]["rollouts"], config["eval"]["horizon"]) == (2, 1, 10)
    # the 2-layer LSTM of Table 8, 8 units wide: gates stacked as [4 * hidden, hidden]
    lstm = {name.rsplit(".", 1)[1]: tensor.shape for name, tensor in checkpoint["model"].items() if ".rnn." in name}
    assert lstm["weight_hh_l0"] == lstm["weight_hh_l1"] == (32, 8) and "weight_hh_l2" not in lstm

    with open(run / "logs" / "scalars" / "train" / "loss.csv") as f:
        assert [int(epoch) for epoch, _ in csv.reader(f)] == [1, 2]
