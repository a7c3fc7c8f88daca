"""robomimic hdf5 → LeRobot v3.0, on hand-built hdf5 files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from manipagents.data import DatasetError, convert_robomimic, load_lerobot
from tests.data.fixtures import write_robomimic_hdf5

LENGTHS = (5, 7, 6, 4)


def concat(demos, key):
    return np.concatenate([d[key] for d in demos])


@pytest.mark.parametrize("image_mode", ["image", "video"])
def test_conversion_keeps_values_masks_and_env_metadata(tmp_path, image_mode):
    demos = write_robomimic_hdf5(tmp_path / "lift.hdf5", lengths=LENGTHS)
    out = convert_robomimic(tmp_path / "lift.hdf5", tmp_path / "lift", image_mode=image_mode)
    assert out == tmp_path / "lift"
    src = load_lerobot(out, cache_dir=tmp_path / "cache")
    td = src.as_tensordict()
    assert (src.fps, src.robot_type, src.num_episodes, src.tasks) == (20, "Panda", 4, {0: "Lift"})
    np.testing.assert_array_equal(td["observation", "robot0_eef_pos"].numpy(),
                                  concat(demos, "obs/robot0_eef_pos").astype(np.float32))
    np.testing.assert_array_equal(td["observation", "object"].numpy(), concat(demos, "obs/object").astype(np.float32))
    np.testing.assert_array_equal(td["action"].numpy(), concat(demos, "actions").astype(np.float32))
    np.testing.assert_array_equal(td["state"].numpy(), concat(demos, "states"))  # float64 kept exactly
    np.testing.assert_array_equal(td["next", "reward"].numpy()[:, 0], concat(demos, "rewards").astype(np.float32))
    np.testing.assert_array_equal(td["next", "terminated"].numpy()[:, 0], concat(demos, "dones").astype(bool))
    images = td["observation", "images", "agentview"].numpy()
    original = concat(demos, "obs/agentview_image")
    if image_mode == "image":
        np.testing.assert_array_equal(images, original)
    else:
        assert np.abs(images.astype(float) - original).mean() < 12
    # the train/valid masks are the splits, every other mask a filter key
    assert src.splits == {"train": [1, 2, 3], "valid": [0]}
    assert src.filter_keys == {"better": [0, 2]}
    assert src.meta["env_args"]["env_name"] == "Lift"
    assert src.meta["source"] == "robomimic"
    assert [i["demo"] for i in src.episode_info] == ["demo_0", "demo_1", "demo_2", "demo_3"]


def test_demos_are_ordered_by_number(tmp_path):
    demos = write_robomimic_hdf5(tmp_path / "d.hdf5", lengths=[3] * 11, image=False)
    src = load_lerobot(convert_robomimic(tmp_path / "d.hdf5", tmp_path / "out"), cache_dir=tmp_path / "c")
    assert [i["demo"] for i in src.episode_info][:3] == ["demo_0", "demo_1", "demo_2"]
    assert src.episode_info[10] == {"demo": "demo_10"}
    np.testing.assert_array_equal(src.episode(10)["state"].numpy(), demos[10]["states"])


def test_malformed_files_name_the_demo_and_key(tmp_path):
    path = tmp_path / "bad.hdf5"
    write_robomimic_hdf5(path, lengths=LENGTHS, image=False)
    with h5py.File(path, "a") as f:
        del f["data/demo_2/obs/object"]
    with pytest.raises(DatasetError, match=r"data/demo_2 has no 'obs/object'"):
        convert_robomimic(path, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    write_robomimic_hdf5(path, lengths=LENGTHS, image=False)
    with h5py.File(path, "a") as f:
        del f["mask/better"]
        f["mask"].create_dataset("better", data=np.array([b"demo_0", b"demo_99"]))
    with pytest.raises(DatasetError, match=r"mask/better names demos \['demo_99'\]"):
        convert_robomimic(path, tmp_path / "out")
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("mask")
    with pytest.raises(DatasetError, match="no 'data' group"):
        convert_robomimic(tmp_path / "empty.hdf5", tmp_path / "out")
