"""``examples/train_iris.py`` end to end on a tiny budget: dataset generation, training, rollouts, outputs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "train_iris.py"


@pytest.mark.slow
def test_train_iris_generates_a_dataset_trains_evaluates_and_reports(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    command = [
        sys.executable, str(EXAMPLE), "--epochs", "1", "--steps-per-epoch", "5", "--eval-every", "1",
        "--rollouts", "1", "--horizon", "40", "--episodes", "12", "--out", str(tmp_path / "runs"),
    ]
    result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    for row in ("best success", "lowest valid loss", "last"):
        assert row in result.stdout
    (run,) = (tmp_path / "runs" / "iris_low_dim_mh_seed0").iterdir()
    assert (run / "checkpoints" / "last.pt").is_file()
    assert (run / "learning_curves.png").is_file()
    assert any((run / "logs").rglob("*.csv"))
    videos = list((run / "videos").glob("epoch_*.mp4"))
    assert (videos and f"rollout video:   {run / 'videos'}" in result.stdout) or "no rollout video" in result.stdout
    assert f"checkpoints:     {run / 'checkpoints'}" in result.stdout
    (dataset,) = (tmp_path / "cache" / "demonstrations").iterdir()
    assert dataset.name == "Lift-mh-low_dim-12ep-seed0" and (dataset / "meta" / "info.json").is_file()
