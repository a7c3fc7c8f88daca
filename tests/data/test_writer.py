"""LeRobotWriter: datasets that lerobot's LeRobotDataset loads with the values written."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from tensordict import TensorDict

from manipagents.data import DatasetError, LeRobotWriter, load_lerobot
from manipagents.data.splits import make_splits
from tests.data.fixtures import CAMERA, feature_specs, synthetic_episode, write_our_dataset

LENGTHS = (6, 9, 7)


def lerobot_dataset():
    """lerobot's dataset module, for the tests that read our datasets back through it."""
    return pytest.importorskip(
        "lerobot.datasets.lerobot_dataset",
        reason="needs lerobot 0.4.x, the cross-check reference, which the [dev] extra installs on Python 3.10/3.11 only",
    )


def concat(episodes, key):
    return np.concatenate([ep[key] for ep in episodes])


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """image_mode -> (root, episodes, LeRobotDataset items)."""
    base = tmp_path_factory.mktemp("ours")
    out = {}
    for mode in ("image", "video"):
        root = base / mode
        episodes = write_our_dataset(root, lengths=LENGTHS, image_mode=mode, state=True)
        ds = lerobot_dataset().LeRobotDataset("test/ours", root=root, video_backend="pyav")
        out[mode] = (root, episodes, [ds[i] for i in range(len(ds))])
    return out


def as_uint8_hwc(chw):
    return (chw * 255).round().to(torch.uint8).permute(1, 2, 0)


def test_lerobot_returns_the_low_dim_values_written(written):
    _, episodes, items = written["image"]
    assert len(items) == sum(LENGTHS)
    rows = [(e, t) for e, n in enumerate(LENGTHS) for t in range(n)]
    for i, (item, (e, t)) in enumerate(zip(items, rows, strict=True)):
        ep = episodes[e]
        assert torch.equal(item["observation.state"], torch.from_numpy(ep["observation.state"][t]))
        assert torch.equal(item["action"], torch.from_numpy(ep["action"][t]))
        assert item["next.reward"].item() == ep["next.reward"][t, 0]
        assert item["next.done"].item() == ep["next.done"][t, 0]
        # LeRobotDataset turns every float column into float32, including float64 ones
        assert torch.equal(item["state"], torch.from_numpy(ep["state"][t]).float())
        assert (item["episode_index"].item(), item["frame_index"].item(), item["index"].item()) == (e, t, i)
        assert item["timestamp"].item() == np.float32(t / 10)
        assert item["task"] == f"task {e % 2}"


def test_lerobot_returns_png_images_exactly(written):
    _, episodes, items = written["image"]
    theirs = torch.stack([as_uint8_hwc(item[CAMERA]) for item in items]).numpy()
    assert np.array_equal(theirs, concat(episodes, CAMERA))


def test_lerobot_decodes_our_videos_as_we_do(written, tmp_path):
    root, episodes, items = written["video"]
    theirs = torch.stack([as_uint8_hwc(item[CAMERA]) for item in items])
    ours = load_lerobot(root, cache_dir=tmp_path).as_tensordict()["observation", "images", "front"]
    assert (ours.int() - theirs.int()).abs().max() <= 1
    error = (ours.float() - torch.from_numpy(concat(episodes, CAMERA)).float()).abs().mean(dim=(1, 2, 3))
    assert error.max() < 12


def test_our_reader_round_trips_exactly(written, tmp_path):
    root, episodes, _ = written["image"]
    src = load_lerobot(root, cache_dir=tmp_path)
    td = src.as_tensordict()
    assert td["state"].dtype == torch.float64
    assert np.array_equal(td["state"].numpy(), concat(episodes, "state"))
    assert np.array_equal(td["observation", "images", "front"].numpy(), concat(episodes, CAMERA))
    assert src.episode_info == [{"length": n} for n in LENGTHS]


def test_stats_json_holds_the_statistics_of_all_frames(written):
    root, episodes, _ = written["image"]
    stats = json.loads((root / "meta/stats.json").read_text())
    state = concat(episodes, "observation.state").astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["min"], state.min(0))
    np.testing.assert_allclose(stats["observation.state"]["max"], state.max(0))
    assert stats["observation.state"]["count"] == [sum(LENGTHS)]
    pixels = concat(episodes, CAMERA).reshape(-1, 3) / 255.0
    assert np.asarray(stats[CAMERA]["mean"]).shape == (3, 1, 1)
    np.testing.assert_allclose(np.asarray(stats[CAMERA]["mean"]).ravel(), pixels.mean(0), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(stats[CAMERA]["std"]).ravel(), pixels.std(0), rtol=1e-9)


