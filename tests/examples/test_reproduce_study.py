"""`examples/reproduce_study.py`: scores and tables computed from run records, override routing, a tiny grid end to end."""

from __future__ import annotations

import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

from manipagents.envs.collect import recipe_version
from manipagents.trainers import load_checkpoint
from manipagents.trainers.provenance import portable_record

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "reproduce_study.py"


@pytest.fixture(scope="module")
def study():
    """The example's functions (`table`, `overrides_for`), loaded without running it."""
    return runpy.run_path(str(EXAMPLE), run_name="reproduce_study")


def _record(algorithm, dataset, seed, best, *, extra=0.0):
    """A record whose periodic evaluations (every 10 epochs) peak at `best`; the extra evaluation of
    the lowest-validation-loss checkpoint at epoch 13 scores `extra` and must not count."""
    evaluations = {"10": best / 2, "20": best, "13": extra}
    return {
        "algorithm": algorithm, "dataset": dataset, "seed": seed, "run_dir": f"runs/{algorithm}-{seed}",
        "run": {"config": {"eval": {"every_epochs": 10}},
                "scores": {"evaluations": {e: {"success_rate": r} for e, r in evaluations.items()}}},
    }


def test_a_run_scores_the_best_periodic_evaluation_of_its_record(study):
    record = _record("bc", "lift_ph", 0, 0.4, extra=0.9)
    assert study["curve"](record) == {10: 0.2, 13: 0.9, 20: 0.4}
    assert study["max_success"](record) == 0.4


def test_table_reports_mean_and_population_std_over_seeds(study):
    records = [
        _record("bc", "lift_ph", 0, 0.5), _record("bc", "lift_ph", 1, 1.0, extra=1.0),
        _record("bc_rnn", "lift_ph", 0, 0.2),
        _record("bc_rnn", "lift_mh", 0, 0.1), _record("bc_rnn", "lift_mh", 1, 0.2), _record("bc_rnn", "lift_mh", 2, 0.3),
    ]
    # population std over seeds by hand: {50, 100} -> 25; {10, 20, 30} -> sqrt(200 / 3) = 8.16
    assert study["table"](records, ["bc", "bc_rnn"], ["lift_ph", "lift_mh"]).splitlines() == [
        "| dataset | BC | BC-RNN |",
        "|---|---|---|",
        "| Lift (PH) | 75.0 ± 25.0 (n=2) | 20.0 ± 0.0 (n=1) |",
        "| Lift (MH) | – | 20.0 ± 8.2 (n=3) |",
    ]
    assert study["per_seed"](records, ["bc", "bc_rnn"], ["lift_mh"]).splitlines()[2] == "| Lift (MH) | – | 10 / 20 / 30 |"


