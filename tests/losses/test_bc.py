import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D
from torch import nn

from manipagents.losses import BCLoss
from manipagents.modules import GMM, LOW_NOISE_STD, make_actor

EEF = ("observation", "robot0_eef_pos")
AGENT = ("observation", "images", "agentview")


def _data(n=32, action_dim=7):
    return TensorDict({EEF: torch.randn(n, 3), "action": torch.rand(n, action_dim) * 2 - 1}, [n])


def test_regression_terms_match_robomimic_formula():
    """robomimic BC._compute_losses: l2 * MSELoss + l1 * SmoothL1Loss + cos * cosine_loss(a[..., :3])."""
    actor = make_actor({EEF: (3,)}, 7, head="deterministic", mlp_dims=(16,))
    data = _data()
    loss = BCLoss(actor, l1_weight=0.5, cos_weight=0.25)
    out = loss(data)
    pred = actor(data.clone())["action"]
    target = data["action"]
    mse = nn.MSELoss()(pred, target)
    smooth_l1 = nn.SmoothL1Loss()(pred, target)
    cosine = -torch.mean(nn.CosineSimilarity(dim=-1)(pred[..., :3], target[..., :3]) - 1.0)
    torch.testing.assert_close(out["loss_actor"], mse + 0.5 * smooth_l1 + 0.25 * cosine)
    torch.testing.assert_close(out["l2"], mse)
    torch.testing.assert_close(out["smooth_l1"], smooth_l1)
    torch.testing.assert_close(out["cosine"], cosine)
    assert not out["l2"].requires_grad and out["loss_actor"].requires_grad
    assert set(out.keys()) == set(loss.out_keys)
    l1 = BCLoss(actor, loss_function="l1")(data)
    torch.testing.assert_close(l1["loss_actor"], (pred - target).abs().mean())


def test_nll_matches_mixture_log_prob():
    actor = make_actor({EEF: (3,)}, 7, mlp_dims=(16,))
    data = _data()
    out = BCLoss(actor)(data)
    params = actor.get_dist_params(data.clone())
    reference = D.MixtureSameFamily(
        D.Categorical(logits=params["logits"]), D.Independent(D.Normal(params["loc"], params["scale"]), 1)
    ).log_prob(data["action"])
    torch.testing.assert_close(out["loss_actor"], -reference.mean(), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["log_likelihood"], reference.mean(), atol=1e-5, rtol=0)


def test_validation_nll_uses_the_trained_distribution():
    actor = make_actor({EEF: (3,)}, 7, mlp_dims=(16,))
    data = _data()
    loss = BCLoss(actor)
    trained = loss(data)["loss_actor"]
    actor.eval()
    with torch.no_grad():
        validation = loss(data)["loss_actor"]
    torch.testing.assert_close(validation, trained)
    params = actor.get_dist_params(data.clone())  # acting still uses the low-noise scales
    torch.testing.assert_close(params["scale"], torch.full_like(params["scale"], LOW_NOISE_STD))
    low_noise_nll = -GMM(params["loc"], params["scale"], params["logits"]).log_prob(data["action"]).mean()
    assert low_noise_nll > 100 * validation.abs()


def test_loss_leaves_the_input_untouched_and_reads_configured_keys():
    actor = make_actor({EEF: (3,)}, 7, mlp_dims=(16,))
    data = _data()
    before = set(data.keys(True, True))
    expected = BCLoss(actor)(data)["loss_actor"]
    assert set(data.keys(True, True)) == before
    loss = BCLoss(actor)
    loss.set_keys(action=("demo", "action"))
    moved = TensorDict({EEF: data[EEF], ("demo", "action"): data["action"]}, [32])
    torch.testing.assert_close(loss(moved)["loss_actor"], expected)
    assert ("demo", "action") in loss.in_keys and "action" not in loss.in_keys


@pytest.mark.parametrize("head", ["gmm", "gaussian", "deterministic"])
def test_every_actor_parameter_gets_a_gradient(head):
    actor = make_actor(
        {EEF: (3,), AGENT: (40, 40, 3)}, 7, head=head, mlp_dims=(16,), encoder_kwargs={"image_core": "shallow_conv"}
    )
    data = _data(8)
    data[AGENT] = torch.randint(0, 256, (8, 40, 40, 3), dtype=torch.uint8)
    BCLoss(actor)(data)["loss_actor"].backward()
    for name, p in actor.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_mismatched_configurations_are_rejected():
    deterministic = make_actor({EEF: (3,)}, 7, head="deterministic")
    gmm = make_actor({EEF: (3,)}, 7)
    with pytest.raises(ValueError, match="does not fit a deterministic actor"):
        BCLoss(deterministic, loss_function="nll")
    with pytest.raises(ValueError, match="does not fit a distributional actor"):
        BCLoss(gmm, loss_function="l2")
    with pytest.raises(ValueError, match="deterministic actors only"):
        BCLoss(gmm, cos_weight=1.0)
    with pytest.raises(ValueError, match="unknown loss_function"):
        BCLoss(deterministic, loss_function="huber")
    with pytest.raises(ValueError, match="BCRNNLoss"):
        BCLoss(make_actor({EEF: (3,)}, 7, rnn={"hidden_size": 8}))
    mislabelled = BCLoss(deterministic)
    mislabelled.set_keys(action="expert_action")
    data = _data().rename_key_("action", "expert_action")
    with pytest.raises(KeyError, match="expert_action"):
        mislabelled(data)


def _bimodal(n=512):
    """Uninformative observations; actions at (+0.6, 0.3) or (-0.6, 0.3) with equal odds."""
    sign = torch.randint(0, 2, (n, 1)).float() * 2 - 1
    action = torch.cat([0.6 * sign, torch.full_like(sign, 0.3)], -1) + 0.02 * torch.randn(n, 2)
    return TensorDict({EEF: torch.randn(n, 3), "action": action}, [n])


def _fit(loss, data, steps=400):
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(steps):
        batch = data[torch.randint(0, data.shape[0], (128,))]
        optimizer.zero_grad()
        loss(batch)["loss_actor"].backward()
        optimizer.step()


def test_gmm_recovers_two_modes_that_mse_averages():
    data = _bimodal()
    gmm = make_actor({EEF: (3,)}, 2, mlp_dims=(32,), num_modes=5)
    mse = make_actor({EEF: (3,)}, 2, head="deterministic", mlp_dims=(32,))
    _fit(BCLoss(gmm), data)
    _fit(BCLoss(mse), data)
    probe = _bimodal(400)
    gmm.eval()
    with torch.no_grad():
        acted = gmm(probe.clone())["action"]
        averaged = mse(probe.clone())["action"]
    assert averaged[:, 0].abs().mean() < 0.15  # the regression policy sits between the modes
    near = (acted[:, 0].abs() - 0.6).abs() < 0.1
    assert near.float().mean() > 0.9
    positive = (acted[:, 0] > 0).float().mean()
    assert 0.25 < positive < 0.75  # both modes are used
    assert (acted[:, 1] - 0.3).abs().mean() < 0.05
