"""`run.json`: every training run records its command, resolved config, dataset recipe, code and scores."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from datetime import datetime

import pytest

from manipagents.trainers import OfflineTrainer, apply_overrides, resume, train
from manipagents.trainers import provenance
from manipagents.trainers.config import config_to_dict
from manipagents.trainers.provenance import RECORD_FIELDS, git_state, read_run_record
from manipagents.trainers.selection import EvalResult

from .synthetic import SyntheticSource, tiny_config

SCRIPT = {2: 0.25, 4: 0.75}  # success rate of the scripted evaluations, by epoch


class Interrupted(Exception):
    pass


@pytest.fixture
def scripted_evaluations(monkeypatch):
    def evaluation(self, epoch):
        success = SCRIPT.get(epoch, 0.0)
        return EvalResult(success_rate=success, mean_return=success, mean_length=50.0, num_rollouts=10)

    monkeypatch.setattr(OfflineTrainer, "evaluate_policy", evaluation)


def _source(tmp_path):
    """A synthetic dataset dressed as one of our collectors' (its sidecar meta and checksums file)."""
    source = SyntheticSource()
    source.root = tmp_path / "lift_mg"
    (source.root / "meta").mkdir(parents=True)
    (source.root / "meta" / "checksums.json").write_text('{"data/chunk-000/episode_000000.parquet": "ab"}')
    source.meta = {"profile": "mg", "recipe_version": 2, "seed": 3, "action_dropping": 0.0, "env": {"name": "Lift"}}
    return source


def test_a_run_writes_a_complete_record(tmp_path, scripted_evaluations, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["train.py", "--seed", "7", "algo.lr=0.02"])
    config = tiny_config("bc/low_dim/ph", tmp_path, "eval.every_epochs=2", "seed=7", "algo.lr=0.02")
    seen_while_running = []

    def callback(trainer, epoch, metrics):
        seen_while_running.append(read_run_record(trainer.run_dir))

    result = train(config, source=_source(tmp_path), env_factory=lambda parts: None, callbacks=[callback])
    record = json.loads((result.run_dir / "run.json").read_text())

    assert set(record) == set(RECORD_FIELDS)
    assert record["command"] == {"argv": ["train.py", "--seed", "7", "algo.lr=0.02"], "cwd": os.getcwd()}
    assert record["config"] == config_to_dict(apply_overrides(config, ["env=Lift"]))  # resolved: env from the data
    assert (record["config"]["seed"], record["config"]["algo"]["lr"]) == (7, 0.02)
    digest = hashlib.sha256(b'{"data/chunk-000/episode_000000.parquet": "ab"}').hexdigest()
    assert record["dataset"] == {"path": str(tmp_path / "lift_mg"), "profile": "mg", "recipe_version": 2, "seed": 3,
                                 "action_dropping": 0.0, "checksums_sha256": digest}
    head = subprocess.run(["git", "rev-parse", "HEAD"], check=False, capture_output=True, text=True,
                          cwd=os.path.dirname(provenance.__file__))
    if head.returncode == 0:
        assert record["code"]["commit"] == head.stdout.strip() and isinstance(record["code"]["dirty"], bool)
    else:
        assert record["code"] is None
    assert {"torch", "torchrl", "tensordict", "mujoco", "numpy", "manipagents", "python"} <= set(record["versions"])
    assert record["machine"]["cpu_capability"] and record["machine"]["torch_threads"] >= 1
    assert len(record["machine"]["load_average"]) == 3
    # an unfinished run says so; a finished one has its end time and every score
    assert [r["ended"] for r in seen_while_running] == [None] * 4 and seen_while_running[0]["scores"] is None
    assert datetime.fromisoformat(record["started"]) <= datetime.fromisoformat(record["ended"])
    scores = record["scores"]
    evaluated = {int(e): r["success_rate"] for e, r in scores["evaluations"].items()}
    assert {e: evaluated[e] for e in (2, 4)} == {2: 0.25, 4: 0.75}
    assert set(evaluated) - {2, 4} <= {result.selection.epochs()["best_valid"]}  # evaluated at the end
    assert scores["evaluations"]["4"] == {"success_rate": 0.75, "mean_return": 0.75, "mean_length": 50.0, "num_rollouts": 10}
    assert scores["selected"] == result.selection.epochs() and scores["selected"]["best_success"] == 4
    assert {int(e): v for e, v in scores["valid_losses"].items()} == {
        int(row["epoch"]): pytest.approx(row["valid/loss"]) for row in result.history
    }


