"""Damaged dataset files: a `DatasetError` naming the file, or exactly the values written.

Property tests damage one file of a valid dataset at random (flip a bit, overwrite
bytes, truncate, or give an `info.json` field a value of another type). With the
writer's `meta/checksums.json` the load either raises `DatasetError` naming the damaged
file or returns the original values; without it (as other writers leave datasets) no
exception but `DatasetError` may escape. The regression tests reproduce each failure
users met with real damaged files.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from manipagents.data import DatasetError, load_lerobot, write_checksums
from manipagents.data.checksums import CHECKSUMS_PATH, dataset_files
from manipagents.data.sidecar import SIDECAR_PATH
from tests.data.fixtures import CAMERA, edit_json, write_our_dataset, write_v2_dataset

LENGTHS = (6, 9, 7)
V3_DATA = "data/chunk-000/file-000.parquet"
V2_DATA = "data/chunk-000/episode_000001.parquet"
WRITERS = {
    "v2.1": lambda root, checksums: write_v2_dataset(root, lengths=LENGTHS, checksums=checksums),
    "v2.1-video": lambda root, checksums: write_v2_dataset(root, lengths=LENGTHS, video=True, checksums=checksums),
    "v3.0": lambda root, checksums: write_our_dataset(root, lengths=LENGTHS, checksums=checksums),
    "v3.0-video": lambda root, checksums: write_our_dataset(
        root, lengths=LENGTHS, image_mode="video", checksums=checksums),
    "v3.0-png": lambda root, checksums: write_our_dataset(
        root, lengths=LENGTHS, image_mode="image", checksums=checksums),
}
# info.json fields given values of other types (feature fields on a feature every dataset has)
INFO_FIELDS = ("codebase_version", "fps", "features", "total_episodes", "total_frames", "chunks_size",
               "data_path", "video_path", "robot_type", "splits", "features.action",
               "features.action.dtype", "features.action.shape", "features.action.names")
JSON_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-2, 2000), st.floats(allow_nan=False, width=32),
    st.text(max_size=6), st.lists(st.integers(-1, 3), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)
PROPERTY = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


def at(path: Path) -> str:
    """A regex matching `path` literally."""
    return re.escape(str(path))


def load(root: Path):
    return load_lerobot(root, cache_dir=root.parent / "cache")


def snapshot(src) -> dict:
    """Everything a load returns: frame values, episode layout and metadata."""
    return {
        "data": {str(k): v.numpy().copy() for k, v in src.as_tensordict().items(True, True)},
        "stats": {f: {k: np.asarray(v) for k, v in s.items()} for f, s in src.stats.items()},
        "meta": dict(
            fps=src.fps, robot_type=src.robot_type, version=src.codebase_version, tasks=src.tasks,
            ids=src.episode_ids, lengths=src.episode_lengths.tolist(), splits=src.splits,
            filter_keys=src.filter_keys, episode_info=src.episode_info, extras=src.meta,
            features={n: f.to_json() for n, f in src.features.items()},
        ),
    }


def assert_same(loaded: dict, original: dict) -> None:
    assert loaded["meta"] == original["meta"]
    assert loaded["data"].keys() == original["data"].keys()
    for key, value in original["data"].items():
        np.testing.assert_array_equal(loaded["data"][key], value, err_msg=key)
    assert loaded["stats"].keys() == original["stats"].keys()
    for name, stats in original["stats"].items():
        assert loaded["stats"][name].keys() == stats.keys()
        for k, v in stats.items():
            np.testing.assert_array_equal(loaded["stats"][name][k], v, err_msg=f"{name}/{k}")


@pytest.fixture(scope="module")
def originals(tmp_path_factory) -> dict:
    """Each kind of dataset, with and without checksums, and what it loads to."""
    out = {}
    for kind, write in WRITERS.items():
        for checksums in (True, False):
            root = tmp_path_factory.mktemp("original") / kind
            write(root, checksums)
            out[kind, checksums] = (root, snapshot(load(root)))
    return out


@st.composite
def damages(draw, root: Path) -> tuple[str, str, object]:
    """One damage to one file of `root`: (relative path, operation, argument)."""
    files = [p.relative_to(root).as_posix() for p in dataset_files(root)]
    rel = draw(st.sampled_from(files))
    size = (root / rel).stat().st_size
    ops = ["flip", "overwrite", "truncate"] + (["retype"] * 2 if rel == "meta/info.json" else [])
    op = draw(st.sampled_from(ops))
    if op == "flip":
        return rel, op, (draw(st.integers(0, size - 1)), draw(st.integers(0, 7)))
    if op == "overwrite":
        return rel, op, (draw(st.integers(0, size - 1)), draw(st.binary(min_size=1, max_size=8)))
    if op == "truncate":
        return rel, op, draw(st.integers(0, size - 1))
    return rel, op, (draw(st.sampled_from(INFO_FIELDS)), draw(JSON_VALUES))


def apply(root: Path, damage: tuple[str, str, object]) -> None:
    rel, op, arg = damage
    path = root / rel
    data = bytearray(path.read_bytes())
    if op == "flip":
        at, bit = arg
        data[at] ^= 1 << bit
    elif op == "overwrite":
        at, payload = arg
        data[at:at + len(payload)] = payload
    elif op == "truncate":
        del data[arg:]
    else:
        field, value = arg
        info = json.loads(data)
        *parents, last = field.split(".", 2) if field.startswith("features.") else [field]
        target = info
        for p in parents:
            target = target[p]
        target[last] = value
        data = bytearray(json.dumps(info).encode())
    path.write_bytes(bytes(data))


def damaged_copy(root: Path, data) -> tuple[Path, tuple]:
    work = Path(tempfile.mkdtemp(prefix="damaged-")) / root.name
    shutil.copytree(root, work)
    damage = data.draw(damages(root), label="damage")
    apply(work, damage)
    return work, damage


@pytest.mark.parametrize("kind", WRITERS)
@PROPERTY
@given(data=st.data())
def test_with_checksums_a_damaged_file_is_named_or_the_values_are_the_original(originals, kind, data):
    root, original = originals[kind, True]
    work, (rel, _, _) = damaged_copy(root, data)
    try:
        try:
            loaded = snapshot(load(work))
        except DatasetError as err:
            assert str(work / rel) in str(err)
        else:
            assert_same(loaded, original)
    finally:
        shutil.rmtree(work.parent)


@pytest.mark.parametrize("kind", WRITERS)
@PROPERTY
@given(data=st.data())
def test_without_checksums_only_dataset_errors_escape(originals, kind, data):
    root, _ = originals[kind, False]
    work, _ = damaged_copy(root, data)
    try:
        try:
            load(work)
        except DatasetError as err:
            assert str(work) in str(err)
    finally:
        shutil.rmtree(work.parent)


# ------------------------------------------------------------------ regressions


@pytest.fixture
def v3(tmp_path):
    write_our_dataset(tmp_path / "v3", lengths=LENGTHS, checksums=False)
    return tmp_path / "v3"


@pytest.fixture
def v2(tmp_path):
    write_v2_dataset(tmp_path / "v2", lengths=LENGTHS)
    return tmp_path / "v2"


def damage_first_column_until(path: Path, raises) -> BaseException | pa.Table:
    """Overwrite bytes of the first column chunk of `path`, offset by offset, until
    `raises(read)` says pyarrow's full read fails as wanted (the footer still opens); return that read."""
    original = path.read_bytes()
    chunk = pq.ParquetFile(path).metadata.row_group(0).column(0)
    start = chunk.dictionary_page_offset or chunk.data_page_offset
    for at in range(start, start + chunk.total_compressed_size):
        for payload in (b"\xff\xff\xff\xff", b"\x00", b"\xff", b"\x01"):
            data = bytearray(original)
            data[at:at + len(payload)] = payload
            path.write_bytes(bytes(data))
            try:
                table = pq.read_table(path)
            except Exception as err:  # any failure is a candidate
                table = err
            if raises(table):
                pq.ParquetFile(path)  # the damage shows only when the pages are read
                return table
    raise AssertionError(f"no damage of {path}'s first column chunk gives the wanted failure")


