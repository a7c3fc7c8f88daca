"""``examples/compose_losses.py`` on a tiny budget, and the rollout policy it composes."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from manipagents.modules import ArgmaxQPolicy, PolicySampler, RNNHorizonPolicy, make_actor, make_qvalue_ensemble

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "compose_losses.py"
SHAPES = {"features": (3,)}


@pytest.mark.slow
def test_compose_losses_generates_a_dataset_trains_and_rolls_out(tmp_path):
    env = {**os.environ, "MANIPAGENTS_CACHE": str(tmp_path / "cache")}
    command = [
        sys.executable, str(EXAMPLE), "--steps", "4", "--rollouts", "1", "--horizon", "10",
        "--episodes", "6", "--num-samples", "4",
    ]
    result = subprocess.run(command, check=False, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    losses = re.search(r"step\s+4\s+loss_actor\s+(\S+)\s+loss_qvalue\s+(\S+)", result.stdout)
    assert losses is not None, result.stdout
    assert all(torch.isfinite(torch.tensor(float(value))) for value in losses.groups())
    rates = re.findall(r"^(BC-RNN actor alone|BC-RNN samples ranked by the BCQ critic \(N=4\)): success rate (0|1)\.\d\d over 1 rollouts",
                       result.stdout, flags=re.M)
    assert [name for name, _ in rates] == ["BC-RNN actor alone", "BC-RNN samples ranked by the BCQ critic (N=4)"], result.stdout
    (dataset,) = (tmp_path / "cache" / "demonstrations").iterdir()
    assert dataset.name == "Lift-ph-low_dim-6ep-seed0" and (dataset / "meta" / "info.json").is_file()


def _recurrent_actor():
    return make_actor(SHAPES, 2, mlp_dims=(), rnn={"hidden_size": 8, "num_layers": 1}, num_modes=2)


def test_ranked_bc_rnn_samples_carry_the_actor_state_like_the_actor_itself():
    actor = _recurrent_actor().eval()
    policy = RNNHorizonPolicy(ArgmaxQPolicy(PolicySampler(actor), make_qvalue_ensemble(SHAPES, 2, hidden_dims=(8,))),
                              rnn_horizon=10)
    td = TensorDict({"features": torch.randn(3, 3), "is_init": torch.ones(3, 1, dtype=torch.bool),
                     "rnn_horizon_step": torch.zeros(3, 1, dtype=torch.long),
                     "recurrent_state_h": torch.randn(3, 1, 8), "recurrent_state_c": torch.randn(3, 1, 8)}, [3])
    reference = actor(td.copy())
    out = policy(td)
    for key in ("recurrent_state_h", "recurrent_state_c"):
        torch.testing.assert_close(out["next", key], reference["next", key])
    # the next step starts from the carried state: different from a fresh start
    step = TensorDict({"features": td["features"], "is_init": torch.zeros(3, 1, dtype=torch.bool),
                       "recurrent_state_h": out["next", "recurrent_state_h"],
                       "recurrent_state_c": out["next", "recurrent_state_c"]}, [3])
    action = torch.zeros(3, 2)
    carried = PolicySampler(actor).log_prob(step.copy(), action)
    fresh = PolicySampler(actor).log_prob(step.exclude("recurrent_state_h", "recurrent_state_c"), action)
    assert not torch.allclose(carried, fresh)


def test_recurrent_sampler_scores_each_state_from_a_zero_state_without_stored_state():
    actor = _recurrent_actor()
    sampler = PolicySampler(actor)
    batch = TensorDict({"features": torch.randn(5, 3)}, [5])
    alone = torch.stack([sampler.log_prob(batch[i : i + 1], torch.zeros(1, 2))[0] for i in range(5)])
    torch.testing.assert_close(sampler.log_prob(batch, torch.zeros(5, 2)), alone)
    assert set(batch.keys()) == {"features"}  # the caller's batch is not written to
