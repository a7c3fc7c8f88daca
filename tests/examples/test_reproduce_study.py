"""`examples/reproduce_study.py`: its table and override routing, and a tiny grid end to end."""

from __future__ import annotations

import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

from manipagents.trainers import load_checkpoint

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "reproduce_study.py"


@pytest.fixture(scope="module")
def study():
    """The example's functions (`table`, `overrides_for`), loaded without running it."""
    return runpy.run_path(str(EXAMPLE), run_name="reproduce_study")


def _result(algorithm, dataset, seed, max_success):
    return {"algorithm": algorithm, "dataset": dataset, "seed": seed, "max_success": max_success}


def test_table_reports_mean_and_population_std_over_seeds(study):
    results = [
        _result("bc", "lift_ph", 0, 0.5), _result("bc", "lift_ph", 1, 1.0),
        _result("bc_rnn", "lift_ph", 0, 0.2),
        _result("bc_rnn", "lift_mh", 0, 0.1), _result("bc_rnn", "lift_mh", 1, 0.2), _result("bc_rnn", "lift_mh", 2, 0.3),
    ]
    # std over seeds by hand: {50, 100} -> 25; {10, 20, 30} -> sqrt(200 / 3) = 8.16
    assert study["table"](results, ["bc", "bc_rnn"], ["lift_ph", "lift_mh"]).splitlines() == [
        "| dataset | bc | bc_rnn |",
        "|---|---|---|",
        "| lift_ph | 75.0 ± 25.0 (n=2) | 20.0 ± 0.0 (n=1) |",
        "| lift_mh | – | 20.0 ± 8.2 (n=3) |",
    ]


def test_prefixed_overrides_reach_only_their_algorithm(study):
    overrides = ["train.batch_size=4", "bc:algo.lr=0.001", "bc_rnn:algo.rnn.hidden_size=8", "name=a:b"]
    assert study["overrides_for"]("bc", overrides) == ["train.batch_size=4", "algo.lr=0.001", "name=a:b"]
    assert study["overrides_for"]("bc_rnn", overrides) == ["train.batch_size=4", "algo.rnn.hidden_size=8", "name=a:b"]
    assert study["overrides_for"]("iris", overrides) == ["train.batch_size=4", "name=a:b"]


@pytest.mark.slow
def test_study_trains_the_grid_and_tabulates_it(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    out = tmp_path / "study"
    command = [
        sys.executable, str(EXAMPLE), "--algorithms", "bc,bc_rnn", "--datasets", "lift_ph,lift_mg", "--seeds", "0,1",
        "--episodes", "4", "--epochs", "1", "--steps-per-epoch", "2", "--eval-every", "1", "--rollouts", "1",
        "--horizon", "5", "--jobs", "2", "--out", str(out), "train.batch_size=4", "bc:algo.lr=0.0123",
    ]
    result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]

    runs = json.loads((out / "bc-bc_rnn_lift_ph-lift_mg.json").read_text())
    grid = [(a, d, s) for d in ("lift_ph", "lift_mg") for a in ("bc", "bc_rnn") for s in (0, 1)]
    assert [(r["algorithm"], r["dataset"], r["seed"]) for r in runs] == grid
    for run in runs:
        assert run["max_success"] == max(run["curve"].values()) and list(run["curve"]) == ["1"]
        config = load_checkpoint(Path(run["run_dir"]) / "checkpoints" / "last.pt")["config"]
        assert Path(run["run_dir"]).parent.name == f"{run['algorithm']}-{run['dataset']}-s{run['seed']}"
        assert (config["algorithm"], config["seed"]) == (run["algorithm"], run["seed"])
        assert Path(config["dataset"]).name == f"Lift-{run['dataset'].split('_')[1]}-low_dim-4ep-seed0"
        assert (config["train"]["num_epochs"], config["train"]["steps_per_epoch"], config["train"]["batch_size"]) == (1, 2, 4)
        assert (config["eval"]["rollouts"], config["eval"]["horizon"]) == (1, 5)
        assert (config["algo"]["lr"] == 0.0123) == (run["algorithm"] == "bc")  # the prefixed override: BC runs only

    expected = runpy.run_path(str(EXAMPLE), run_name="reproduce_study")["table"](runs, ["bc", "bc_rnn"], ["lift_ph", "lift_mg"])
    rows = expected.splitlines()
    assert rows[0] == "| dataset | bc | bc_rnn |" and [r.split(" | ")[0] for r in rows[2:]] == ["| lift_ph", "| lift_mg"]
    assert all(cell.endswith("(n=2)") for row in rows[2:] for cell in row.strip(" |").split(" | ")[1:])
    assert result.stdout.rstrip().endswith(expected)
    table_file = (out / "bc-bc_rnn_lift_ph-lift_mg.md").read_text()
    assert table_file.endswith(f"\n\n{expected}\n") and "N=1 epochs × M=2 steps, R=1 rollouts every E=1 epochs" in table_file
