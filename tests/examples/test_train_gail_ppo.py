"""``examples/train_gail_ppo.py`` end to end on a tiny budget: demonstrations, online training, evaluation, report."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from manipagents.trainers import load_checkpoint

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "train_gail_ppo.py"


@pytest.mark.slow
def test_train_gail_ppo_generates_demonstrations_trains_online_and_reports(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache"), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [
        sys.executable, str(EXAMPLE), "--epochs", "2", "--steps-per-epoch", "2", "--eval-every", "1", "--rollouts", "2",
        "--horizon", "20", "--episodes", "4", "--out", str(tmp_path / "runs"), "algo.num_envs=2", "algo.window=10",
    ]
    result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    (run,) = (tmp_path / "runs" / "gail_ppo_low_dim_ph_seed0").iterdir()
    best = load_checkpoint(run / "checkpoints" / "best_success.pt")
    last = load_checkpoint(run / "checkpoints" / "last.pt")
    assert (last["epoch"], last["step"]) == (2, 40)  # 2 batches of 2 envs x 10 steps
    assert last["config"]["algo"]["ppo_updates"] == 2 and last["config"]["eval"]["horizon"] == 20
    rate = best["trainer"]["selection"]["evaluations"][best["epoch"]]["success_rate"]
    assert f"best checkpoint: batch {best['epoch']} " in result.stdout
    assert f"success rate {rate:.3f}" in result.stdout
    assert (run / "report.txt").read_text().splitlines()[1].startswith("best checkpoint: batch")
    assert any((run / "logs").rglob("*.csv")) and (run / "learning_curves.png").is_file()
    assert any((run / "videos").glob("epoch_*.mp4")) or "no rollout video" in result.stdout
    (dataset,) = (tmp_path / "cache" / "demonstrations").iterdir()
    assert dataset.name == "Lift-ph-low_dim-4ep-seed0"
