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


def test_each_algorithm_is_trained_by_the_trainer_its_registry_entry_names():
    from manipagents.trainers import offline, online
    from manipagents.trainers.algorithms import algorithm_names
    from manipagents.trainers.cli import trainer_for

    assert trainer_for("gail_ppo") == (online.train_online, online.resume_online)
    for name in set(algorithm_names()) - {"gail_ppo"}:
        assert trainer_for(name) == (offline.train, offline.resume), name


def test_a_setting_the_cpu_cannot_run_exits_with_the_reason_not_a_traceback(monkeypatch, tmp_path):
    from manipagents.trainers import cores

    monkeypatch.setattr(cores, "cpu_bf16_unsupported_reason", lambda: "no bfloat16 matrix instructions")
    data = tmp_path / "none"  # never read: the refusal comes before the dataset is opened
    with pytest.raises(SystemExit, match=r"manipagents train: .*train\.precision=fp32"):
        main(["train", "bc_rnn/low_dim/ph", f"dataset={data}", "env=Lift", "train.precision=bf16",
              f"output_dir={tmp_path}"])
