"""Repeat one learning test of `tests/trainers/test_learning.py` on another seed and float path.

    MUJOCO_GL=egl python docs/scripts/learning_test_seeds.py bc_rnn --seed 3 --mkldnn off
    MUJOCO_GL=egl python docs/scripts/learning_test_seeds.py gail_ppo --seed 10 --override algo.curriculum_eps=0.5

Runs the test's own `<name>_scores` (or `<name>_gaps`) function, on the same scripted
Lift dataset (collected once into the cache), with one torch thread and oneDNN on or off
(`torch.backends.mkldnn.enabled`), and appends one JSON line to `--out`: the test, seed,
float path, its command, the scores, the wall time, the dataset's digest (the SHA-256 of its
`meta/checksums.json`), the machine (CPU capability, load), the library versions and the commit.
`--override` changes the GAIL + PPO test's settings (config overrides on top of its
budget) to probe them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
RECIPES = {"bcq": "mg", "cql": "mg"}  # the rest train on proficient demonstrations
EPISODES = {"gail_ppo": 30}  # Zhu et al.'s 30 demonstrations; the offline tests use 100


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", help="test function stem: bc, bc_rnn, hbc, iris, bcq, gail_ppo (scores) or cql (gaps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mkldnn", choices=("on", "off"), default="on", help="oneDNN kernels on or off")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override of the gail_ppo runs (repeatable)")
    parser.add_argument("--runs", type=Path, default=Path("runs/learning_tests"), help="where the run folders go")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "learning_tests.jsonl")
    args = parser.parse_args()

    torch.set_num_threads(1)
    torch.backends.mkldnn.enabled = args.mkldnn == "on"
    sys.path.insert(0, str(ROOT))
    from manipagents.envs.collect import cached_demonstrations
    from manipagents.trainers.provenance import dataset_digest, git_state, library_versions, machine_state, portable_record
    from tests.trainers import test_learning

    run = getattr(test_learning, f"{args.name}_scores", None) or getattr(test_learning, f"{args.name}_gaps")
    if args.override and args.name != "gail_ppo":
        parser.error("--override applies to the gail_ppo test only")
    dataset = cached_demonstrations("Lift", RECIPES.get(args.name, "ph"), EPISODES.get(args.name, 100))
    code = git_state(ROOT)  # the code that runs: read before the run, not after it
    start = time.time()
    folder = "-".join([f"{args.name}-s{args.seed}-mkldnn_{args.mkldnn}", *args.override])
    scores = run(dataset, args.runs / folder, args.seed, *args.override)
    record = {
        "test": args.name,
        "command": portable_record([Path(sys.executable).name, *sys.argv], Path.cwd()),
        "seed": args.seed,
        "mkldnn": args.mkldnn,
        **({"overrides": args.override} if args.override else {}),
        "scores": scores,
        "seconds": round(time.time() - start, 1),
        # the demonstrations' files, pinned (the run records' dataset digest): two machines' records
        # tell whether their runs started from the same data
        "dataset": {
            "path": portable_record(str(dataset), Path.cwd()),
            "checksums_sha256": dataset_digest(dataset),
        },
        "machine": machine_state(),  # CPU capability, load, threads
        "versions": library_versions(),
        "code": code,
    }
    print(json.dumps(record), flush=True)
    with args.out.open("a") as handle:
        handle.write(json.dumps(record) + "\n")


if __name__ == "__main__":
    main()