def test_tabulate_reads_record_folders_and_refuses_files_that_are_not_run_records(study, tmp_path):
    folder = tmp_path / "records"
    folder.mkdir()
    for record in (_record("bc", "lift_ph", 0, 0.5), _record("bc", "lift_ph", 1, 0.7), _record("bcq", "lift_ph", 0, 0.25)):
        (folder / f"{record['algorithm']}-lift_ph-s{record['seed']}.json").write_text(json.dumps(record))
    result = subprocess.run([sys.executable, str(EXAMPLE), "--tabulate", str(folder)],
                            check=True, capture_output=True, text=True, timeout=120)
    rows = result.stdout.splitlines()
    assert rows[:3] == ["| dataset | BC | BCQ |", "|---|---|---|", "| Lift (PH) | 60.0 ± 10.0 (n=2) | 25.0 ± 0.0 (n=1) |"]
    assert "| Lift (PH) | 50 / 70 | 25 |" in rows
    scores_only = tmp_path / "scores.json"  # a list of scores, with no run record behind it
    scores_only.write_text(json.dumps([{"algorithm": "bc", "dataset": "lift_ph", "seed": 0, "max_success": 1.0}]))
    with pytest.raises(ValueError, match="scores.json is not a run record"):
        study["load_records"]([folder, scores_only])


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
        "--horizon", "5", "--jobs", "2", "--out", str(out), "--runs", str(tmp_path / "runs"), "train.batch_size=4",
        "bc:algo.lr=0.0123",
    ]
    result = subprocess.run(command, check=False, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]

    # records name the working folder `.` (portable_record), here tmp_path
    grid = [(a, d, s) for d in ("lift_ph", "lift_mg") for a in ("bc", "bc_rnn") for s in (0, 1)]
    assert sorted(p.name for p in out.glob("*.json")) == sorted(f"{a}-{d}-s{s}.json" for a, d, s in grid)
    runs = [json.loads((out / f"{a}-{d}-s{s}.json").read_text()) for a, d, s in grid]
    for run in runs:
        assert list(run["run"]["scores"]["evaluations"]) == ["1"]
        assert run["study_command"][1:] == portable_record(command, tmp_path)[1:]
        assert run["run_dir"].startswith("./runs/")
        run_dir = tmp_path / run["run_dir"]
        assert run["run"] == portable_record(json.loads((run_dir / "run.json").read_text()), tmp_path)  # the run's own record
        assert run["run"]["dataset"]["profile"] == run["dataset"].split("_")[1]
        assert run["run"]["dataset"]["recipe_version"] == recipe_version(run["dataset"].split("_")[1])
        config = load_checkpoint(run_dir / "checkpoints" / "last.pt")["config"]
        assert run["run"]["config"] == portable_record(config, tmp_path)
        assert Path(run["run_dir"]).parent.name == f"{run['algorithm']}-{run['dataset']}-s{run['seed']}"
        assert (config["algorithm"], config["seed"]) == (run["algorithm"], run["seed"])
        assert Path(config["dataset"]).name == f"Lift-{run['dataset'].split('_')[1]}-low_dim-4ep-seed0"
        assert (config["train"]["num_epochs"], config["train"]["steps_per_epoch"], config["train"]["batch_size"]) == (1, 2, 4)
        assert (config["eval"]["rollouts"], config["eval"]["horizon"]) == (1, 5)
        assert (config["algo"]["lr"] == 0.0123) == (run["algorithm"] == "bc")  # the prefixed override: BC runs only

    expected = runpy.run_path(str(EXAMPLE), run_name="reproduce_study")["table"](runs, ["bc", "bc_rnn"], ["lift_ph", "lift_mg"])
    rows = expected.splitlines()
    assert rows[0] == "| dataset | BC | BC-RNN |" and [r.split(" | ")[0] for r in rows[2:]] == ["| Lift (PH)", "| Lift (MG)"]
    assert all(cell.endswith("(n=2)") for row in rows[2:] for cell in row.strip(" |").split(" | ")[1:])
    assert expected in result.stdout
    table_file = (out / "bc-bc_rnn_lift_ph-lift_mg.md").read_text()
    assert f"\n\n{expected}\n\nPer seed:" in table_file and "N=1 epochs × M=2 steps, R=1 rollouts every E=1 epochs" in table_file

    # a variant of BC beside its default runs in the same folder: its own records, its own column
    before = (out / "bc-lift_ph-s0.json").read_text()
    variant = [*command[:2], "--algorithms", "bc", "--datasets", "lift_ph", "--seeds", "0", *command[8:-1], "--variant", "lr=0.5", "algo.lr=0.5"]
    result = subprocess.run(variant, check=False, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (out / "bc-lift_ph-s0.json").read_text() == before
    record = json.loads((out / "bc-lr=0.5-lift_ph-s0.json").read_text())
    assert record["algorithm"] == "bc (lr=0.5)" and record["run"]["config"]["algo"]["lr"] == 0.5
    assert Path(record["run_dir"]).parent.name == "bc-lr=0.5-lift_ph-s0"
    both = runpy.run_path(str(EXAMPLE), run_name="reproduce_study")["table"]([*runs, record], ["bc", "bc (lr=0.5)"], ["lift_ph"])
    assert both.splitlines()[0] == "| dataset | BC | BC (lr=0.5) |" and "(n=1)" in both.splitlines()[2]
