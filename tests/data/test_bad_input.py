"""Malformed datasets raise DatasetError naming the file, key or episode at fault."""

from __future__ import annotations

import logging
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from manipagents.data import DatasetError, load_lerobot
from tests.data.fixtures import (
    CAMERA,
    edit_json,
    feature_specs,
    rewrite_parquet,
    synthetic_episode,
    write_our_dataset,
    write_v2_dataset,
)

LENGTHS = (6, 9, 7)
V3_DATA = "data/chunk-000/file-000.parquet"
V3_EPISODES = "meta/episodes/chunk-000/file-000.parquet"


@pytest.fixture
def v3(tmp_path):
    write_our_dataset(tmp_path / "v3", lengths=LENGTHS, checksums=False)
    return tmp_path / "v3"


@pytest.fixture
def v2(tmp_path):
    write_v2_dataset(tmp_path / "v2", lengths=LENGTHS)
    return tmp_path / "v2"


def open_(root, **kwargs):
    return load_lerobot(root, cache_dir=root.parent / "cache", **kwargs)


def replace_column(name, values):
    def transform(table):
        return table.set_column(table.schema.get_field_index(name), name, values(table.column(name)))

    return transform


def test_missing_dataset_or_info_json(tmp_path, v3):
    with pytest.raises(DatasetError, match=r"nowhere/meta/info.json: folder does not exist"):
        open_(tmp_path / "nowhere")
    (v3 / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match=r"meta/info.json: file is missing; expected a LeRobot dataset"):
        open_(v3)


def test_invalid_info_json(v3):
    (v3 / "meta/info.json").write_text('{"codebase_version": "v3.0", "fps": ')
    with pytest.raises(DatasetError, match=r"info.json: cannot read the JSON file \(JSONDecodeError"):
        open_(v3)
    (v3 / "meta/info.json").write_text('{"codebase_version": "v3.0", "fps": 10}')
    with pytest.raises(DatasetError, match=r"info.json: missing required field\(s\) "
                                           r"\['features', 'total_episodes', 'total_frames'\]"):
        open_(v3)


def test_unsupported_codebase_version(v3):
    edit_json(v3 / "meta/info.json", lambda info: info.update(codebase_version="v1.6"))
    with pytest.raises(DatasetError, match=r"codebase_version 'v1.6' is not supported; this reader supports "
                                           r"v3.0, v2.1, v2.0"):
        open_(v3)


def test_declared_feature_missing_from_the_data(v3):
    def add(info):
        info["features"]["observation.velocity"] = {"dtype": "float32", "shape": [3], "names": None}

    edit_json(v3 / "meta/info.json", add)
    with pytest.raises(DatasetError, match=r"file-000.parquet: feature 'observation.velocity' is declared in "
                                           r"meta/info.json but has no column.*did you mean 'observation.state'"):
        open_(v3)


def test_declared_dtype_differs_from_the_data(v3):
    edit_json(v3 / "meta/info.json", lambda info: info["features"]["action"].update(dtype="float64"))
    with pytest.raises(DatasetError, match=r"feature 'action' is declared as float64 of shape \(2,\) in "
                                           r"meta/info.json but its column has type "
                                           r"fixed_size_list<element: float>\[2\]"):
        open_(v3)


@pytest.mark.parametrize("fmt", ["v3", "v2"])
def test_declared_shape_differs_from_the_data(fmt, request):
    root = request.getfixturevalue(fmt)
    edit_json(root / "meta/info.json", lambda info: info["features"]["observation.state"].update(shape=[4]))
    with pytest.raises(DatasetError, match=r"'observation.state' is declared with shape \(4,\) .* a row holds "
                                           r"3 values where 4 were expected"):
        open_(root)


def test_missing_parquet_files(v3, v2):
    (v3 / V3_DATA).unlink()
    with pytest.raises(DatasetError, match=r"file-000.parquet: data file of episode\(s\) \[0, 1, 2\] is missing"):
        open_(v3)
    (v2 / "data/chunk-000/episode_000001.parquet").unlink()
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: data file of episode 1 is missing"):
        open_(v2)


