"""Collected datasets: LeRobot's reader sees what was rolled out; replays, recipes, subsets."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from manipagents.envs import TASKS
from manipagents.envs import collect as collect_module
from manipagents.envs.collect import (
    _frames,
    _rollout,
    add_collect_arguments,
    cached_demonstrations,
    collect_dataset,
    plan_episodes,
    recipe_version,
    run_collect,
)

LEROBOT_REASON = (
    "cross-check against LeRobot's reader: needs lerobot 0.4.x, which the [dev] extra installs only on "
    "Python 3.10/3.11 (no supported lerobot release runs on Python 3.12+)"
)


@pytest.fixture(scope="module")
def lerobot_dataset():
    """LeRobot's `lerobot_dataset` module (the reference reader); skips the test where it is missing."""
    return pytest.importorskip("lerobot.datasets.lerobot_dataset", reason=LEROBOT_REASON)


def _table(root):
    return pq.read_table(sorted((root / "data").rglob("*.parquet"))[0]).to_pandas()


def _sidecar(root):
    return json.loads((root / "meta" / "manipagents.json").read_text())


@pytest.fixture(scope="module")
def lift_ph(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect") / "lift_ph"
    return collect_dataset("Lift", "ph", 3, "low_dim", root, seed=7, show_progress=False)


def test_lerobot_dataset_loads_the_rolled_out_values(lift_ph, lerobot_dataset):
    dataset = lerobot_dataset.LeRobotDataset("local/lift_ph", root=lift_ph)
    assert dataset.num_episodes == 3 and dataset.fps == 20
    expected = [_frames(_rollout(("Lift", "low_dim", 84, spec, 0.0))[1]) for spec in plan_episodes("Lift", "ph", 3, 7)]
    assert len(dataset) == sum(len(e["action"]) for e in expected)
    index = 0
    for episode, frames in enumerate(expected):
        for t in range(len(frames["action"])):
            item = dataset[index]
            assert item["episode_index"].item() == episode and item["frame_index"].item() == t
            for name in ("observation.robot0_eef_pos", "observation.object", "action"):
                np.testing.assert_array_equal(item[name].numpy(), frames[name][t])
            for name in ("next.success", "next.done", "next.reward"):
                assert item[name].item() == frames[name][t, 0]
            np.testing.assert_allclose(item["state"].numpy(), frames["state"][t], rtol=1e-6, atol=1e-6)
            index += 1
        assert frames["next.success"][-1, 0] and frames["next.done"][-1, 0]
        assert not frames["next.done"][:-1].any()
    assert item["task"] == "lift the cube"


def test_replaying_stored_actions_reproduces_the_episode(lift_ph):
    table = _table(lift_ph)
    env = TASKS["Lift"]()
    for episode, rows in table.groupby("episode_index"):
        states = np.stack(rows["state"].to_numpy())
        actions = np.stack(rows["action"].to_numpy())
        env.reset(options={"state": states[0]})
        for t, action in enumerate(actions):
            np.testing.assert_array_equal(env.get_state(), states[t])  # exact, float64
            _, _, terminated, _, info = env.step(action)
        assert info["success"] == rows["next.success"].iloc[-1] == terminated


def test_episode_info_and_meta(lift_ph):
    side = _sidecar(lift_ph)
    info = side["episode_info"]
    assert [i["profile"] for i in info] == ["ph"] * 3 and all(i["success"] for i in info)
    assert [i["length"] for i in info] == _table(lift_ph).groupby("episode_index").size().tolist()
    assert len({i["seed"] for i in info}) == 3
    assert side["meta"]["env"] == {
        "name": "Lift",
        "kwargs": {"obs_mode": "low_dim", "image_size": 84, "reward": "sparse", "horizon": 400},
    }
    assert side["meta"]["recipe_version"] == recipe_version("ph") == 1
    assert sorted(side["splits"]["train"] + side["splits"]["valid"]) == [0, 1, 2]


def test_cached_dataset_is_collected_again_when_its_recipe_changes(tmp_path, monkeypatch):
    monkeypatch.setenv("MANIPAGENTS_CACHE", str(tmp_path))
    calls = []
    original = collect_module.collect_dataset

    def counting(*args, **kwargs):
        calls.append(args)
        return original(*args, **kwargs)

    monkeypatch.setattr(collect_module, "collect_dataset", counting)
    path = cached_demonstrations("Lift", "mg", 2, workers=1)
    assert cached_demonstrations("Lift", "mg", 2, workers=1) == path and len(calls) == 1  # reused
    assert _sidecar(path)["meta"]["recipe_version"] == recipe_version("mg")
    monkeypatch.setitem(collect_module.RECIPE_VERSIONS, "mg", recipe_version("mg") + 1)
    assert cached_demonstrations("Lift", "mg", 2, workers=1) == path and len(calls) == 2  # stale: collected again
    assert _sidecar(path)["meta"]["recipe_version"] == recipe_version("mg")


#: a process asking for a 2-episode dataset; it says when it collects, after waiting long enough that
#: a second process started beside it has checked the cache too
_ASK_FOR_THE_DATASET = """
import time
import manipagents.envs.collect as collect
original = collect.collect_dataset
def announced(*args, **kwargs):
    print("collecting", flush=True)
    time.sleep(3.0)
    return original(*args, **kwargs)
collect.collect_dataset = announced
print(collect.cached_demonstrations("Lift", "ph", 2, workers=1))
"""


def test_processes_asking_for_the_same_dataset_at_once_collect_it_once(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    processes = [
        subprocess.Popen([sys.executable, "-c", _ASK_FOR_THE_DATASET], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outputs = [p.communicate(timeout=300) for p in processes]
    assert all(p.returncode == 0 for p in processes), [err[-2000:] for _, err in outputs]
    lines = [out.split() for out, _ in outputs]
    assert sum(words.count("collecting") for words in lines) == 1  # the second process waited and reused it
    (first, second) = (words[-1] for words in lines)
    assert first == second
    assert [p.name for p in (tmp_path / "demonstrations").iterdir()] == [Path(first).name]  # the lock lives elsewhere
    assert _sidecar(Path(first))["meta"]["recipe_version"] == recipe_version("ph")


def test_action_dropping_executes_the_last_executed_action_instead_of_a_dropped_command(tmp_path):
    root = collect_dataset("Lift", "ph", 2, "low_dim", tmp_path / "drop", seed=3, show_progress=False,
                           action_dropping=0.5)
    assert _sidecar(root)["meta"]["action_dropping"] == 0.5
    env, dropped, steps = TASKS["Lift"](), 0, 0
    for _, rows in _table(root).groupby("episode_index"):
        states, commands = np.stack(rows["state"].to_numpy()), np.stack(rows["action"].to_numpy())
        executed = commands[0]
        for t in range(len(commands) - 1):
            env.reset(options={"state": states[t]})
            env.step(commands[t])
            if np.array_equal(env.get_state(), states[t + 1]):
                executed = commands[t]
            else:  # the command was dropped: the last executed action explains the next state
                env.reset(options={"state": states[t]})
                env.step(executed)
                np.testing.assert_array_equal(env.get_state(), states[t + 1])
                dropped += int(t > 0)
            steps += int(t > 0)
        assert rows["next.success"].iloc[-1]
    # p = 0.5 per step after the first: within 4 standard deviations of the binomial
    assert abs(dropped - 0.5 * steps) < 4 * np.sqrt(0.25 * steps), (dropped, steps)


def test_mh_recipe_filter_keys_and_stratified_split(tmp_path):
    root = collect_dataset("Lift", "mh", 12, "low_dim", tmp_path / "mh", seed=1, show_progress=False)
    side = _sidecar(root)
    keys, info = side["filter_keys"], side["episode_info"]
    assert sorted(keys["better"] + keys["okay"] + keys["worse"]) == list(range(12))
    assert all(info[e]["profile"] == "worse" for e in keys["worse"])
    assert keys["worse_okay"] == sorted(keys["worse"] + keys["okay"])
    assert set(keys["okay_better"]) == set(keys["okay"]) | set(keys["better"])
    operators = {i["operator"] for i in info}
    assert len(operators) == 6  # two operators per quality
    # 20% / 50%: drawn within each operator (two episodes each here: at least one each)
    for key in ("20_percent", "50_percent"):
        assert {info[e]["operator"] for e in keys[key]} == operators
    valid = side["splits"]["valid"]
    assert len({info[e]["operator"] for e in valid}) == 6 and not set(valid) & set(side["splits"]["train"])


def test_paired_recipe_shares_initial_states():
    specs = plan_episodes("PickPlaceCan", "paired", 6, seed=0)
    assert [s.profile for s in specs] == ["ph", "toss"] * 3
    assert all(specs[2 * k].seed == specs[2 * k + 1].seed for k in range(3))
    assert len({s.seed for s in specs}) == 3
    with pytest.raises(ValueError, match="even"):
        plan_episodes("PickPlaceCan", "paired", 5)
    with pytest.raises(ValueError, match="Lift"):
        plan_episodes("Lift", "paired", 4)


def test_mg_recipe_checkpoints_are_graded():
    specs = plan_episodes("PickPlaceCan", "mg", 26, seed=0)
    competences = [s.competence for s in specs]
    assert len(set(competences)) == 13 and competences == sorted(competences)
    assert all(s.max_steps == 150 and s.fixed_length and s.keep_failures for s in specs)


def test_image_dataset_stores_exact_frames(tmp_path, lerobot_dataset):
    root = collect_dataset("Stack", "ph", 1, "image", tmp_path / "img", image_mode="image", image_size=32,
                           show_progress=False)
    dataset = lerobot_dataset.LeRobotDataset("local/img", root=root)
    spec = plan_episodes("Stack", "ph", 1, 0)[0]
    frames = _frames(_rollout(("Stack", "all", 32, spec, 0.0))[1])
    for t in (0, len(dataset) - 1):
        image = dataset[t]["observation.images.robot0_eye_in_hand"]  # float CHW in [0, 1]
        np.testing.assert_array_equal(
            (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8),
            frames["observation.images.robot0_eye_in_hand"][t],
        )
    assert "observation.object" in dataset.features  # image datasets keep the low-dim observations


@pytest.fixture(scope="module")
def collected_with_one_and_two_workers(tmp_path_factory):
    root = tmp_path_factory.mktemp("workers")
    return tuple(
        collect_dataset("Lift", "mh", 6, "image", root / name, workers=workers, seed=3, image_size=32,
                        show_progress=False)
        for name, workers in (("one", 1), ("two", 2))
    )


@pytest.mark.slow
def test_same_seed_same_dataset_with_one_or_two_workers(collected_with_one_and_two_workers):
    one, two = collected_with_one_and_two_workers
    assert _table(one).equals(_table(two))
    assert _sidecar(one) == _sidecar(two)
    assert sorted(p.relative_to(one) for p in one.rglob("*.mp4")) == sorted(p.relative_to(two) for p in two.rglob("*.mp4"))


@pytest.mark.slow
def test_lerobot_decodes_the_collected_video(collected_with_one_and_two_workers, lerobot_dataset):
    one, _ = collected_with_one_and_two_workers
    video = lerobot_dataset.LeRobotDataset("local/one", root=one, video_backend="pyav")  # torchcodec needs system FFmpeg
    spec = plan_episodes("Lift", "mh", 6, 3)[0]
    frames = _frames(_rollout(("Lift", "all", 32, spec, 0.0))[1])
    decoded = (video[3]["observation.images.agentview"].permute(1, 2, 0).numpy() * 255).astype(float)
    assert np.abs(decoded - frames["observation.images.agentview"][3]).mean() < 8  # lossy mp4


def test_command_line_arguments(tmp_path, capsys):
    parser = add_collect_arguments(argparse.ArgumentParser())
    args = parser.parse_args(["--task", "Stack", "--profile", "better", "--episodes", "1", "--obs", "low_dim",
                              "--out", str(tmp_path / "cli"), "--seed", "2", "--no-progress"])
    assert run_collect(args) == 0
    assert str(tmp_path / "cli") in capsys.readouterr().out
    assert _sidecar(tmp_path / "cli")["episode_info"][0]["profile"] == "better"
    with pytest.raises(SystemExit):
        parser.parse_args(["--task", "Lift", "--profile", "expert", "--episodes", "1", "--out", "x"])
