"""Reading v3.0 datasets written by lerobot's own writer, checked against LeRobotDataset."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

lerobot_dataset = pytest.importorskip(
    "lerobot.datasets.lerobot_dataset",
    reason="needs lerobot 0.4.x, the cross-check reference, which the [dev] extra installs on Python 3.10/3.11 only",
)  # the fixtures are written by lerobot itself

import manipagents.data.cache as cache_module  # noqa: E402
from manipagents.data import load_lerobot  # noqa: E402
from manipagents.data.splits import make_splits  # noqa: E402
from tests.data.fixtures import CAMERA, edit_json, rewrite_parquet, task_of, write_lerobot_dataset  # noqa: E402

LENGTHS = (6, 9, 7)
KINDS = {
    "lowdim": {},
    "image": {"camera_dtype": "image"},
    "h264": {"camera_dtype": "video"},
    "av1": {"camera_dtype": "video", "vcodec": "libsvtav1"},
}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """name -> (root, episodes written, LeRobotDataset items of every frame)."""
    base = tmp_path_factory.mktemp("lerobot_v3")
    out = {}
    for name, kwargs in KINDS.items():
        root = base / name
        episodes = write_lerobot_dataset(root, lengths=LENGTHS, **kwargs)
        ds = lerobot_dataset.LeRobotDataset("test/fixture", root=root, video_backend="pyav")
        out[name] = (root, episodes, [ds[i] for i in range(len(ds))])
    return out


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def as_uint8_hwc(chw: torch.Tensor) -> torch.Tensor:
    return (chw * 255).round().to(torch.uint8).permute(1, 2, 0)


def test_low_dim_values_match_lerobot(written, cache_dir):
    root, _, items = written["lowdim"]
    td = load_lerobot(root, cache_dir=cache_dir).as_tensordict()
    assert td.batch_size == (sum(LENGTHS),)
    for i, item in enumerate(items):
        assert torch.equal(td["observation", "state"][i], item["observation.state"])
        assert torch.equal(td["action"][i], item["action"])
        assert td["next", "reward"][i].item() == item["next.reward"].item()
        assert td["timestamp"][i].item() == item["timestamp"].item()
        for key, name in (("frame_index", "frame_index"), ("index", "index"),
                          ("task_index", "task_index"), ("episode", "episode_index")):
            assert td[key][i].item() == item[name].item()
    assert td["next", "reward"].shape == (sum(LENGTHS), 1)
    assert td["frame_index"].shape == (sum(LENGTHS),)


def test_png_images_match_lerobot_exactly(written, cache_dir):
    root, episodes, items = written["image"]
    images = load_lerobot(root, cache_dir=cache_dir).as_tensordict()["observation", "images", "front"]
    assert images.dtype == torch.uint8 and images.shape[1:] == (32, 32, 3)
    for i, item in enumerate(items):
        assert torch.equal(images[i], as_uint8_hwc(item[CAMERA]))
    assert np.array_equal(images.numpy(), np.concatenate([ep[CAMERA] for ep in episodes]))


@pytest.mark.parametrize("kind", ["h264", "av1"])
def test_video_frames_match_lerobot_decoding(written, cache_dir, kind):
    root, episodes, items = written[kind]
    images = load_lerobot(root, cache_dir=cache_dir).as_tensordict()["observation", "images", "front"]
    theirs = torch.stack([as_uint8_hwc(item[CAMERA]) for item in items])
    assert (images.int() - theirs.int()).abs().max() <= 1
    original = torch.from_numpy(np.concatenate([ep[CAMERA] for ep in episodes]))
    error = (images.float() - original.float()).abs().mean(dim=(1, 2, 3))
    assert error.max() < 12  # lossy codec, but every row holds its own frame
    # a frame is much closer to its own original than to its neighbour's
    shifted = (images[1:].float() - original[:-1].float()).abs().mean(dim=(1, 2, 3))
    assert (error[1:] < shifted).float().mean() > 0.9


def test_next_observation_dones_and_episode_starts(written, cache_dir):
    root, episodes, _ = written["lowdim"]
    src = load_lerobot(root, cache_dir=cache_dir)
    td = src.as_tensordict()
    state = np.concatenate([ep["observation.state"] for ep in episodes])
    ends = np.cumsum(LENGTHS) - 1
    starts = ends - np.array(LENGTHS) + 1
    expected_next = np.array([r if r in ends else r + 1 for r in range(len(state))])
    assert np.array_equal(td["next", "observation", "state"].numpy(), state[expected_next])
    assert np.array_equal(src.next_index.numpy(), expected_next)
    last = np.zeros(len(state), bool)
    last[ends] = True
    assert np.array_equal(td["next", "done"].numpy()[:, 0], last)
    # the data's next.done (True at the last frames) is a termination, not a timeout
    assert np.array_equal(td["next", "terminated"].numpy()[:, 0], last)
    assert not td["next", "truncated"].any()
    first = np.zeros(len(state), bool)
    first[starts] = True
    assert np.array_equal(td["is_init"].numpy()[:, 0], first)
    assert td["is_init"].shape == (len(state), 1)


def test_metadata_stats_episodes_and_computed_split(written, cache_dir):
    root, episodes, _ = written["image"]
    src = load_lerobot(root, cache_dir=cache_dir)
    assert (src.codebase_version, src.fps, src.num_episodes, src.num_frames) == ("v3.0", 10, 3, sum(LENGTHS))
    assert src.tasks == {0: task_of(0), 1: task_of(1)}
    assert src.features[CAMERA].shape == (32, 32, 3) and src.features[CAMERA].dtype == "image"
    assert src.features["observation.state"].names == ["x", "y", "z"]
    assert src.features["episode_index"].key == "episode"
    stats = json.loads((root / "meta/stats.json").read_text())
    for name in ("observation.state", "action", CAMERA):
        for stat in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(src.stats[name][stat], np.asarray(stats[name][stat]))
    assert src.stats[CAMERA]["mean"].shape == (3, 1, 1)
    assert src.episode_lengths.tolist() == list(LENGTHS)
    assert src.episode_starts.tolist() == [0, 6, 15]
    assert src.episode_ids == [0, 1, 2]
    ep = src.episode(1)
    assert np.array_equal(ep["observation", "state"].numpy(), episodes[1]["observation.state"])
    assert src.splits == make_splits(3, None, seed=0)
    assert src.meta == {"split_seed": 0}
    assert src.filter_keys == {} and src.episode_info == [{}, {}, {}]


def test_info_json_splits_are_used_when_they_say_more_than_train(written, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(written["lowdim"][0], root)
    edit_json(root / "meta/info.json", lambda info: info.update(splits={"train": "0:2", "valid": "2:3"}))
    src = load_lerobot(root, cache_dir=tmp_path / "cache")
    assert src.splits == {"train": [0, 1], "valid": [2]}
    assert "split_seed" not in src.meta


class _NoConversion(Exception):
    pass


def _forbid_conversion(monkeypatch):
    def refuse(*args, **kwargs):
        raise _NoConversion

    monkeypatch.setattr(cache_module._Converter, "run", refuse)


def test_second_open_maps_the_cache_without_decoding(written, tmp_path, monkeypatch):
    root = written["h264"][0]
    first = load_lerobot(root, cache_dir=tmp_path).as_tensordict()
    _forbid_conversion(monkeypatch)
    second = load_lerobot(root, cache_dir=tmp_path).as_tensordict()
    assert torch.equal(first["observation", "images", "front"], second["observation", "images", "front"])
    assert isinstance(second["observation", "images", "front"], cache_module.MemoryMappedTensor)
    with pytest.raises(_NoConversion):
        load_lerobot(root, cache_dir=tmp_path, rebuild=True)


def test_changed_dataset_is_converted_again(written, tmp_path, monkeypatch):
    root = tmp_path / "ds"
    shutil.copytree(written["lowdim"][0], root)
    before = load_lerobot(root, cache_dir=tmp_path / "cache").as_tensordict()["action"].clone()
    data = root / "data/chunk-000/file-000.parquet"

    def negate_action(table):
        import pyarrow as pa
        import pyarrow.compute as pc

        flat = pc.negate(table.column("action").combine_chunks().flatten())
        col = pa.FixedSizeListArray.from_arrays(flat, 2)
        return table.set_column(table.schema.get_field_index("action"), "action", col)

    rewrite_parquet(data, negate_action)
    with monkeypatch.context() as m:
        _forbid_conversion(m)
        with pytest.raises(_NoConversion):
            load_lerobot(root, cache_dir=tmp_path / "cache")
    after = load_lerobot(root, cache_dir=tmp_path / "cache").as_tensordict()["action"]
    assert torch.equal(after, -before)
