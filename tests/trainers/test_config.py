"""Typed configs: overrides are parsed by field type, unknown keys and bad values rejected."""

from __future__ import annotations

import json

import pytest

from manipagents.trainers import BCConfig, BCRNNConfig
from manipagents.trainers.config import (
    ConfigError,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from manipagents.trainers.presets import get_preset, preset_names, rollout_horizon


def test_overrides_are_parsed_by_field_type():
    cfg = apply_overrides(
        TrainConfig(),
        [
            "train.batch_size=32",
            "algo.lr=1e-3",
            "observation.normalize=true",
            "train.filter_key=okay",
            "observation.crop_size=none",
            "algo.actor.mlp_dims=[64, 32]",
            "algo.rnn.hidden_size=1000",
            "observation.keys=observation.object,observation.robot0_eef_pos",
            "dataset=some/where",
            "env=Lift",
        ],
    )
    assert cfg.train.batch_size == 32 and isinstance(cfg.train.batch_size, int)
    assert cfg.algo.lr == 1e-3 and isinstance(cfg.algo.lr, float)
    assert cfg.observation.normalize is True
    assert cfg.train.filter_key == "okay"
    assert cfg.observation.crop_size is None
    assert cfg.algo.actor.mlp_dims == (64, 32)
    assert cfg.algo.rnn.hidden_size == 1000
    assert cfg.observation.keys == ("observation.object", "observation.robot0_eef_pos")
    assert (cfg.dataset, cfg.env) == ("some/where", "Lift")
    # the input config is not modified
    assert TrainConfig().train.batch_size == 100


def test_empty_list_and_integer_for_float_field():
    cfg = apply_overrides(TrainConfig(), ["algo.actor.mlp_dims=[]", "algo.lr=1"])
    assert cfg.algo.actor.mlp_dims == ()
    assert cfg.algo.lr == 1.0 and isinstance(cfg.algo.lr, float)


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("train.batchsize=10", "did you mean 'batch_size'"),
        ("trian.batch_size=10", "did you mean 'train'"),
        ("algo.rnn.hiden_size=10", "did you mean 'hidden_size'"),
        ("algo.rnn=3", "is a config section"),
        ("train.batch_size.x=3", "is a value, not a config section"),
    ],
)
def test_unknown_keys_are_rejected_with_a_suggestion(override, fragment):
    with pytest.raises(ConfigError, match=fragment.replace("(", r"\(")):
        apply_overrides(TrainConfig(), [override])


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("train.batch_size=abc", "must be an integer"),
        ("train.batch_size=2.5", "must be an integer"),
        ("observation.normalize=maybe", "must be true or false"),
        ("obs_mode=pixels", "must be one of"),
        ("algo.actor.head=gmmm", "did you mean 'gmm'"),
        ("algo.actor.mlp_dims=[a,b]", "must be an integer"),
        ("train.batch_size", "must be key=value"),
    ],
)
def test_ill_typed_values_are_rejected(override, fragment):
    with pytest.raises(ConfigError, match=fragment):
        apply_overrides(TrainConfig(), [override])


def test_algorithm_override_switches_the_algo_section_first():
    cfg = apply_overrides(TrainConfig(), ["algo.lr=0.5", "algorithm=bc"])
    assert type(cfg.algo) is BCConfig
    assert cfg.algo.lr == 0.5, "algorithm= is applied before the other overrides"
    with pytest.raises(ConfigError, match="unknown config key 'algo.rnn.hidden_size'"):
        apply_overrides(TrainConfig(), ["algorithm=bc", "algo.rnn.hidden_size=3"])
    with pytest.raises(ConfigError, match="unknown algorithm 'bcc'.*did you mean 'bc'"):
        apply_overrides(TrainConfig(), ["algorithm=bcc"])


def test_algo_type_must_match_algorithm():
    with pytest.raises(ConfigError, match="BCRNNConfig"):
        TrainConfig(algorithm="bc_rnn", algo=BCConfig())


def test_dict_round_trip_and_files(tmp_path):
    cfg = apply_overrides(get_preset("bc_rnn/image/mh"), ["train.batch_size=7", "observation.crop_size=none"])
    again = config_from_dict(json.loads(json.dumps(config_to_dict(cfg))))
    assert again == cfg
    path = save_config(cfg, tmp_path / "cfg.json")
    assert load_config(path) == cfg
    data = config_to_dict(cfg)
    data["train"]["bogus"] = 1
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="bad.json: unknown config key 'train.bogus'"):
        load_config(tmp_path / "bad.json")
    (tmp_path / "cfg.yaml").write_text("algorithm: bc\ntrain:\n  batch_size: 3\nalgo:\n  lr: 0.01\n")
    from_yaml = load_config(tmp_path / "cfg.yaml")
    assert (from_yaml.algorithm, from_yaml.train.batch_size, from_yaml.algo.lr) == ("bc", 3, 0.01)


