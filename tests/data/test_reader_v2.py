"""Reading v2.1 / v2.0 datasets laid out by hand per the v2.x layout."""

from __future__ import annotations

import numpy as np
import pytest

from manipagents.data import load_lerobot
from tests.data.fixtures import CAMERA, task_of, write_v2_dataset

LENGTHS = (6, 9, 7)


def concat(episodes, key):
    return np.concatenate([ep[key] for ep in episodes])


@pytest.mark.parametrize("version", ["v2.1", "v2.0"])
def test_low_dim_values_tasks_and_stats(tmp_path, version):
    episodes = write_v2_dataset(tmp_path / "ds", lengths=LENGTHS, version=version)
    src = load_lerobot(tmp_path / "ds", cache_dir=tmp_path / "cache")
    td = src.as_tensordict()
    assert src.codebase_version == version and src.robot_type == "test_bot"
    assert np.array_equal(td["observation", "state"].numpy(), concat(episodes, "observation.state"))
    assert np.array_equal(td["action"].numpy(), concat(episodes, "action"))
    assert np.array_equal(td["next", "reward"].numpy(), concat(episodes, "next.reward"))
    assert np.array_equal(td["episode"].numpy(), np.repeat([0, 1, 2], LENGTHS))
    assert np.array_equal(td["frame_index"].numpy(), np.concatenate([np.arange(n) for n in LENGTHS]))
    assert src.tasks == {0: "task 0", 1: "task 1"}
    assert [src.tasks[int(td["task_index"][s])] for s in src.episode_starts] == [task_of(e) for e in range(3)]
    # v2.1 aggregates the per-episode statistics, v2.0 reads stats.json: both are the
    # statistics of all frames together
    state = concat(episodes, "observation.state").astype(np.float64)
    np.testing.assert_allclose(src.stats["observation.state"]["mean"], state.mean(0), rtol=1e-6)
    np.testing.assert_allclose(src.stats["observation.state"]["std"], state.std(0), rtol=1e-6)
    np.testing.assert_allclose(src.stats["observation.state"]["min"], state.min(0))
    assert src.stats["observation.state"]["count"].tolist() == [sum(LENGTHS)]


def test_video_frames_are_found_by_timestamp_not_position(tmp_path):
    # each mp4 runs at twice the data's fps: between two frames of the episode it holds
    # the negated image, so reading frames by position would return negatives half the time
    episodes = write_v2_dataset(tmp_path / "ds", lengths=LENGTHS, video=True, video_fps=20)
    td = load_lerobot(tmp_path / "ds", cache_dir=tmp_path / "cache").as_tensordict()
    images = td["observation", "images", "front"].numpy().astype(np.float64)
    original = concat(episodes, CAMERA).astype(np.float64)
    error = np.abs(images - original).mean(axis=(1, 2, 3))
    negated = np.abs(images - (255 - original)).mean(axis=(1, 2, 3))
    assert error.max() < 12
    assert (negated > 40).all()


def test_v2_video_next_observation_is_not_materialised_for_images(tmp_path):
    write_v2_dataset(tmp_path / "ds", lengths=LENGTHS, video=True)
    src = load_lerobot(tmp_path / "ds", cache_dir=tmp_path / "cache")
    td = src.as_tensordict()
    assert ("next", "observation", "images", "front") not in td.keys(True, True)
    assert ("next", "observation", "state") in td.keys(True, True)
    assert src.next_index[5].item() == 5 and src.next_index[6].item() == 7
