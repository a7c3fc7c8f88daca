"""``manipagents train``: presets, config files and overrides from the command line."""

from __future__ import annotations

import json

import pytest

from manipagents.cli import main
from manipagents.trainers import get_preset, save_config


def test_print_config_applies_overrides_to_a_preset(capsys):
    assert main(["train", "bc_rnn/low_dim/mh", "dataset=data/lift_mh", "env=Lift", "train.num_epochs=5", "--print-config"]) == 0
    config = json.loads(capsys.readouterr().out)
    assert (config["algorithm"], config["dataset"], config["env"], config["dataset_type"]) == ("bc_rnn", "data/lift_mh", "Lift", "mh")
    assert config["train"]["num_epochs"] == 5 and config["algo"]["rnn"]["hidden_size"] == 400


def test_config_file_and_list_presets(tmp_path, capsys):
    path = save_config(get_preset("bc/image/ph"), tmp_path / "run.json")
    assert main(["train", str(path), "algo.lr=0.001", "--print-config"]) == 0
    config = json.loads(capsys.readouterr().out)
    assert (config["obs_mode"], config["algo"]["lr"]) == ("image", 0.001)
    assert main(["train", "--list-presets"]) == 0
    assert "bc_rnn/image/mh" in capsys.readouterr().out.split()


def test_bad_overrides_exit_with_the_reason():
    with pytest.raises(SystemExit, match="unknown config key 'train.epochs'.*did you mean"):
        main(["train", "bc/low_dim/ph", "train.epochs=3"])
    with pytest.raises(SystemExit, match="unknown preset 'bc/lowdim/ph'"):
        main(["train", "bc/lowdim/ph"])
    with pytest.raises(SystemExit, match="--resume continues a run"):
        main(["train", "bc/low_dim/ph", "--resume", "runs/x"])