@pytest.mark.parametrize("message", ["Corrupt snappy compressed data", "Received invalid number of bytes",
                                     "Couldn't deserialize thrift"])
def test_parquet_page_that_fails_to_decode(v3, message):
    # Which decode errors a one-byte-site damage can raise depends on pyarrow's build and the
    # CPU's decompression path: where none raises `message` (seen on an AVX2 machine for
    # "Received invalid number of bytes"), the first damage that raises any OSError stands in.
    try:
        error = damage_first_column_until(v3 / V3_DATA, lambda r: isinstance(r, OSError) and message in str(r))
    except AssertionError:
        error = damage_first_column_until(v3 / V3_DATA, lambda r: isinstance(r, OSError))
    with pytest.raises(DatasetError, match=rf"{at(v3 / V3_DATA)}: cannot read the parquet data "
                                           rf"\(OSError: {re.escape(str(error).splitlines()[0])}"):
        load(v3)


def changes_a_value(original: pa.Table):
    """Whether a read gives other, finite values than `original` (its first column is a vector)."""
    def changed(result) -> bool:
        if not isinstance(result, pa.Table) or result.equals(original):
            return False
        return bool(np.isfinite(result.column(0).combine_chunks().flatten().to_numpy()).all())

    return changed


def test_a_value_page_flip_decodes_silently_so_checksums_name_the_file(tmp_path):
    ours = tmp_path / "ours"
    write_our_dataset(ours, lengths=LENGTHS)
    original = snapshot(load(ours))
    damage_first_column_until(ours / V3_DATA, changes_a_value(pq.read_table(ours / V3_DATA)))
    with pytest.raises(DatasetError, match=rf"{at(ours / V3_DATA)}: its SHA-256 differs from the one recorded in "
                                           rf"{at(ours / CHECKSUMS_PATH)}"):
        load(ours)
    # the control: the same damage without recorded checksums loads other values
    (ours / CHECKSUMS_PATH).unlink()
    loaded = snapshot(load(ours))
    assert not np.array_equal(loaded["data"]["('observation', 'state')"], original["data"]["('observation', 'state')"])