def test_resume_keeps_the_record_and_appends_the_resume(tmp_path, scripted_evaluations, monkeypatch):
    config = tiny_config("bc/low_dim/ph", tmp_path, "eval.every_epochs=2")
    source = _source(tmp_path)

    def interrupt(trainer, epoch, metrics):
        if epoch == 3:
            raise Interrupted

    monkeypatch.setattr(sys, "argv", ["first"])
    with pytest.raises(Interrupted):
        train(config, source=source, env_factory=lambda parts: None, run_dir=tmp_path / "run", callbacks=[interrupt])
    first = read_run_record(tmp_path / "run")
    assert first["ended"] is None and first["scores"] is None

    monkeypatch.setattr(sys, "argv", ["second", "--resume"])
    resume(tmp_path / "run", source=source, env_factory=lambda parts: None)
    record = read_run_record(tmp_path / "run")
    assert (record["command"]["argv"], record["started"]) == (["first"], first["started"])
    assert [r["command"]["argv"] for r in record["resumed"]] == [["second", "--resume"]]
    assert record["ended"] is not None and {"2", "4"} <= set(record["scores"]["evaluations"])


def _git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def test_git_state_reads_commit_and_dirtiness_and_is_none_outside_a_checkout(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.txt").write_text("a\n")
    _git(repo, "add", "a.txt")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "a")
    clean = git_state(repo)
    assert clean["commit"] == _git(repo, "rev-parse", "HEAD") and len(clean["commit"]) == 40
    assert (clean["dirty"], clean["changed"]) == (False, [])
    (repo / "a.txt").write_text("b\n")
    (repo / "new.txt").write_text("new\n")
    dirty = git_state(repo)
    assert dirty["commit"] == clean["commit"] and dirty["dirty"] and sorted(dirty["changed"]) == ["a.txt", "new.txt"]
    assert dirty["diff_sha256"] == hashlib.sha256(_git(repo, "diff", "HEAD").encode() + b"\n").hexdigest()
    assert dirty["diff_sha256"] != clean["diff_sha256"]
    outside = tmp_path / "outside"
    outside.mkdir()
    assert git_state(outside) is None


def test_git_state_gives_up_on_a_git_that_hangs(tmp_path, monkeypatch):
    fake = tmp_path / "bin" / "git"
    fake.parent.mkdir()
    fake.write_text("#!/bin/sh\nsleep 30\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setattr(provenance, "GIT_TIMEOUT_S", 0.2)
    assert git_state(tmp_path) is None


def test_an_incomplete_record_is_named(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"command": {}, "config": {}}))
    with pytest.raises(ValueError, match=r"run\.json: run record lacks dataset, code, versions"):
        read_run_record(tmp_path)
    (tmp_path / "run.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"run\.json: not a readable run record"):
        read_run_record(tmp_path / "run.json")


def test_portable_records_name_the_folders_of_this_machine_only_where_a_path_starts(tmp_path, monkeypatch):
    from manipagents.trainers.provenance import portable_record

    cache = tmp_path / "cache"
    monkeypatch.setenv("MANIPAGENTS_CACHE", str(cache))
    root = tmp_path / "repo"
    record = {
        "cwd": str(root),
        "argv": ["train.py", f"dataset={cache}/Lift-ph", f"output_dir={root}/runs"],
        "dataset": {"path": f"{cache}/Lift-ph", "seed": 0},
        "sibling": f"{root}-old/x",  # another folder whose name starts like the root's
        "text": f"ran in {root}/runs and {tmp_path}/elsewhere",
    }
    assert portable_record(record, root) == {
        "cwd": ".",
        "argv": ["train.py", "dataset=$MANIPAGENTS_CACHE/Lift-ph", "output_dir=./runs"],
        "dataset": {"path": "$MANIPAGENTS_CACHE/Lift-ph", "seed": 0},
        "sibling": f"{root}-old/x",
        "text": f"ran in ./runs and {tmp_path}/elsewhere",
    }