def test_default_split_is_stratified_by_the_split_groups(tmp_path):
    groups = {"better": [0, 1, 2, 3, 4], "worse": [5, 6, 7, 8, 9]}
    meta = {"split_groups": ["better", "worse"], "env": {"name": "Lift"}}
    write_our_dataset(tmp_path / "ds", lengths=[3] * 10, filter_keys={**groups, "few": [0, 9]}, meta=meta)
    expected = make_splits(10, groups, seed=0)
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["splits"] == expected
    src = load_lerobot(tmp_path / "ds", cache_dir=tmp_path / "cache")
    assert src.splits == expected
    assert src.filter_keys == {**groups, "few": [0, 9]}
    assert src.meta == {**meta, "split_seed": 0}
    # LeRobotDataset tolerates the sidecar and list-valued splits
    ds = lerobot_dataset().LeRobotDataset("test/ours", root=tmp_path / "ds")
    assert ds.num_episodes == 10


def test_tensordict_episodes_are_read_at_their_nested_keys(tmp_path):
    writer = LeRobotWriter(tmp_path / "ds", fps=20, features=feature_specs())
    ep = synthetic_episode(5, seed=3)
    td = TensorDict(
        {
            "observation": {"state": torch.from_numpy(ep["observation.state"])},
            "action": torch.from_numpy(ep["action"]),
            "next": {"reward": torch.from_numpy(ep["next.reward"][:, 0]),  # [T] is accepted for shape (1,)
                     "done": torch.from_numpy(ep["next.done"])},
            "collector": {"traj_ids": torch.zeros(5)},  # not a feature: ignored
        },
        batch_size=[5],
    )
    writer.add_episode(td, task="reach")
    writer.finalize(splits={"train": [0]})
    src = load_lerobot(tmp_path / "ds", cache_dir=tmp_path / "cache")
    out = src.as_tensordict()
    assert np.array_equal(out["action"].numpy(), ep["action"])
    assert np.array_equal(out["next", "reward"].numpy(), ep["next.reward"])
    assert src.fps == 20 and src.splits == {"train": [0]}


def test_small_file_limits_spread_episodes_over_several_files(tmp_path):
    root = tmp_path / "ds"
    episodes = write_our_dataset(root, lengths=LENGTHS, image_mode="video",
                                 data_file_size_mb=1e-4, video_file_size_mb=1e-4)
    assert len(list((root / "data").glob("*/*.parquet"))) == 3
    assert len(list((root / "videos" / CAMERA).glob("*/*.mp4"))) == 3
    ds = lerobot_dataset().LeRobotDataset("test/ours", root=root, video_backend="pyav")
    theirs = torch.stack([ds[i]["observation.state"] for i in range(len(ds))]).numpy()
    assert np.array_equal(theirs, concat(episodes, "observation.state"))
    images = torch.stack([as_uint8_hwc(ds[i][CAMERA]) for i in range(len(ds))])
    ours = load_lerobot(root, cache_dir=tmp_path / "cache").as_tensordict()["observation", "images", "front"]
    assert (ours.int() - images.int()).abs().max() <= 1
    meta = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert meta["data/file_index"] == [0, 1, 2]
    assert meta[f"videos/{CAMERA}/from_timestamp"] == [0.0, 0.0, 0.0]


def test_bad_episodes_and_arguments_are_refused(tmp_path):
    writer = LeRobotWriter(tmp_path / "ds", fps=10, features=feature_specs("image"), image_mode="image")
    ep = synthetic_episode(4, seed=0, camera=CAMERA)
    missing = {k: v for k, v in ep.items() if k != "action"}
    missing["actions"] = ep["action"]
    with pytest.raises(DatasetError, match=r"'action' is missing \(did you mean 'actions'"):
        writer.add_episode(missing, task="t")
    with pytest.raises(DatasetError, match=r"'observation.state' has shape \(4, 4\); expected \[T, 3\]"):
        writer.add_episode({**ep, "observation.state": np.zeros((4, 4), np.float32)}, task="t")
    with pytest.raises(DatasetError, match="must be uint8"):
        writer.add_episode({**ep, CAMERA: ep[CAMERA].astype(np.float32)}, task="t")
    with pytest.raises(DatasetError, match="same positive number of frames"):
        writer.add_episode({**ep, "action": ep["action"][:3]}, task="t")
    writer.abort()
    assert not (tmp_path / "ds").exists()
    with pytest.raises(ValueError, match="written by the writer itself"):
        LeRobotWriter(tmp_path / "x", fps=10, features={"timestamp": {"dtype": "float32", "shape": (1,)}})
    with pytest.raises(ValueError, match="not an encoder"):
        LeRobotWriter(tmp_path / "x", fps=10, features=feature_specs("video"), video_codec="no-such-codec")
    write_our_dataset(tmp_path / "done", lengths=[3])
    with pytest.raises(FileExistsError, match="overwrite=True"):
        LeRobotWriter(tmp_path / "done", fps=10, features=feature_specs())
