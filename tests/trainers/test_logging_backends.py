"""Every logging backend with real configs: CSV, TensorBoard and W&B (offline) read back from disk."""

from __future__ import annotations

import importlib.util
import json
import sys
from enum import Enum
from pathlib import Path

import numpy as np
import pytest
import torch

from manipagents.trainers import resume, train
from manipagents.trainers.config import config_to_dict
from manipagents.trainers.logging import (
    RunLogger,
    csv_hparams,
    make_logger,
    plain_hparams,
    tensorboard_hparams,
    wandb_hparams,
)
from manipagents.trainers.presets import get_preset, preset_names

from .synthetic import SyntheticSource, tiny_config
from .test_offline import Interrupted, interrupt_after

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PRESETS = preset_names()
END_TO_END = ["iris/low_dim/mh", "bc_rnn/image/ph"]
METRICS = {1: {"train/loss": 3.0, "valid/loss": 2.5}, 2: {"train/loss": 2.0, "eval/success_rate": 0.4}}


def _nested(flat: dict[str, object]) -> dict[str, object]:
    """Undo dotted keys."""
    out: dict[str, object] = {}
    for key, value in flat.items():
        *parents, leaf = key.split(".")
        node = out
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = value
    return out


def _dotted(data: dict[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(_dotted(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _log_run(logger: RunLogger, hparams: dict[str, object]) -> None:
    logger.log_hparams(hparams)
    for epoch, metrics in METRICS.items():
        logger.log_epoch(epoch, metrics)
    logger.close()


# --------------------------------------------------------------------------- the rules


class Head(Enum):
    GMM = "gmm"


AWKWARD = {
    "dims": (300, 400),
    "dataset": Path("datasets/lift"),
    "none": None,
    "heads": [Head.GMM, None],
    "nested": {"empty": {}, "flag": np.bool_(True), "lr": torch.tensor(0.25), "count": np.int64(3)},
    "keys": [],
}


def test_plain_hparams_converts_every_kind_of_value_to_json_data():
    assert plain_hparams(AWKWARD) == {
        "dims": [300, 400],
        "dataset": "datasets/lift",
        "none": None,
        "heads": ["gmm", None],
        "nested": {"empty": {}, "flag": True, "lr": 0.25, "count": 3},
        "keys": [],
    }
    assert type(plain_hparams(AWKWARD)["nested"]["count"]) is int


def test_an_unloggable_value_names_its_key():
    with pytest.raises(TypeError, match=r"'train\.model' is a Linear"):
        plain_hparams({"train": {"model": torch.nn.Linear(1, 1)}})


def test_each_backend_gets_its_own_form():
    assert tensorboard_hparams(AWKWARD) == {
        "dims": "[300, 400]",
        "dataset": "datasets/lift",
        "none": "null",
        "heads": '["gmm", null]',
        "nested.empty": "{}",
        "nested.flag": True,
        "nested.lr": 0.25,
        "nested.count": 3,
        "keys": "[]",
    }
    assert csv_hparams({"name": "a\nb", "seed": 1}) == {"name": '"a\\nb"', "seed": "1"}
    assert wandb_hparams(AWKWARD)["nested"] == {"empty": {}, "flag": True, "lr": 0.25, "count": 3}


def test_an_unsanitised_preset_config_is_what_tensorboard_rejects(tmp_path):
    """Guards the TensorBoard tests below: the flat raw config (None and list values) fails."""
    pytest.importorskip("tensorboard", reason="the tensorboard backend needs tensorboard, which the [dev] extra installs")
    logger = make_logger("tensorboard", exp_name="logs", log_dir=tmp_path)
    with pytest.raises(ValueError, match="value should be one of int, float, str, bool, or torch.Tensor"):
        logger.log_hparams(_dotted(config_to_dict(get_preset("iris/low_dim/mh"))))
    logger.experiment.close()


# --------------------------------------------------------------------------- CSV


@pytest.mark.parametrize("preset", PRESETS)
def test_csv_records_every_presets_full_config_exactly(tmp_path, preset):
    config = config_to_dict(get_preset(preset))
    _log_run(RunLogger(make_logger("csv", exp_name="logs", log_dir=tmp_path)), config)
    lines = (tmp_path / "logs" / "texts" / "hparams0.txt").read_text().splitlines()
    recorded = dict(line.split(": ", 1) for line in lines)
    assert _nested({key: json.loads(text) for key, text in recorded.items()}) == config
    assert (tmp_path / "logs" / "scalars" / "train" / "loss.csv").read_bytes() == b"1,3.0\n2,2.0\n"


# --------------------------------------------------------------------------- TensorBoard


def _tensorboard_scalars(run: Path, tag: str) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(run))
    accumulator.Reload()
    return [(event.step, event.value) for event in accumulator.Scalars(tag)]


def _tensorboard_hparams(run: Path) -> dict[str, object]:
    """The HParams of the sub-run that `SummaryWriter.add_hparams` writes."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    (hparams_run,) = [path for path in run.iterdir() if path.is_dir()]
    accumulator = EventAccumulator(str(hparams_run))
    accumulator.Reload()
    content = accumulator.PluginTagToContent("hparams")["_hparams_/session_start_info"]
    values = HParamsPluginData.FromString(content).session_start_info.hparams
    return {key: getattr(value, value.WhichOneof("kind")) for key, value in values.items()}


def _assert_tensorboard_holds(recorded: dict[str, object], config: dict[str, object]) -> None:
    expected = _dotted(config)
    assert recorded.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, (bool, str)):
            assert recorded[key] == value, key
        elif isinstance(value, (int, float)):
            assert recorded[key] == pytest.approx(value), key
        else:  # None, lists, empty dicts: their JSON text
            assert json.loads(recorded[key]) == value, key


@pytest.mark.parametrize("preset", PRESETS)
def test_tensorboard_records_every_presets_full_config_and_the_scalars(tmp_path, preset):
    pytest.importorskip("tensorboard", reason="the tensorboard backend needs tensorboard, which the [dev] extra installs")
    config = config_to_dict(get_preset(preset))
    _log_run(RunLogger(make_logger("tensorboard", exp_name="logs", log_dir=tmp_path)), config)
    _assert_tensorboard_holds(_tensorboard_hparams(tmp_path / "logs"), config)
    assert _tensorboard_scalars(tmp_path / "logs", "train/loss") == [(1, 3.0), (2, 2.0)]
    assert _tensorboard_scalars(tmp_path / "logs", "eval/success_rate") == [(2, pytest.approx(0.4))]


# --------------------------------------------------------------------------- W&B (offline)


@pytest.fixture
def wandb_offline(tmp_path, monkeypatch):
    """W&B in offline mode with every file of its own under `tmp_path`; no network, no account."""
    wandb = pytest.importorskip("wandb", reason="the wandb backend needs wandb, which the [dev] extra installs")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    for name in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR", "WANDB_ARTIFACT_DIR"):
        monkeypatch.setenv(name, str(tmp_path / "wandb-home" / name.lower()))
    yield wandb
    wandb.teardown()


def _wandb_records(folder: Path) -> tuple[dict[str, object], list[dict[str, object]]]:
    """The config updates and history rows of the one offline run under `folder`."""
    from wandb.proto.wandb_internal_pb2 import Record
    from wandb.sdk.internal.datastore import DataStore

    (path,) = folder.glob("wandb/offline-run-*/run-*.wandb")
    store = DataStore()
    store.open_for_scan(str(path))
    config: dict[str, object] = {}
    history: list[dict[str, object]] = []
    while (data := store.scan_data()) is not None:
        record = Record.FromString(data)
        kind = record.WhichOneof("record_type")
        if kind in ("run", "config"):  # the run record carries the config given before it was sent
            updates = record.run.config.update if kind == "run" else record.config.update
            config.update({item.key: json.loads(item.value_json) for item in updates})
        elif kind == "history":
            items = record.history.item
            history.append({item.key or ".".join(item.nested_key): json.loads(item.value_json) for item in items})
    return config, history


@pytest.mark.parametrize("preset", END_TO_END)
def test_wandb_offline_records_a_presets_full_config_and_the_scalars(tmp_path, wandb_offline, preset):
    config = config_to_dict(get_preset(preset))
    _log_run(RunLogger(make_logger("wandb", exp_name="logs", log_dir=tmp_path / "run")), config)
    wandb_offline.teardown()  # the W&B service writes the run file out when it stops, after `finish`
    recorded, history = _wandb_records(tmp_path / "run" / "logs")
    assert {key: value for key, value in recorded.items() if key != "_wandb"} == config
    losses = [(row["train/step"], row["train/loss"]) for row in history if "train/loss" in row]
    assert losses == [(1, 3.0), (2, 2.0)]


# --------------------------------------------------------------------------- through the trainer


@pytest.mark.parametrize("backend", ["csv", "tensorboard"])
def test_a_resumed_run_logs_each_epoch_once(tmp_path, backend):
    """Kill after epoch 2 of 4 and resume: the backend's files hold epochs 1-4 once, as the history says."""
    if backend == "tensorboard":
        pytest.importorskip("tensorboard", reason="the tensorboard backend needs tensorboard, which the [dev] extra installs")
    source = SyntheticSource()
    config = tiny_config("bc/low_dim/ph", tmp_path, f"logging.backend={backend}", "train.num_epochs=3")
    with pytest.raises(Interrupted):
        train(config, source=source, run_dir=tmp_path / "run", callbacks=[interrupt_after(2)])
    # epoch 3 before the checkpoint it would belong to: what a kill mid-epoch leaves behind
    stale = RunLogger(make_logger(backend, exp_name="logs", log_dir=tmp_path / "run"))
    stale.log_epoch(3, {"train/loss": 1e6})
    stale.close()
    result = resume(tmp_path / "run", source=source)

    expected = [(int(row["epoch"]), row["train/loss"]) for row in result.history]
    assert [step for step, _ in expected] == [1, 2, 3]
    logs = tmp_path / "run" / "logs"
    if backend == "csv":
        text = (logs / "scalars" / "train" / "loss.csv").read_bytes()
        assert b"\r" not in text
        assert text == "".join(f"{step},{loss}\n" for step, loss in expected).encode()
    else:
        assert _tensorboard_scalars(logs, "train/loss") == [(s, pytest.approx(v)) for s, v in expected]
        _assert_tensorboard_holds(_tensorboard_hparams(logs), config_to_dict(config))


# --------------------------------------------------------------------------- the main job's choice


class _Stop(Exception):
    pass


@pytest.mark.parametrize(
    "flags, backend", [([], "csv"), (["--logger", "tensorboard"], "tensorboard"), (["--logger", "wandb"], "wandb")]
)
def test_the_main_job_logs_where_it_is_told_whatever_is_installed(monkeypatch, flags, backend):
    pytest.importorskip("tensorboard", reason="the tensorboard backend needs tensorboard, which the [dev] extra installs")  # the old default switched to it when importable
    spec = importlib.util.spec_from_file_location("train_iris_example", EXAMPLES / "train_iris.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    configs = []

    def capture(config):
        configs.append(config)
        raise _Stop

    monkeypatch.setattr(example, "cached_demonstrations", lambda *args, **kwargs: Path("lift"))
    monkeypatch.setattr(example, "train", capture)
    monkeypatch.setattr(sys, "argv", ["train_iris.py", *flags])
    with pytest.raises(_Stop):
        example.main()
    assert configs[0].logging.backend == backend