def test_parquet_page_checksums_are_verified_when_a_file_has_them(v3):
    path = v3 / V3_DATA
    pq.write_table(pq.read_table(path), path, write_page_checksum=True, compression="snappy")
    damage_first_column_until(path, changes_a_value(pq.read_table(path)))  # a plain read does not check
    with pytest.raises(DatasetError, match=rf"{at(path)}: cannot read the parquet data \(OSError: could not "
                                           r"verify page integrity, CRC checksum verification failed"):
        load(v3)


def test_non_utf8_byte_in_tasks_jsonl(v2):
    path = v2 / "meta/tasks.jsonl"
    path.write_bytes(path.read_bytes().replace(b"task 1", b"task \xff"))
    with pytest.raises(DatasetError, match=rf"{at(path)}: cannot read the JSON-lines file \(UnicodeDecodeError: "
                                           r"'utf-8' codec can't decode byte 0xff"):
        load(v2)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("data_path", 7, r"field 'data_path' is 7 \(int\); expected a non-empty string or null"),
    ("video_path", 7, r"field 'video_path' is 7 \(int\); expected a non-empty string or null"),
    ("chunks_size", "1000", r"field 'chunks_size' is '1000' \(str\); expected a positive integer"),
    ("fps", 10.5, r"field 'fps' is 10.5 \(float\); expected a positive integer"),
    ("total_frames", None, r"field 'total_frames' is None \(NoneType\); expected a non-negative integer"),
    ("features", [], r"field 'features' is \[\] \(list\); expected a non-empty object"),
    ("data_path", "data/{episode_idx}.parquet",
     r"field 'data_path' is 'data/\{episode_idx\}.parquet'; expected a path template using only the "
     r"placeholders \{episode_chunk\}, \{episode_index\} \(KeyError: 'episode_idx'\)"),
])
def test_info_json_field_of_the_wrong_type(v2, field, value, message):
    edit_json(v2 / "meta/info.json", lambda info: info.update({field: value}))
    with pytest.raises(DatasetError, match=rf"{at(v2 / 'meta/info.json')}: {message}"):
        load(v2)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("action", "float32", r"field 'features.action' is 'float32' \(str\); expected a JSON object"),
    ("action.shape", [2.0], r"field 'features.action.shape' is \[2.0\] \(list\); expected a list of "
                            r"non-negative integers"),
    ("action.shape", "2", r"field 'features.action.shape' is '2' \(str\)"),
    ("action.dtype", 32, r"field 'features.action.dtype' is 32 \(int\); expected a non-empty string"),
    ("action.names", "xy", r"field 'features.action.names' is 'xy' \(str\); expected null, a list or an object"),
])
def test_feature_entry_of_the_wrong_type(v3, field, value, message):
    def edit(info):
        *parent, last = field.split(".")
        target = info["features"]
        for p in parent:
            target = target[p]
        target[last] = value

    edit_json(v3 / "meta/info.json", edit)
    with pytest.raises(DatasetError, match=rf"{at(v3 / 'meta/info.json')}: {message}"):
        load(v3)


