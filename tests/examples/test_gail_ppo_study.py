"""``examples/gail_ppo_study.py`` on a tiny budget: two variants trained, portable records, the table and the curves."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "gail_ppo_study.py"


@pytest.mark.slow
def test_gail_ppo_study_trains_each_variant_and_tabulates_its_records(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache"), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [
        sys.executable, str(EXAMPLE), "--variants", "full,rl_only", "--seeds", "0", "--episodes", "4", "--frames", "40",
        "--eval-every", "1", "--rollouts", "2", "--jobs", "1", "--out", "records", "--runs", "runs", "--plot", "curves.png",
        "algo.num_envs=2", "algo.window=10", "algo.episode_length=15", "eval.horizon=15", "eval.num_envs=2",
        "algo.ppo_updates=2", "algo.discriminator_updates=2", "train.batch_size=16",
    ]
    work = tmp_path / "work"  # the working folder; the cache lies beside it
    work.mkdir()
    result = subprocess.run(command, check=False, env=env, cwd=work, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    records = {}
    for variant, lam in (("full", 0.5), ("rl_only", 0.0)):
        path = work / "records" / f"Lift-{variant}-s0.json"
        assert str(tmp_path) not in path.read_text(), "a record names this machine's folders"
        record = json.loads(path.read_text())
        assert record["run"]["config"]["algo"]["lam"] == lam and record["run"]["config"]["algo"]["total_frames"] == 40
        assert record["run"]["dataset"]["path"] == "$MANIPAGENTS_CACHE/demonstrations/Lift-ph-low_dim-4ep-seed0"
        assert [e["frames"] for e in record["evaluations"]] == [20.0, 40.0]  # 2 batches of 2 envs x 10 steps
        records[variant] = record
    assert (work / "curves.png").is_file() and (work / "records" / "lift_ablation.md").is_file()

    tabulated = subprocess.run(
        [sys.executable, str(EXAMPLE), "--tabulate", "records", "--variants", "full,rl_only"],
        check=True, env=env, cwd=work, capture_output=True, text=True, timeout=300,
    ).stdout
    for variant, record in records.items():
        rates = [e["eval/success_rate"] for e in record["evaluations"]]
        stages = [e["eval/stage"] for e in record["evaluations"]]
        row = next(line for line in tabulated.splitlines() if line.startswith(f"| {variant} |"))
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[1] == f"{100 * sum(rates) / 2:.1f} ± 0.0" and cells[2] == f"{sum(stages) / 2:.2f} ± 0.00"
        assert cells[3] == f"{100 * max(rates):.1f} ± 0.0" and cells[5] == "0"
