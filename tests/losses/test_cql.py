"""CQLLoss (Lagrange): the 3M-action log-sum-exp, importance corrections, the dual, gradient routing, learning.

Most tests use a point-mass "policy" (samples = ``loc(s)``, log-density ``l(s)`` at the
sample) and linear critics, so every quantity has a closed form.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import CQLLoss as TorchRLCQLLoss
from torchrl.objectives import SoftUpdate

from manipagents.losses.cql import CQLLoss
from manipagents.modules.tanh_gaussian import make_tanh_gaussian_actor
from manipagents.modules.critics import QEnsemble, QNetwork

OBS = ("observation", "state")
SHAPES = {OBS: (2,)}
A = 2
GAMMA = 0.9

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


class PointMass(torch.distributions.Distribution):
    """Samples ``loc``; ``log_prob(x) = log_density - ||x - loc||^2`` (so ``log_density`` at its samples)."""

    arg_constraints: dict = {}  # noqa: RUF012
    has_rsample = True

    def __init__(self, loc, log_density):
        self.loc, self.log_density = loc, log_density.squeeze(-1)
        super().__init__(batch_shape=loc.shape[:-1], event_shape=loc.shape[-1:], validate_args=False)

    def rsample(self, sample_shape=()):
        return self.loc.expand(*sample_shape, *self.loc.shape)

    def log_prob(self, value):
        return self.log_density - (value - self.loc).square().sum(-1)


class PointMassHead(nn.Module):
    """``loc = tanh(s @ W^T)``, ``log_density = s . v + c``."""

    def __init__(self):
        super().__init__()
        self.loc = nn.Linear(2, A, bias=False)
        self.log_density = nn.Linear(2, 1)
        with torch.no_grad():
            self.loc.weight.copy_(torch.tensor([[0.5, -1.0], [1.5, 0.3]]))
            self.log_density.weight.copy_(torch.tensor([[1.0, -0.5]]))
            self.log_density.bias.fill_(0.7)

    def forward(self, state):
        return torch.tanh(self.loc(state)), self.log_density(state)

    def loc_of(self, state):
        return torch.tanh(self.loc(state)).detach()

    def density_of(self, state):
        return self.log_density(state).squeeze(-1).detach()


def point_mass_actor(key=OBS):
    head = PointMassHead()
    actor = ProbabilisticActor(
        TensorDictModule(head, in_keys=[key], out_keys=["loc", "log_density"]),
        in_keys=["loc", "log_density"],
        distribution_class=PointMass,
    )
    return actor, head


def linear_critic(weight, bias=0.0, key=OBS):
    """``Q(s, a) = weight . [s, a] + bias``."""
    critic = QNetwork({key: (2,)}, A, hidden_dims=())
    with torch.no_grad():
        critic.mlp[0].weight.copy_(torch.tensor([weight]))
        critic.mlp[0].bias.fill_(bias)
    return critic


STATE_ONLY = ([1.0, -0.5, 0.0, 0.0], 0.2), ([-0.3, 0.8, 0.0, 0.0], -0.1)
WITH_ACTION = ([1.0, -0.5, 0.7, -1.2], 0.2), ([-0.3, 0.8, -0.4, 0.9], -0.1)


def make_batch(n=4, seed=0, key=OBS):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            key: torch.randn(n, 2, generator=g),
            "action": torch.rand(n, A, generator=g) * 2 - 1,
            ("next", key): torch.randn(n, 2, generator=g),
            ("next", "reward"): torch.rand(n, 1, generator=g),
            ("next", "terminated"): torch.tensor([[False], [True], [False], [False]])[:n],
        },
        batch_size=[n],
    )


def make_loss(critics=STATE_ONLY, key=OBS, **kwargs):
    actor, head = point_mass_actor(key)
    ensemble = QEnsemble([linear_critic(w, b, key) for w, b in critics])
    options = {"gamma": GAMMA, "num_random": 3}
    options.update(kwargs)
    return CQLLoss(actor, ensemble, **options), head, ensemble


def q_value(weight, bias, state, action):
    w = torch.tensor(weight)
    return state @ w[:2] + action @ w[2:] + bias


def test_conservative_term_logsumexp_over_3m_actions_at_s():
    """Action-independent critics g_j(s): the 3M-term log-sum-exp has the closed form
    ``g_j(s) + log(M 2^A + M exp(-l(s)) + M exp(-l(s')))``."""
    m = 3
    loss, head, _ = make_loss(num_random=m)
    data = make_batch()
    out = loss(data)
    s, s_next = data[OBS], data[("next", *OBS)]
    lp, lp_next = head.density_of(s), head.density_of(s_next)
    expected = []
    for weight, bias in STATE_ONLY:
        g = q_value(weight, bias, s, torch.zeros(4, A))
        lse = g + torch.log(m * 2.0**A + m * torch.exp(-lp) + m * torch.exp(-lp_next))
        expected.append(lse.mean() - g.mean())
    expected = torch.stack(expected)
    torch.testing.assert_close(out["conservative_term"], expected.mean())


def test_proposals_uniform_box_and_policy_samples_with_detached_log_densities():
    m = 2000
    loss, head, _ = make_loss(num_random=m)
    data = make_batch()
    current = loss._distribution(data)
    following = loss._distribution(data["next"])
    proposals, log_densities = loss._proposal_actions(current, following, data["action"])
    assert proposals.shape == (4, 3 * m, A) and log_densities.shape == (4, 3 * m)
    assert not proposals.requires_grad and not log_densities.requires_grad
    uniform = proposals[:, :m]
    assert uniform.abs().max() <= 1.0
    assert abs(uniform.mean()) < 0.03 and abs(uniform.var() - 1.0 / 3.0) < 0.02
    torch.testing.assert_close(log_densities[:, :m], torch.full((4, m), A * math.log(0.5)))
    torch.testing.assert_close(proposals[:, m : 2 * m], head.loc_of(data[OBS]).unsqueeze(1).expand(4, m, A))
    torch.testing.assert_close(proposals[:, 2 * m :], head.loc_of(data[("next", *OBS)]).unsqueeze(1).expand(4, m, A))
    torch.testing.assert_close(log_densities[:, m : 2 * m], head.density_of(data[OBS]).unsqueeze(1).expand(4, m))
    torch.testing.assert_close(
        log_densities[:, 2 * m :], head.density_of(data[("next", *OBS)]).unsqueeze(1).expand(4, m)
    )


def fixed_proposals(monkeypatch, loss, n=4, m=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    proposals = torch.rand(n, 3 * m, A, generator=g) * 2 - 1
    log_densities = torch.randn(n, 3 * m, generator=g)
    monkeypatch.setattr(loss, "_proposal_actions", lambda current, following, action: (proposals, log_densities))
    return proposals, log_densities


def paper_equation(data, proposals, log_densities, head, threshold, alpha_prime, alpha=1.0, deterministic=True):
    """Independent loop implementation of the critic objective (robomimic App. C.3 / ``CQL._train_critic_on_batch``)."""
    s, a, s_next = data[OBS], data["action"], data[("next", *OBS)]
    r, done = data["next", "reward"].squeeze(-1), data["next", "terminated"].float().squeeze(-1)
    next_action = head.loc_of(s_next)
    next_q = torch.stack([q_value(w, b, s_next, next_action) for w, b in WITH_ACTION]).min(0).values
    if not deterministic:
        next_q = next_q - alpha * head.density_of(s_next)
    y = r + (1 - done) * GAMMA * next_q
    loss, terms = 0.0, []
    for weight, bias in WITH_ACTION:
        lse = []
        for i in range(len(s)):
            values = [
                q_value(weight, bias, s[i], proposals[i, k]) - log_densities[i, k] for k in range(proposals.shape[1])
            ]
            lse.append(torch.log(torch.stack(values).exp().sum()))
        q_data = q_value(weight, bias, s, a)
        term = torch.stack(lse).mean() - q_data.mean()
        terms.append(term)
        loss = loss + (q_data - y).square().mean() + alpha_prime * (term - threshold)
    return loss, torch.stack(terms), y


@pytest.mark.parametrize("deterministic", [True, False])
def test_critic_objective_matches_the_paper_equation(monkeypatch, deterministic):
    loss, head, _ = make_loss(WITH_ACTION, deterministic_backup=deterministic, lagrange_threshold=5.0)
    with torch.no_grad():
        loss.log_alpha_prime.fill_(math.log(2.0))
        loss.log_alpha.fill_(math.log(0.3))
    proposals, log_densities = fixed_proposals(monkeypatch, loss)
    data = make_batch()
    out = loss(data)
    expected, terms, y = paper_equation(data, proposals, log_densities, head, 5.0, 2.0, 0.3, deterministic)
    torch.testing.assert_close(out["loss_qvalue"], expected)
    torch.testing.assert_close(out["conservative_term"], terms.mean())
    torch.testing.assert_close(out["q_target"], y.mean())


def test_fixed_weight_variant_without_lagrange(monkeypatch):
    loss, head, _ = make_loss(WITH_ACTION, lagrange_threshold=None, cql_weight=4.0)
    proposals, log_densities = fixed_proposals(monkeypatch, loss)
    data = make_batch()
    out = loss(data)
    assert "loss_alpha_prime" not in out
    torch.testing.assert_close(out["loss_qvalue"], paper_equation(data, proposals, log_densities, head, 0.0, 4.0)[0])


def test_alpha_prime_gradient_sign_and_magnitude(monkeypatch):
    for threshold in (0.0, 50.0):  # the term (about 2.6) above and below; 0 still runs the dual
        loss, head, _ = make_loss(WITH_ACTION, lagrange_threshold=threshold)
        with torch.no_grad():
            loss.log_alpha_prime.fill_(math.log(2.0))
        proposals, log_densities = fixed_proposals(monkeypatch, loss)
        data = make_batch()
        out = loss(data)
        _, terms, _ = paper_equation(data, proposals, log_densities, head, threshold, 2.0)
        out["loss_alpha_prime"].backward()
        expected = -2.0 * (terms.mean() - threshold)
        torch.testing.assert_close(loss.log_alpha_prime.grad, expected)
        # descent raises alpha' while the term exceeds the threshold and lowers it below
        assert (loss.log_alpha_prime.grad < 0) == bool(terms.mean() > threshold)


def test_negative_lagrange_threshold_switches_the_dual_off_as_robomimic(monkeypatch):
    """robomimic 0.3.0 tunes the conservative weight only for `target_q_gap >= 0`; below it uses the fixed
    `cql_weight` with a zero gap, as `lagrange_threshold=None` does here."""
    loss, head, _ = make_loss(WITH_ACTION, lagrange_threshold=-2.0, cql_weight=4.0)
    assert not loss.with_lagrange and "loss_alpha_prime" not in loss.out_keys
    assert not [name for name, _ in loss.named_parameters() if "alpha_prime" in name]
    proposals, log_densities = fixed_proposals(monkeypatch, loss)
    data = make_batch()
    out = loss(data)
    assert "loss_alpha_prime" not in out.keys()
    torch.testing.assert_close(out["alpha_prime"], torch.tensor(4.0))
    torch.testing.assert_close(out["loss_qvalue"], paper_equation(data, proposals, log_densities, head, 0.0, 4.0)[0])


@pytest.mark.parametrize("alpha_init", [1.0, 0.2])
def test_target_entropy_none_keeps_alpha_fixed_as_robomimic(monkeypatch, alpha_init):
    """robomimic 0.3.0 tunes the entropy weight only when `target_entropy` is not None; otherwise alpha stays
    exp(0) = 1 in the actor loss and in the non-deterministic backup. Here it stays at `alpha_init`."""
    loss, head, _ = make_loss(WITH_ACTION, target_entropy=None, alpha_init=alpha_init, deterministic_backup=False)
    assert not loss.automatic_entropy_tuning and "loss_alpha" not in loss.out_keys
    assert all(p is not loss.log_alpha for p in loss.parameters()) and "log_alpha" in loss.state_dict()
    proposals, log_densities = fixed_proposals(monkeypatch, loss)
    data = make_batch()
    out = loss(data)
    assert "loss_alpha" not in out.keys()
    torch.testing.assert_close(out["alpha"], torch.tensor(alpha_init))
    s = data[OBS]
    min_q = torch.stack([q_value(w, b, s, head.loc_of(s)) for w, b in WITH_ACTION]).min(0).values
    torch.testing.assert_close(out["loss_actor"], (alpha_init * head.density_of(s) - min_q).mean())
    expected, _, y = paper_equation(data, proposals, log_densities, head, 5.0, 1.0, alpha_init, deterministic=False)
    torch.testing.assert_close(out["q_target"], y.mean())
    torch.testing.assert_close(out["loss_qvalue"], expected)
    # a step over every parameter leaves alpha where it was
    optimizer = torch.optim.Adam(loss.parameters(), lr=0.1)
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    optimizer.step()
    torch.testing.assert_close(loss.log_alpha.exp(), torch.tensor(alpha_init))


def test_target_entropy_auto_tunes_alpha_and_a_number_sets_the_target():
    data = make_batch()
    for target_entropy, h_target in (("auto", -A), (-0.5, -0.5)):
        loss, head, _ = make_loss(WITH_ACTION, target_entropy=target_entropy)
        assert loss.automatic_entropy_tuning and any(p is loss.log_alpha for p in loss.parameters())
        out = loss(data)
        out["loss_alpha"].backward()
        torch.testing.assert_close(loss.log_alpha.grad, -(head.density_of(data[OBS]) + h_target).mean())
    with pytest.raises(ValueError, match="target_entropy must be 'auto', a number or None"):
        make_loss(target_entropy="default")


def test_alpha_prime_is_clamped():
    loss, _, _ = make_loss(max_alpha_prime=1e6)
    with torch.no_grad():
        loss.log_alpha_prime.fill_(math.log(1e8))
    out = loss(make_batch())
    torch.testing.assert_close(out["alpha_prime"], torch.tensor(1e6))
    out["loss_alpha_prime"].backward()
    assert loss.log_alpha_prime.grad == 0


def test_alpha_prime_scales_the_critic_gradient_of_the_conservative_term(monkeypatch):
    grads = {}
    for alpha_prime in (1.0, 3.0):
        loss, _, ensemble = make_loss(WITH_ACTION)
        with torch.no_grad():
            loss.log_alpha_prime.fill_(math.log(alpha_prime))
        proposals, log_densities = fixed_proposals(monkeypatch, loss)
        data = make_batch()
        loss(data)["loss_qvalue"].backward()
        grads[alpha_prime] = ensemble.params["mlp", "0", "weight"].grad.clone()
        ensemble.zero_grad()
        lse = torch.logsumexp(ensemble(data, proposals).squeeze(-1) - log_densities, -1)
        (lse.mean(-1) - ensemble(data, data["action"]).squeeze(-1).mean(-1)).sum().backward()
        term_grad = ensemble.params["mlp", "0", "weight"].grad.clone()
    torch.testing.assert_close(grads[3.0] - grads[1.0], 2.0 * term_grad)


def grad_owners(loss, term):
    groups = {
        "actor": list(loss.actor_network_params.values(True, True)),
        "critics": list(loss.qvalue_network_params.values(True, True)),
        "log_alpha": [loss.log_alpha],
        "log_alpha_prime": [loss.log_alpha_prime],
    }
    loss.zero_grad(set_to_none=True)
    term.backward(retain_graph=True)
    return {
        name for name, params in groups.items() if any(p.grad is not None and p.grad.abs().sum() > 0 for p in params)
    }


def test_each_term_reaches_only_its_parameters():
    actor = make_tanh_gaussian_actor(SHAPES, A, hidden_dims=(8,))
    ensemble = QEnsemble([QNetwork(SHAPES, A, hidden_dims=(8,)) for _ in range(2)])
    loss = CQLLoss(actor, ensemble, num_random=4)
    out = loss(make_batch())
    assert grad_owners(loss, out["loss_actor"]) == {"actor"}
    assert grad_owners(loss, out["loss_qvalue"]) == {"critics"}
    assert grad_owners(loss, out["loss_alpha"]) == {"log_alpha"}
    assert grad_owners(loss, out["loss_alpha_prime"]) == {"log_alpha_prime"}


def test_actor_and_entropy_losses_known_values():
    loss, head, _ = make_loss(WITH_ACTION)
    with torch.no_grad():
        loss.log_alpha.fill_(math.log(0.5))
    data = make_batch()
    out = loss(data)
    s = data[OBS]
    lp, loc = head.density_of(s), head.loc_of(s)
    min_q = torch.stack([q_value(w, b, s, loc) for w, b in WITH_ACTION]).min(0).values
    torch.testing.assert_close(out["loss_actor"], (0.5 * lp - min_q).mean())
    torch.testing.assert_close(out["loss_alpha"], -(math.log(0.5) * (lp - A)).mean())
    out["loss_alpha"].backward()
    torch.testing.assert_close(loss.log_alpha.grad, -(lp - A).mean())


def test_bc_start_steps_replace_q_by_dataset_log_likelihood():
    loss, head, _ = make_loss(WITH_ACTION, bc_start_steps=2)
    data = make_batch()
    s, a = data[OBS], data["action"]
    lp, loc = head.density_of(s), head.loc_of(s)
    bc = (lp - (lp - (a - loc).square().sum(-1))).mean()
    min_q = torch.stack([q_value(w, b, s, loc) for w, b in WITH_ACTION]).min(0).values
    rl = (lp - min_q).mean()
    values = [loss(data)["loss_actor"] for _ in range(3)]
    torch.testing.assert_close(torch.stack(values), torch.stack([bc, bc, rl]))
    loss.eval()
    torch.testing.assert_close(loss(data)["loss_actor"], rl)  # evaluation calls do not count
    assert loss.num_updates == 3


def test_target_uses_target_critics_and_soft_update():
    loss, _, ensemble = make_loss(WITH_ACTION)
    updater = SoftUpdate(loss, tau=0.25)
    data = make_batch()
    before = loss(data)["q_target"]
    live = ensemble.params["mlp", "0", "weight"]
    target = loss.target_qvalue_network_params["params", "mlp", "0", "weight"]
    old_target = target.clone()
    with torch.no_grad():
        live.add_(1.0)
    torch.testing.assert_close(loss(data)["q_target"], before)
    updater.step()
    torch.testing.assert_close(target, 0.75 * old_target + 0.25 * live.detach())
    assert not torch.isclose(loss(data)["q_target"], before)


def test_differs_from_torchrl_cql_where_torchrl_is_wrong():
    """Same networks and batch: TorchRL 0.14.1's CQLLoss(with_lagrange=True) takes the log-sum-exp over 3 values per
    sampled action, scores pi(.|s') samples at s', leaves alpha' out of the critic's conservative term and lets
    loss_alpha_prime reach the critics. Ours matches the paper's equation (closed form for action-independent critics).
    (TorchRL's CQLLoss does not handle nested observation keys, hence the flat key.)"""
    m, key = 3, "observation"
    loss, head, ensemble = make_loss(STATE_ONLY, key, num_random=m, lagrange_threshold=5.0)
    torchrl_critics = []
    for weight, bias in STATE_ONLY:
        linear = nn.Linear(2, 1)
        with torch.no_grad():
            linear.weight.copy_(torch.tensor([weight[:2]]))
            linear.bias.fill_(bias)
        torchrl_critics.append(TensorDictModule(linear, in_keys=[key], out_keys=["state_action_value"]))
    reference = TorchRLCQLLoss(
        loss.actor_network,
        torchrl_critics,
        with_lagrange=True,
        lagrange_thresh=5.0,
        num_random=m,
        target_entropy=-float(A),
        loss_function="l2",
    )
    alpha_prime = 3.0
    with torch.no_grad():
        loss.log_alpha_prime.fill_(math.log(alpha_prime))
        reference.log_alpha_prime.fill_(math.log(alpha_prime))
    data = make_batch(key=key)
    s, s_next = data[key], data["next", key]
    lp, lp_next = head.density_of(s), head.density_of(s_next)

    # conservative term per critic
    ours, theirs = [], []
    for weight, bias in STATE_ONLY:
        g, g_next = q_value(weight, bias, s, torch.zeros(4, A)), q_value(weight, bias, s_next, torch.zeros(4, A))
        ours.append((g + torch.log(m * 2.0**A + m * torch.exp(-lp) + m * torch.exp(-lp_next))).mean() - g.mean())
        three = torch.log(torch.exp(g + A * math.log(2)) + torch.exp(g_next - lp_next) + torch.exp(g - lp))
        theirs.append(three.mean() - g.mean())
    ours, theirs = torch.stack(ours), torch.stack(theirs)
    out = loss(data)
    torch.testing.assert_close(out["conservative_term"], ours.mean())
    td = data.clone()
    reference.q_loss(td)
    loss_cql, _ = reference.cql_loss(td)
    torch.testing.assert_close(loss_cql, theirs.sum())
    assert not torch.allclose(ours, theirs)

    # Lagrange dual: alpha' gradient and what the dual loss reaches
    alpha_prime_loss, _ = reference.alpha_prime_loss(td)
    alpha_prime_loss.backward(retain_graph=True)
    torch.testing.assert_close(reference.log_alpha_prime.grad, -alpha_prime * (theirs.mean() - 5.0))
    assert reference.qvalue_network_params["module", "weight"].grad.abs().sum() > 0  # the dual loss reaches the critics
    out["loss_alpha_prime"].backward(retain_graph=True)
    torch.testing.assert_close(loss.log_alpha_prime.grad, -alpha_prime * (ours.mean() - 5.0))
    assert ensemble.params["mlp", "0", "weight"].grad is None

    # critics' conservative gradient: TorchRL's ignores alpha'; ours is alpha' * dC/dtheta. With respect to the state
    # weights dC/dtheta = 0 here, because the paper's term only penalises how Q varies over actions; TorchRL's does
    # not vanish since it scores the pi(.|s') samples at s'.
    def torchrl_conservative_grad(value):
        with torch.no_grad():
            reference.log_alpha_prime.fill_(math.log(value))
        reference.zero_grad()
        batch = data.clone()
        reference.q_loss(batch)
        reference.cql_loss(batch)[0].backward()
        return reference.qvalue_network_params["module", "weight"].grad.clone()

    torchrl_grad = torchrl_conservative_grad(alpha_prime)
    assert torchrl_grad.abs().sum() > 0
    torch.testing.assert_close(torchrl_conservative_grad(1.0), torchrl_grad)

    def our_qvalue_grad(value):
        with torch.no_grad():
            loss.log_alpha_prime.fill_(math.log(value))
        ensemble.zero_grad()
        loss(data)["loss_qvalue"].backward()
        return ensemble.params["mlp", "0", "weight"].grad.clone()

    ours_3, ours_1 = our_qvalue_grad(alpha_prime), our_qvalue_grad(1.0)
    torch.testing.assert_close(ours_3[..., :2], ours_1[..., :2])  # state weights: TD gradient only
    assert (ours_3[..., 2:] - ours_1[..., 2:]).abs().sum() > 0  # action weights: alpha' scales the conservative part


def test_critic_ranks_dataset_actions_above_random_ones():
    """Offline bandit (7-d actions, Lagrange tau = 5): after training, Q(s, a_data) > Q(s, a_uniform).

    Without the conservative term (``lagrange_threshold=None, cql_weight=0``) the same run ranks the best of 20
    uniform actions above the dataset action in almost every state."""
    torch.manual_seed(0)
    shapes, action_dim = {OBS: (2,)}, 7
    mixing = torch.randn(2, action_dim)

    def sample(n):
        s = torch.rand(n, 2) * 2 - 1
        a = (0.6 * torch.tanh(s @ mixing) + 0.05 * torch.randn(n, action_dim)).clamp(-1, 1)
        return TensorDict(
            {
                OBS: s,
                "action": a,
                ("next", *OBS): s,
                ("next", "reward"): torch.ones(n, 1),
                ("next", "terminated"): torch.ones(n, 1, dtype=torch.bool),
            },
            batch_size=[n],
        )

    actor = make_tanh_gaussian_actor(shapes, action_dim, hidden_dims=(64, 64))
    ensemble = QEnsemble([QNetwork(shapes, action_dim, hidden_dims=(64, 64)) for _ in range(2)])
    loss = CQLLoss(actor, ensemble)
    updater = SoftUpdate(loss, tau=5e-3)
    critic_optim = torch.optim.Adam([*loss.qvalue_network_params.values(True, True), loss.log_alpha_prime], lr=1e-3)
    actor_optim = torch.optim.Adam([*loss.actor_network_params.values(True, True), loss.log_alpha], lr=3e-4)
    for _ in range(100):
        out = loss(sample(256))
        critic_optim.zero_grad()
        actor_optim.zero_grad()
        (out["loss_qvalue"] + out["loss_alpha_prime"] + out["loss_actor"] + out["loss_alpha"]).backward()
        critic_optim.step()
        actor_optim.step()
        updater.step()
    test = sample(500)
    with torch.no_grad():
        q_data = ensemble(test, test["action"], member=0)
        q_random = ensemble(test, torch.rand(500, 20, action_dim) * 2 - 1, member=0)
    assert (q_data > q_random.max(-2).values).float().mean() > 0.9
