"""``examples/train_bcq.py`` and ``examples/train_cql.py`` end to end on a tiny budget."""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from manipagents.trainers.checkpoint import load_checkpoint

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.mark.slow
@pytest.mark.parametrize(
    ("example", "recipe", "terms", "flags"),
    [
        ("train_bcq.py", "mg", ("loss_qvalue", "loss_action_sampler", "loss_actor"), ()),
        ("train_bcq.py", "mg", ("loss_qvalue", "loss_action_sampler", "loss_actor"), ("--rollout-perturbation",)),
        ("train_cql.py", "ph", ("loss_qvalue", "loss_actor", "loss_alpha", "loss_alpha_prime"), ()),
    ],
)
def test_offline_rl_example_generates_a_dataset_trains_and_evaluates(tmp_path, example, recipe, terms, flags):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    command = [
        sys.executable, str(EXAMPLES / example), "--epochs", "2", "--steps-per-epoch", "3", "--eval-every", "2",
        "--rollouts", "1", "--horizon", "15", "--episodes", "6", "--threads", "1", "--out", str(tmp_path / "runs"),
        *flags,
    ]
    result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    for row in ("best success", "lowest valid loss", "last"):
        assert row in result.stdout
    (run,) = (tmp_path / "runs").glob(f"*_low_dim_{recipe}_seed0/*")
    assert (run / "checkpoints" / "last.pt").is_file()
    if example == "train_bcq.py":  # the actor shapes the target; the rollouts use it only when asked
        algo = load_checkpoint(run / "checkpoints" / "last.pt")["config"]["algo"]
        assert algo["perturbation"] and algo["rollout_perturbation"] == ("--rollout-perturbation" in flags)
    for term in terms:  # every loss term was logged for both epochs, finite
        with open(run / "logs" / "scalars" / "train" / f"{term}.csv") as f:
            rows = list(csv.reader(f))
        assert [int(epoch) for epoch, _ in rows] == [1, 2]
        assert all(math.isfinite(float(value)) for _, value in rows)
    (dataset,) = (tmp_path / "cache" / "demonstrations").iterdir()
    assert dataset.name == f"Lift-{recipe}-low_dim-6ep-seed0"