def test_missing_video_files(tmp_path):
    write_our_dataset(tmp_path / "v3", lengths=LENGTHS, image_mode="video", checksums=False)
    write_v2_dataset(tmp_path / "v2", lengths=LENGTHS, video=True)
    (tmp_path / "v3/videos" / CAMERA / "chunk-000/file-000.mp4").unlink()
    with pytest.raises(DatasetError, match=rf"file-000.mp4: video file of '{CAMERA}' for episode\(s\) \[0, 1, 2\]"):
        open_(tmp_path / "v3")
    (tmp_path / "v2/videos/chunk-000" / CAMERA / "episode_000002.mp4").unlink()
    with pytest.raises(DatasetError, match=rf"episode_000002.mp4: video file of '{CAMERA}' for episode 2 "
                                           r"is missing"):
        open_(tmp_path / "v2")


def test_total_frames_disagrees_with_the_episodes(v3, v2):
    for root in (v3, v2):
        edit_json(root / "meta/info.json", lambda info: info.update(total_frames=23))
        with pytest.raises(DatasetError, match=r"episode lengths add up to 22 frames but meta/info.json says "
                                               r"total_frames=23"):
            open_(root)


def test_episode_length_disagrees_with_the_data_file(v2):
    lines = (v2 / "meta/episodes.jsonl").read_text().replace('"length": 9', '"length": 8')
    (v2 / "meta/episodes.jsonl").write_text(lines)
    edit_json(v2 / "meta/info.json", lambda info: info.update(total_frames=21))
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: holds 9 rows but the episode metadata gives "
                                           r"8 frames to its episode\(s\) \[1\]"):
        open_(v2)


def test_per_episode_lengths_disagree_with_the_rows_of_a_shared_file(v3):
    # swap the lengths of episodes 0 and 1: the file still has 22 rows, but row 6 now
    # belongs to episode 0 according to the metadata while the data says episode 1
    def swap(table):
        for name, values in (("length", [9, 6, 7]), ("dataset_from_index", [0, 9, 15]),
                             ("dataset_to_index", [9, 15, 22])):
            table = table.set_column(table.schema.get_field_index(name), name, pa.array(values, pa.int64()))
        return table

    rewrite_parquet(v3 / V3_EPISODES, swap)
    with pytest.raises(DatasetError, match=r"row 6 of episode 0's 9 frames .* has episode_index 1: the per-episode "
                                           r"lengths disagree with the data"):
        open_(v3)


def test_episode_metadata_length_disagrees_with_its_index_range(v3):
    rewrite_parquet(v3 / V3_EPISODES, replace_column("length", lambda c: pa.array([6, 8, 7], pa.int64())))
    with pytest.raises(DatasetError, match=r"episode 1 has length 8 but its rows "
                                           r"dataset_from_index..dataset_to_index span 9"):
        open_(v3)


def test_non_contiguous_frame_index(v2):
    frame = np.arange(9)
    frame[4:] += 1
    rewrite_parquet(v2 / "data/chunk-000/episode_000001.parquet",
                    replace_column("frame_index", lambda c: pa.array(frame)))
    with pytest.raises(DatasetError, match=r"frame_index of episode 1 is not contiguous: "
                                           r"expected 4 at its row 4, found 5"):
        open_(v2)


def test_video_frame_farther_than_the_tolerance(tmp_path):
    root = tmp_path / "ds"
    write_v2_dataset(root, lengths=LENGTHS, video=True)
    rewrite_parquet(root / "data/chunk-000/episode_000000.parquet",
                    replace_column("timestamp", lambda c: pc.add(c, pa.scalar(0.03, pa.float32()))))
    with pytest.raises(DatasetError, match=r"episode_000000.mp4: no video frame within 0.0001 s of timestamp 0.030000 "
                                           rf"\('{CAMERA}', episode 0, frame 0\)"):
        open_(root)


def test_video_size_differs_from_info_json(tmp_path):
    root = tmp_path / "ds"
    write_v2_dataset(root, lengths=LENGTHS, video=True)
    edit_json(root / "meta/info.json", lambda info: info["features"][CAMERA].update(shape=[16, 16, 3]))
    with pytest.raises(DatasetError, match=r"video frames have shape \(32, 32, 3\) \(H, W, C\); "
                                           r"meta/info.json declares \(16, 16, 3\)"):
        open_(root)


