"""`docs/scripts/learning_test_seeds.py`: one line per run, holding what tells two machines' runs apart."""

from __future__ import annotations

import hashlib
import json
import runpy
import sys
from pathlib import Path

import torch

from manipagents.trainers.provenance import library_versions

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "docs" / "scripts" / "learning_test_seeds.py"


def test_a_record_holds_the_scores_overrides_dataset_digest_versions_and_commit(monkeypatch, tmp_path):
    from tests.trainers import test_learning

    calls = []

    def scores(dataset, out, seed, *overrides):
        calls.append((Path(dataset), seed, overrides))
        return {"full": {"distance": 0.1}, "rl_only": {"distance": 0.3}}

    monkeypatch.setattr(test_learning, "gail_ppo_scores", scores)
    out = tmp_path / "seeds.jsonl"
    argv = ["learning_test_seeds.py", "gail_ppo", "--seed", "3", "--override", "algo.lam=0.2",
            "--runs", str(tmp_path / "runs"), "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    threads = torch.get_num_threads()
    try:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    finally:
        torch.set_num_threads(threads)
        torch.backends.mkldnn.enabled = True
    (record,) = [json.loads(line) for line in out.read_text().splitlines()]
    ((dataset, seed, overrides),) = calls
    assert (seed, overrides) == (3, ("algo.lam=0.2",))
    assert dataset.name == "Lift-ph-low_dim-30ep-seed0"  # Zhu et al.'s 30 demonstrations
    assert record["scores"] == {"full": {"distance": 0.1}, "rl_only": {"distance": 0.3}}
    assert (record["test"], record["seed"], record["mkldnn"], record["overrides"]) == ("gail_ppo", 3, "on", ["algo.lam=0.2"])
    assert record["command"][1].endswith("docs/scripts/learning_test_seeds.py") and record["command"][2:] == argv[1:]
    assert record["dataset"]["checksums_sha256"] == hashlib.sha256((dataset / "meta" / "checksums.json").read_bytes()).hexdigest()
    assert record["dataset"]["path"].endswith("demonstrations/Lift-ph-low_dim-30ep-seed0")
    assert record["versions"] == library_versions() and record["machine"]["torch_threads"] == 1
    assert record["code"] is None or len(record["code"]["commit"]) == 40
