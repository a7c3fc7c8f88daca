"""Test-wide settings: deterministic seeds, pinned threads, offscreen rendering, parallel groups."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import pytest
import torch

torch.set_num_threads(int(os.environ.get("MANIPAGENTS_TEST_THREADS", "1")))

LEARNING_TESTS = "tests/trainers/test_learning.py"
MAX_WORKERS = 4  # each worker holds a few GiB at most (the learning tests' runs); more would not shorten the longest group


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core this process may use, at most `MAX_WORKERS`."""
    usable = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count() or 1)
    return max(1, min(len(usable), MAX_WORKERS))


def pytest_collection_modifyitems(config, items):
    """Groups for pytest-xdist's `--dist loadgroup` (the suite runs on every core, `-n auto`).

    A test module is one group, so its module-scoped fixtures (datasets, trained runs, a Ray
    instance) are built once, on one worker. The learning tests, most of the suite's time, are a
    group each and come first, the two GAIL + PPO tests (three runs' time each: they share their
    RL-only runs through `test_learning.shared_run`) first of all, so that the workers start on
    the longest tests together and finish together instead of one of them ending alone on a long
    group. pytest-xdist hands the groups out in this order because of `--no-loadscope-reorder`
    (`pyproject.toml`); by default it sends the groups with the most tests first.
    """
    order = {}
    for item in items:
        path = item.nodeid.split("::")[0]
        if path != LEARNING_TESTS:
            group, order[item.nodeid] = path, 2
        else:
            gail_ppo = "lift_ph_30" in item.fixturenames  # Zhu et al.'s 30 demonstrations
            group, order[item.nodeid] = item.nodeid, 0 if gail_ppo else 1
        item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=lambda item: order[item.nodeid])  # stable: file order kept within each rank


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