def test_undecodable_png(tmp_path):
    root = tmp_path / "ds"
    write_our_dataset(root, lengths=LENGTHS, image_mode="image", checksums=False)

    def garble(column):
        column = column.combine_chunks()
        blobs = column.field("bytes").to_pylist()
        blobs[7] = b"not a png"
        return pa.StructArray.from_arrays([pa.array(blobs, pa.binary()), column.field("path")], names=["bytes", "path"])

    rewrite_parquet(root / V3_DATA, replace_column(CAMERA, garble))
    with pytest.raises(DatasetError, match=rf"episode 1, frame 1: cannot read image '{CAMERA}'"):
        open_(root)


def write_with_nan(root, *, key="action", episode=1, value=np.nan):
    from manipagents.data import LeRobotWriter

    writer = LeRobotWriter(root, fps=10, features=feature_specs())
    episodes = []
    for e, n in enumerate(LENGTHS):
        ep = synthetic_episode(n, seed=e)
        if e == episode:
            ep[key][2, 0] = value
        writer.add_episode(ep, task="t", info={"id": e})
        episodes.append(ep)
    writer.finalize(splits={"train": [0, 1], "valid": [2]}, filter_keys={"odd": [1], "ends": [0, 2]})
    return episodes


@pytest.mark.parametrize(("key", "value"), [("action", np.nan), ("observation.state", -np.inf)])
def test_nan_or_inf_raises_by_default(tmp_path, key, value):
    write_with_nan(tmp_path / "ds", key=key, value=value)
    with pytest.raises(DatasetError, match=rf"1 episode\(s\) hold NaN or inf values \(episode 1: NaN or inf in "
                                           rf"'{key}' \(episode 1, frame 2\)\); pass on_invalid='drop'"):
        open_(tmp_path / "ds")


def test_on_invalid_drop_leaves_out_and_logs_the_episodes(tmp_path, caplog):
    episodes = write_with_nan(tmp_path / "ds")
    with caplog.at_level(logging.WARNING):
        src = open_(tmp_path / "ds", on_invalid="drop")
    assert "dropping 1 episode(s)" in caplog.text and "episode 1: NaN or inf in 'action'" in caplog.text
    assert src.num_episodes == 2 and src.episode_ids == [0, 2] and src.dropped_episodes == [1]
    assert src.episode_lengths.tolist() == [6, 7] and src.num_frames == 13
    td = src.as_tensordict()
    np.testing.assert_array_equal(td["action"].numpy(), np.concatenate([episodes[0]["action"], episodes[2]["action"]]))
    assert td["next", "done"][:, 0].nonzero().flatten().tolist() == [5, 12]
    assert src.next_index[5].item() == 5 and src.next_index[6].item() == 7
    # positions now count the kept episodes
    assert src.splits == {"train": [0], "valid": [1]}
    assert src.filter_keys == {"odd": [], "ends": [0, 1]}
    assert src.episode_info == [{"id": 0}, {"id": 2}]
    with pytest.raises(DatasetError, match="NaN or inf"):  # the cached conversion still refuses by default
        open_(tmp_path / "ds")


def test_bad_options(v3):
    with pytest.raises(ValueError, match="on_invalid must be 'error' or 'drop'"):
        open_(v3, on_invalid="skip")
    with pytest.raises(ValueError, match="video_backend must be 'pyav'"):
        open_(v3, video_backend="torchcodec")


def test_importing_the_data_package_does_not_import_lerobot():
    code = "import manipagents.data, sys; assert 'lerobot' not in sys.modules, 'lerobot imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_corrupt_parquet_file(v3):
    (v3 / V3_DATA).write_bytes(b"PAR1 not really parquet")
    with pytest.raises(DatasetError, match=r"file-000.parquet: cannot read the parquet data "
                                           r"\(ArrowInvalid: Parquet magic bytes"):
        open_(v3)
