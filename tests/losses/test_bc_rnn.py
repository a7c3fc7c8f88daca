import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D
from torchrl.envs.utils import step_mdp

from manipagents.losses import BCRNNLoss
from manipagents.modules import LOW_NOISE_STD, make_actor

OBS = ("observation", "robot0_eef_pos")


def _windows(batch=4, steps=6, valid=(6, 4, 2, 5)):
    mask = torch.arange(steps).expand(batch, steps) < torch.tensor(valid).unsqueeze(-1)
    return TensorDict(
        {OBS: torch.randn(batch, steps, 3), "action": torch.rand(batch, steps, 2) * 2 - 1, "mask": mask},
        [batch, steps],
    )


def _unrolled(actor, data, key):
    """Per-step outputs from a step-by-step unroll that starts every window from zero state."""
    step = TensorDict({"is_init": torch.ones(data.shape[0], 1, dtype=torch.bool)}, [data.shape[0]])
    outs = []
    for t in range(data.shape[1]):
        step[OBS] = data[OBS][:, t]
        out = actor(step)
        outs.append(out[key] if isinstance(key, str) else out.select(*key).clone())
        step = step_mdp(out, keep_other=True, exclude_action=False)
        step["is_init"] = torch.zeros(data.shape[0], 1, dtype=torch.bool)
    return torch.stack(outs, 1)


def _hand_masked_mean(values, mask):
    picked = [values[b, t] for b in range(mask.shape[0]) for t in range(mask.shape[1]) if mask[b, t]]
    return sum(picked) / len(picked)


def test_masked_mse_matches_hand_computation():
    actor = make_actor({OBS: (3,)}, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": 10})
    data = _windows()
    with torch.no_grad():
        predictions = _unrolled(actor, data, "action")
    squared = ((predictions - data["action"]) ** 2).mean(-1)
    out = BCRNNLoss(actor)(data)
    torch.testing.assert_close(out["loss_actor"], _hand_masked_mean(squared, data["mask"]), atol=1e-6, rtol=0)
    counted = BCRNNLoss(actor, count_padding=True)(data)
    torch.testing.assert_close(counted["loss_actor"], squared.mean(), atol=1e-6, rtol=0)


def test_masked_nll_matches_hand_computation():
    actor = make_actor({OBS: (3,)}, 2, mlp_dims=(), rnn={"hidden_size": 10, "kind": "gru"}, num_modes=3)
    data = _windows()
    data["mask"] = data["mask"].unsqueeze(-1)  # [B, T, 1] masks work too
    with torch.no_grad():
        params = _unrolled(actor, data, ("loc", "scale", "logits"))
    log_prob = D.MixtureSameFamily(
        D.Categorical(logits=params["logits"]), D.Independent(D.Normal(params["loc"], params["scale"]), 1)
    ).log_prob(data["action"])
    out = BCRNNLoss(actor)(data)
    expected = _hand_masked_mean(log_prob, data["mask"][..., 0])
    torch.testing.assert_close(out["loss_actor"], -expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(out["log_likelihood"], expected, atol=1e-5, rtol=0)


def test_padded_steps_do_not_reach_the_gradient():
    actor = make_actor({OBS: (3,)}, 2, mlp_dims=(), rnn={"hidden_size": 10})
    data = _windows()
    obs = data[OBS].clone().requires_grad_(True)
    data[OBS] = obs
    BCRNNLoss(actor)(data)["loss_actor"].backward()
    padded = ~data["mask"]
    assert obs.grad[padded].abs().max() == 0
    assert obs.grad[data["mask"]].abs().sum(-1).min() > 0
    for name, p in actor.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    obs.grad = None
    BCRNNLoss(actor, count_padding=True)(data)["loss_actor"].backward()
    assert obs.grad[padded].abs().sum(-1).min() > 0
    changed = data.clone()
    changed["action"][padded] = 0.0
    torch.testing.assert_close(BCRNNLoss(actor)(changed)["loss_actor"], BCRNNLoss(actor)(data)["loss_actor"])


def test_window_starts_and_validation_mode():
    actor = make_actor({OBS: (3,)}, 2, mlp_dims=(), rnn={"hidden_size": 10})
    data = _windows()
    loss = BCRNNLoss(actor)
    reference = loss(data)["loss_actor"]
    first_only = torch.zeros(4, 6, 1, dtype=torch.bool)
    first_only[:, 0] = True
    torch.testing.assert_close(loss(data.clone().set("is_init", first_only))["loss_actor"], reference)
    restart = first_only.clone()
    restart[0, 3] = True
    assert not torch.allclose(loss(data.clone().set("is_init", restart))["loss_actor"], reference)
    actor.eval()
    torch.testing.assert_close(loss(data)["loss_actor"], reference)
    acting = actor.get_dist_params(data[:, 0].clone().set("is_init", first_only[:, 0]))
    assert torch.all(acting["scale"] == LOW_NOISE_STD)


def test_bad_inputs_are_reported():
    actor = make_actor({OBS: (3,)}, 2, mlp_dims=(), rnn={"hidden_size": 10})
    data = _windows().exclude("mask")
    with pytest.raises(KeyError, match="count_padding=True"):
        BCRNNLoss(actor)(data)
    assert BCRNNLoss(actor, count_padding=True)(data)["loss_actor"].isfinite()
    with pytest.raises(ValueError, match=r"\[B, T\] windows"):
        BCRNNLoss(actor, count_padding=True)(data[:, 0])
    loss = BCRNNLoss(actor)
    loss.set_keys(mask="valid")
    assert "valid" in loss.in_keys
    assert loss(data.clone().set("valid", torch.ones(4, 6, dtype=torch.bool)))["loss_actor"].isfinite()


def _memory_task(n=256, steps=8):
    """A cue visible only at t=0 fixes action[0] = 0.5 * cue for the whole window;
    action[1] = +-0.5 by a per-window coin flip that no observation reveals."""
    cue = torch.randint(0, 2, (n, 1, 1)).float() * 2 - 1
    coin = torch.randint(0, 2, (n, 1, 1)).float() * 2 - 1
    obs = torch.zeros(n, steps, 3)
    obs[:, :1, :1] = cue
    action = torch.cat([0.5 * cue, 0.5 * coin], -1).expand(n, steps, 2)
    action = action + 0.02 * torch.randn(n, steps, 2)
    mask = torch.ones(n, steps, dtype=torch.bool)
    return TensorDict({OBS: obs, "action": action, "mask": mask}, [n, steps]), cue.flatten()


def test_bc_rnn_gmm_learns_memory_and_modes():
    data, _ = _memory_task()
    actor = make_actor({OBS: (3,)}, 2, mlp_dims=(), rnn={"hidden_size": 32, "num_layers": 1}, num_modes=5)
    loss = BCRNNLoss(actor)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(300):
        batch = data[torch.randint(0, data.shape[0], (64,))]
        optimizer.zero_grad()
        loss(batch)["loss_actor"].backward()
        optimizer.step()
    probe, cue = _memory_task(200)
    actor.eval()
    with torch.no_grad():
        acted = _unrolled(actor, probe, "action")
    late = acted[:, 3:]  # steps long after the cue disappeared
    assert ((late[..., 0] - 0.5 * cue.unsqueeze(-1)).abs() < 0.1).float().mean() > 0.9
    assert ((late[..., 1].abs() - 0.5).abs() < 0.1).float().mean() > 0.9
    assert 0.2 < (late[..., 1] > 0).float().mean() < 0.8
