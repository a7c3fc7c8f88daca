"""`examples/action_dropping.py` on a tiny budget: three datasets, fine-tuned policies, per-seed records, the table."""

from __future__ import annotations

import json
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

from manipagents.trainers.provenance import portable_record

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "action_dropping.py"


@pytest.mark.slow
def test_action_dropping_example_fine_tunes_and_tabulates(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    command = [
        sys.executable, str(EXAMPLE), "--episodes", "4", "--steps", "100", "--finetune-steps", "50",
        "--rollouts", "2", "--horizon", "20", "--eval-p", "0,0.5", "--threads", "1", "--out", str(tmp_path / "runs"),
        "--results", str(tmp_path / "results"),
    ]
    result = subprocess.run(command, check=False, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    for label in ("trained on clean data", "fine-tuned on clean data", "fine-tuned with dropping"):
        assert re.search(rf"\| {label} \| \d+\.\d ± \d+\.\d \| \d+\.\d ± \d+\.\d \|", result.stdout), result.stdout
    datasets = sorted(p.name for p in (tmp_path / "cache" / "demonstrations").iterdir())
    assert datasets == ["Lift-ph-low_dim-4ep-seed0", "Lift-ph-low_dim-4ep-seed0-drop0.5", "Lift-ph-low_dim-4ep-seed1"]
    (tuned,) = (tmp_path / "runs" / "bc-dropping-s0").iterdir()
    config = json.loads((tuned / "config.json").read_text())
    assert config["train"]["init_weights"].endswith("best_valid.pt") and "bc-s0" in config["train"]["init_weights"]

    record = json.loads((tmp_path / "results" / "s0.json").read_text())
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == ["s0.json"]
    # records name the working folder `.` (portable_record), here tmp_path
    assert record["command"][1:] == portable_record(command, tmp_path)[1:] and record["evaluation"]["rollouts"] == 2
    for label, policy in record["policies"].items():
        assert list(policy["success"]) == ["0", "0.5"] and all(0.0 <= v <= 1.0 for v in policy["success"].values())
        run = json.loads((tmp_path / Path(policy["checkpoint"]).parents[1] / "run.json").read_text())
        assert policy["run"] == portable_record(run, tmp_path) and run["ended"] is not None
    assert record["policies"]["fine-tuned with dropping"]["run"]["dataset"]["action_dropping"] == 0.5
    assert record["policies"]["fine-tuned on clean data"]["run"]["dataset"]["seed"] == 1
    # the printed table is the one computed from the record file alone
    example = runpy.run_path(str(EXAMPLE), run_name="action_dropping")
    assert result.stdout.rstrip().endswith(example["table"](example["load_records"]([tmp_path / "results"])))