def test_damaged_mp4_metadata(tmp_path):
    root = tmp_path / "ds"
    write_v2_dataset(root, lengths=LENGTHS, video=True)
    path = root / f"videos/chunk-000/{CAMERA}/episode_000001.mp4"
    data = bytearray(path.read_bytes())
    data[data.index(b"Lavf")] |= 0x80  # the muxer's name in the metadata is no longer UTF-8
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=rf"{at(path)}: cannot read the video \(UnicodeDecodeError"):
        load(root)


# ------------------------------------------------------------------ checksums


def test_the_writer_records_the_sha256_of_every_file(tmp_path):
    root = tmp_path / "ds"
    write_our_dataset(root, lengths=LENGTHS, image_mode="video")
    recorded = json.loads((root / CHECKSUMS_PATH).read_text())
    files = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()} - {CHECKSUMS_PATH}
    assert recorded["algorithm"] == "sha256" and set(recorded["files"]) == files
    assert {f"videos/{CAMERA}/chunk-000/file-000.mp4", V3_DATA, SIDECAR_PATH} <= files
    for rel, digest in recorded["files"].items():
        assert digest == hashlib.sha256((root / rel).read_bytes()).hexdigest()


def test_an_intended_edit_is_accepted_once_the_checksums_are_recorded_again(tmp_path):
    root = tmp_path / "ds"
    write_our_dataset(root, lengths=LENGTHS)
    edit_json(root / "meta/info.json", lambda info: info.update(robot_type="panda"))
    with pytest.raises(DatasetError, match=r"info.json: its SHA-256 differs .* manipagents.data.write_checksums"):
        load(root)
    write_checksums(root)
    assert load(root).robot_type == "panda"


def test_a_sidecar_damaged_after_conversion_is_found_on_the_next_open(tmp_path):
    root = tmp_path / "ds"
    write_our_dataset(root, lengths=LENGTHS, splits={"train": [0, 1], "valid": [2]})
    assert load(root).splits == {"train": [0, 1], "valid": [2]}
    path = root / SIDECAR_PATH
    text = path.read_text()
    path.write_text(text.replace('"valid": [\n      2', '"valid": [\n      1'))
    assert path.read_text() != text
    with pytest.raises(DatasetError, match=rf"{at(path)}: its SHA-256 differs"):
        load(root)  # the converted cache is reused; the sidecar is read (and checked) on every open


def test_a_file_listed_in_the_checksums_but_missing(tmp_path):
    root = tmp_path / "ds"
    write_v2_dataset(root, lengths=LENGTHS, checksums=True)
    (root / "meta/episodes_stats.jsonl").unlink()
    with pytest.raises(DatasetError, match=rf"{at(root / 'meta/episodes_stats.jsonl')}: listed in "
                                           rf"{at(root / CHECKSUMS_PATH)} but missing"):
        load(root)
