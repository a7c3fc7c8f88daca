"""BCQLoss: target with the min/max ensemble mix, loss terms, gradient routing, target updates, learning."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from manipagents.losses.bcq import BCQLoss
from manipagents.modules import make_actor
from manipagents.modules.critics import ArgmaxQPolicy, PerturbationActor, PolicySampler, QEnsemble, QNetwork
from manipagents.modules.vae import VAE

OBS = ("observation", "state")
SHAPES = {OBS: (1,)}
GAMMA = 0.9

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


def linear_critic(weight, bias=0.0):
    """``Q(s, a) = weight . [s, a] + bias`` for a 1-d state."""
    critic = QNetwork(SHAPES, action_dim=len(weight) - 1, hidden_dims=())
    with torch.no_grad():
        critic.mlp[0].weight.copy_(torch.tensor([weight]))
        critic.mlp[0].bias.fill_(bias)
    return critic


def small_vae(action_dim=1):
    return VAE(action_dim, SHAPES, latent_dim=2, encoder_dims=(16,), decoder_dims=(16,), output_squash="tanh")


def batch(state, action, reward, next_state, terminated, discount=None):
    def column(values, dtype=torch.float32):
        return torch.tensor(values, dtype=dtype).reshape(len(values), -1)

    data = {
        OBS: column(state),
        "action": column(action),
        ("next", *OBS): column(next_state),
        ("next", "reward"): column(reward),
        ("next", "terminated"): column(terminated, torch.bool),
    }
    if discount is not None:
        data["next", "discount"] = column(discount)
    return TensorDict(data, batch_size=[len(state)])


def fix_samples(monkeypatch, vae, candidates):
    """Make the sampler return ``candidates`` (one list of 1-d actions per state) for any state."""
    fixed = torch.tensor(candidates).unsqueeze(-1)
    monkeypatch.setattr(vae, "sample", lambda condition, n: fixed[:, :n])


# Q1(s, a) = 2a + s,  Q2(s, a) = -a + 0.5 s + 1
CRITICS = ([1.0, 2.0], 0.0), ([0.5, -1.0], 1.0)


def expected_target(next_states, candidates, reward, not_done, discount, lam=0.75):
    targets = []
    for s, cands, r, nd, g in zip(next_states, candidates, reward, not_done, discount):
        mixed = []
        for a in cands:
            q1, q2 = 2 * a + s, -a + 0.5 * s + 1
            mixed.append(lam * min(q1, q2) + (1 - lam) * max(q1, q2))
        targets.append(r + nd * g * max(mixed))
    return torch.tensor(targets).unsqueeze(-1)


def make_loss(vae=None, **kwargs):
    critics = QEnsemble([linear_critic(w, b) for w, b in CRITICS])
    return BCQLoss(vae or small_vae(), critics, gamma=GAMMA, **kwargs)


def test_target_mixes_min_and_max_over_critics(monkeypatch):
    loss = make_loss(num_action_samples=3)
    candidates = [[0.5, -0.2, 0.1], [-0.9, 0.3, 0.8]]
    fix_samples(monkeypatch, loss.action_sampler, candidates)
    data = batch([0.0, 1.0], [0.2, -0.4], [1.0, 0.5], [0.3, -1.0], [False, False])
    target = loss.target_value(data)
    expected = expected_target([0.3, -1.0], candidates, [1.0, 0.5], [1, 1], [GAMMA] * 2)
    torch.testing.assert_close(target, expected)
    # lambda = 0.75 matters: pure min or pure max over critics give different targets
    assert not torch.allclose(target, expected_target([0.3, -1.0], candidates, [1.0, 0.5], [1, 1], [GAMMA] * 2, lam=1))
    assert not torch.allclose(target, expected_target([0.3, -1.0], candidates, [1.0, 0.5], [1, 1], [GAMMA] * 2, lam=0))

    out = loss(data)
    q = torch.tensor([[2 * 0.2 + 0.0, -0.2 + 0.0 + 1], [2 * -0.4 + 1.0, 0.4 + 0.5 + 1]])  # [B, critic]
    torch.testing.assert_close(out["loss_qvalue"], (q - expected).square().mean(0).sum())


def test_terminal_nstep_and_infinite_horizon_targets(monkeypatch):
    candidates = [[0.5, -0.2], [-0.9, 0.3]]
    data = batch([0.0, 1.0], [0.2, -0.4], [1.0, 0.5], [0.3, -1.0], [True, False], discount=[0.5, 0.25])
    loss = make_loss(num_action_samples=2)
    fix_samples(monkeypatch, loss.action_sampler, candidates)
    expected = expected_target([0.3, -1.0], candidates, [1.0, 0.5], [0, 1], [0.5, 0.25])
    torch.testing.assert_close(loss.target_value(data), expected)

    loss = make_loss(num_action_samples=2, infinite_horizon=True)
    fix_samples(monkeypatch, loss.action_sampler, candidates)
    expected = expected_target([0.3, -1.0], candidates, [1.0 / (1 - 0.5), 0.5], [0, 1], [0.5, 0.25])
    torch.testing.assert_close(loss.target_value(data), expected)

    loss = make_loss(num_action_samples=2)
    fix_samples(monkeypatch, loss.action_sampler, candidates)
    loss.set_keys(terminated="done")
    with pytest.raises(KeyError, match="done"):
        loss(data)


def test_target_uses_target_critics_and_soft_update(monkeypatch):
    loss = make_loss(num_action_samples=2)
    updater = SoftUpdate(loss, tau=0.1)
    candidates = [[0.5, -0.2]]
    fix_samples(monkeypatch, loss.action_sampler, candidates)
    data = batch([0.0], [0.2], [1.0], [0.3], [False])
    before = loss.target_value(data)
    live = loss.qvalue_network_params["params", "mlp", "0", "weight"]
    target = loss.target_qvalue_network_params["params", "mlp", "0", "weight"]
    old_target = target.clone()
    with torch.no_grad():
        live.add_(1.0)
    torch.testing.assert_close(loss.target_value(data), before)  # the target network has not moved
    updater.step()
    torch.testing.assert_close(target, 0.9 * old_target + 0.1 * live.detach())
    assert not torch.allclose(loss.target_value(data), before)


def test_perturbation_actor_target_and_soft_update(monkeypatch):
    actor = PerturbationActor(SHAPES, 1, hidden_dims=(), scale=0.05)
    with torch.no_grad():
        actor.mlp[0].weight.zero_()
        actor.mlp[0].bias.fill_(20.0)  # perturbation +0.05
    loss = make_loss(perturbation_actor=actor, num_action_samples=2)
    updater = SoftUpdate(loss, tau=0.5)
    candidates = [[0.5, -0.2]]
    fix_samples(monkeypatch, loss.action_sampler, candidates)
    data = batch([0.0], [0.2], [1.0], [0.3], [False])
    expected = expected_target([0.3], [[0.55, -0.15]], [1.0], [1], [GAMMA])
    torch.testing.assert_close(loss.target_value(data), expected)
    with torch.no_grad():
        actor.mlp[0].bias.fill_(-20.0)  # live actor now perturbs by -0.05; the target actor still by +0.05
    torch.testing.assert_close(loss.target_value(data), expected)
    updater.step()
    torch.testing.assert_close(loss.target_actor_network_params["mlp", "0", "bias"], torch.zeros(1))


def grad_owners(loss, term):
    groups = {
        "sampler": list(loss.action_sampler_params.values(True, True)),
        "critics": list(loss.qvalue_network_params.values(True, True)),
        "actor": list(loss.actor_network_params.values(True, True)) if loss.has_actor else [],
    }
    loss.zero_grad(set_to_none=True)
    term.backward(retain_graph=True)
    return {
        name for name, params in groups.items() if any(p.grad is not None and p.grad.abs().sum() > 0 for p in params)
    }


def test_each_term_reaches_only_its_network():
    actor = PerturbationActor(SHAPES, 1, hidden_dims=(8,))
    critics = QEnsemble([QNetwork(SHAPES, 1, hidden_dims=(8,)) for _ in range(2)])
    loss = BCQLoss(small_vae(), critics, actor, num_action_samples=4)
    data = batch([0.0, 1.0, -1.0], [0.2, -0.4, 0.9], [1.0, 0.5, 0.0], [0.3, -1.0, 0.0], [False, True, False])
    out = loss(data)
    assert set(out.keys()) >= {"loss_action_sampler", "loss_qvalue", "loss_actor", "reconstruction_loss", "kl_loss"}
    assert grad_owners(loss, out["loss_action_sampler"]) == {"sampler"}
    assert grad_owners(loss, out["loss_qvalue"]) == {"critics"}
    assert grad_owners(loss, out["loss_actor"]) == {"actor"}


def test_vae_sampler_loss_weights_the_kl(monkeypatch):
    vae = small_vae()
    loss = make_loss(vae, kl_weight=0.5)
    data = batch([0.0, 1.0], [0.2, -0.4], [1.0, 0.5], [0.3, -1.0], [False, False])
    torch.manual_seed(1)
    out = loss(data)
    torch.manual_seed(1)
    terms = vae.loss_terms(data["action"], data)
    torch.testing.assert_close(
        out["loss_action_sampler"], terms["reconstruction_loss"].mean() + 0.5 * terms["kl_loss"].mean()
    )


def test_gmm_sampler_loss_is_negative_log_likelihood():
    sampler = PolicySampler(make_actor(SHAPES, 1, head="gmm", mlp_dims=(8,), num_modes=3))
    loss = make_loss(sampler)
    data = batch([0.0, 1.0], [0.2, -0.4], [1.0, 0.5], [0.3, -1.0], [False, False])
    out = loss(data)
    expected = -sampler.distribution(data).log_prob(data["action"]).mean()
    torch.testing.assert_close(out["loss_action_sampler"], expected)
    assert grad_owners(loss, out["loss_action_sampler"]) == {"sampler"}


def test_rejects_unknown_sampler():
    with pytest.raises(TypeError, match="VAE or a PolicySampler"):
        BCQLoss(torch.nn.Linear(1, 1), QEnsemble([linear_critic([0.0, 1.0])]))


def two_step_chain(n):
    """State 0: a=+0.8 → state 1 (r=0); a=-0.8 → end (r=0.5). State 1: a=+0.8 → r=1, a=-0.8 → r=0; both end."""
    state = torch.randint(0, 2, (n, 1)).float()
    sign = torch.randint(0, 2, (n, 1)).float() * 2 - 1
    action = 0.8 * sign + 0.05 * torch.randn(n, 1)
    good = sign > 0
    start = state == 0
    reward = torch.where(start, torch.where(good, 0.0, 0.5), torch.where(good, 1.0, 0.0))
    terminated = ~(start & good)
    next_state = torch.where(start & good, 1.0, 0.0)
    return TensorDict(
        {
            OBS: state,
            "action": action,
            ("next", *OBS): next_state,
            ("next", "reward"): reward,
            ("next", "terminated"): terminated,
        },
        batch_size=[n],
    )


@pytest.mark.parametrize("with_actor", [False, True])
def test_learns_the_better_dataset_action_of_a_two_step_chain(with_actor):
    """BCQ must bootstrap: at state 0 the delayed reward (0.99 * 1) beats the immediate 0.5."""
    vae = VAE(1, SHAPES, latent_dim=2, encoder_dims=(32, 32), decoder_dims=(32, 32), output_squash="tanh")
    critics = QEnsemble([QNetwork(SHAPES, 1, hidden_dims=(32, 32)) for _ in range(2)])
    actor = PerturbationActor(SHAPES, 1, hidden_dims=(32,)) if with_actor else None
    loss = BCQLoss(vae, critics, actor, kl_weight=0.05, gamma=0.99)
    updater = SoftUpdate(loss, tau=0.05)
    optimizers = [
        torch.optim.Adam(loss.action_sampler_params.values(True, True), lr=3e-3),
        torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-3),
    ]
    if with_actor:
        optimizers.append(torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3))
    for _ in range(400):
        out = loss(two_step_chain(128))
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        for optim in optimizers:
            optim.zero_grad()
        total.backward()
        for optim in optimizers:
            optim.step()
        updater.step()
    policy = ArgmaxQPolicy(vae, critics, actor, num_samples=100)
    actions = policy(TensorDict({OBS: torch.tensor([[0.0], [1.0]]).repeat(20, 1)}, [40]))["action"]
    assert (actions > 0.4).all(), actions.flatten()
    q_start = critics(TensorDict({OBS: torch.zeros(1, 1)}, [1]), torch.tensor([[0.8]]), member=0)
    assert abs(q_start.item() - 0.99) < 0.15
