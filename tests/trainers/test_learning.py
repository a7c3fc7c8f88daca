"""Learning end to end: BC-RNN-GMM on scripted proficient Lift demonstrations solves Lift."""

from __future__ import annotations

import pytest

from manipagents.trainers import apply_overrides, get_preset, train


@pytest.mark.slow
def test_bc_rnn_gmm_learns_lift_from_proficient_demonstrations(tmp_path):
    from manipagents.envs.collect import collect_dataset

    dataset = collect_dataset("Lift", "ph", 100, "low_dim", tmp_path / "lift_ph", workers=2, seed=0, show_progress=False)
    # The bc_rnn/low_dim/ph preset (Table 8) on a CI budget: 3,000 steps instead of
    # 200,000, so a smaller LSTM, a 10x learning rate and a 0.01 floor on the GMM scales
    # (robomimic found 1e-2 and 1e-4 equivalent at full length; at this length the
    # 1e-4 floor spends the steps on the near-constant action dimensions), and acting
    # with the most likely mode.
    config = apply_overrides(
        get_preset("bc_rnn/low_dim/ph"),
        [
            f"dataset={dataset}",
            f"dataset_cache={tmp_path / 'cache'}",
            f"output_dir={tmp_path / 'runs'}",
            "train.num_epochs=60",
            "train.steps_per_epoch=50",
            "train.batch_size=64",
            "algo.lr=1e-3",
            "algo.rnn.hidden_size=128",
            "algo.actor.min_std=0.01",
            "eval.every_epochs=30",
            "eval.rollouts=20",
            "eval.num_envs=10",
            "eval.horizon=120",
            "eval.deterministic=true",
            "logging.progress=false",
        ],
    )
    assert config.algo.actor.head == "gmm" and config.algo.actor.num_modes == 5 and config.algo.rnn.seq_len == 10
    result = train(config)
    assert result.selection.epochs()["last"] == 60
    best = result.selection.rows()[0]
    assert best["checkpoint"] == "best_success"
    assert best["success_rate"] >= 0.8, result.selection.table()
    assert (result.run_dir / "learning_curves.png").is_file()