def test_presets_follow_the_paper_tables():
    names = preset_names()
    for algorithm in ("bc", "bc_rnn"):
        for obs in ("low_dim", "image"):
            for data in ("ph", "mh", "mg"):
                assert f"{algorithm}/{obs}/{data}" in names
    # Table 6: LR 1e-4 (MG 1e-3), MLP [1024, 1024], GMM 5 modes (MG: no GMM)
    bc = get_preset("bc/low_dim/ph")
    assert (bc.algo.lr, bc.algo.actor.mlp_dims, bc.algo.actor.head, bc.algo.actor.num_modes) == (1e-4, (1024, 1024), "gmm", 5)
    bc_mg = get_preset("bc/low_dim/mg")
    assert (bc_mg.algo.lr, bc_mg.algo.actor.head) == (1e-3, "deterministic")
    # App. B.2: MG data is not split
    assert (bc_mg.train.train_split, bc_mg.train.valid_split) == (None, None)
    assert get_preset("bc/image/mg").algo.lr == 1e-4  # Table 7 keeps 1e-4 for MG
    # Tables 8 / 9: no MLP, LSTM 400 / 1000, seq 10, GMM 5; images: ResNet-18 + 64 keypoints
    rnn = get_preset("bc_rnn/low_dim/mh")
    assert type(rnn.algo) is BCRNNConfig
    assert (rnn.algo.actor.mlp_dims, rnn.algo.rnn.hidden_size, rnn.algo.rnn.seq_len, rnn.algo.rnn.num_layers) == ((), 400, 10, 2)
    image = get_preset("bc_rnn/image/ph")
    assert (image.algo.rnn.hidden_size, image.observation.image_core, image.observation.num_keypoints) == (1000, "resnet18", 64)
    # App. B.2 protocol: low-dim N=2000, M=100, E=50; image N=600, M=500, E=20; R=50
    assert (rnn.train.num_epochs, rnn.train.steps_per_epoch, rnn.eval.every_epochs, rnn.eval.rollouts) == (2000, 100, 50, 50)
    assert (image.train.num_epochs, image.train.steps_per_epoch, image.eval.every_epochs) == (600, 500, 20)
    assert get_preset("bc/low_dim/ph") is not get_preset("bc/low_dim/ph"), "presets are fresh copies"
    with pytest.raises(ConfigError, match="did you mean 'bc_rnn/low_dim/ph'"):
        get_preset("bc_rnn/lowdim/ph")


def test_rollout_horizons_of_table_5():
    assert rollout_horizon("Lift", "ph") == 400
    assert rollout_horizon("Lift", "mh") == 500
    assert rollout_horizon("PickPlaceCan", "mg") == 400
    assert rollout_horizon("Can", "mh") == 500
    assert rollout_horizon("Transport", "mh") == 1100
    assert rollout_horizon("ToolHang", "ph") == 700


def test_offline_rl_presets_follow_tables_10_11_14_15():
    ph, mh, mg = (get_preset(f"bcq/low_dim/{d}").algo for d in ("ph", "mh", "mg"))
    assert (ph.critic_lr, ph.action_sampler_lr, ph.critic_dims, ph.vae_kl_weight, ph.vae_prior, ph.tau) == (
        1e-4, 1e-4, (300, 400), 0.05, "normal", 5e-4
    )
    assert (mh.critic_dims, mh.actor_dims, mh.vae_dims, mh.vae_kl_weight, mh.vae_prior) == (
        (1024, 1024), (1024, 1024), (1024, 1024), 0.5, "gmm"
    )
    assert (mg.critic_lr, mg.action_sampler_lr, mg.perturbation, mg.vae_kl_weight, mg.tau) == (1e-3, 1e-3, True, 0.5, 5e-3)
    assert (ph.num_action_samples, ph.num_eval_action_samples, ph.vae_latent_dim) == (10, 100, 14)
    image_ph, image_mh, image_mg = (get_preset(f"bcq/image/{d}").algo for d in ("ph", "mh", "mg"))
    assert (image_ph.critic_lr, image_ph.vae_dims, image_ph.perturbation) == (1e-3, (1024, 1024), False)
    assert (image_mh.critic_lr, image_mh.vae_kl_weight, image_mh.vae_prior) == (1e-4, 0.05, "gmm")
    assert (image_mg.perturbation, image_mg.vae_kl_weight, image_mg.tau) == (False, 0.5, 5e-3)
    cql, cql_image = get_preset("cql/low_dim/mh"), get_preset("cql/image/ph")
    assert (cql.algo.critic_lr, cql.algo.actor_lr, cql.train.batch_size, cql.algo.lagrange_threshold) == (1e-3, 3e-4, 1024, 5.0)
    assert cql.algo.deterministic_backup and cql.algo.bc_start_steps == 0 and cql.algo.actor_dims == (300, 400)
    assert (cql_image.algo.critic_lr, cql_image.algo.actor_lr, cql_image.train.batch_size) == (1e-4, 1e-4, 8)
