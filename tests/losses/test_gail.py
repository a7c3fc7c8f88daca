"""GAIL discriminator loss, GAIL reward and hybrid reward (Zhu et al. 2018, Sec. III-B, Eq. 1, Eq. 2)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import GAILLoss

from manipagents.losses import GAILDiscriminatorLoss, HybridReward, gail_reward
from manipagents.modules import Discriminator

OBJECT = ("observation", "object")
ARM = ("observation", "robot0_eef_pos")


def _softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


class LogitStub(TensorDictModule):
    """`disc_logit = x + bias`: hand-set logits read from the entry `"x"`, with one parameter for gradients."""

    def __init__(self) -> None:
        super().__init__(_AddBias(), in_keys=["x"], out_keys=["disc_logit"])


class _AddBias(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.bias


def _logit_batches(expert: list[float], policy: list[float]) -> TensorDict:
    def side(values: list[float]) -> TensorDict:
        return TensorDict({"x": torch.tensor(values).unsqueeze(-1)}, [len(values)])

    return TensorDict(expert=side(expert), policy=side(policy), batch_size=[])


def _object_batches(n_expert: int, policy_shape: tuple[int, ...], *, action: bool = False) -> TensorDict:
    def side(*shape: int) -> TensorDict:
        entries = {OBJECT: torch.randn(*shape, 10), ARM: torch.randn(*shape, 3)}
        if action:
            entries["action"] = torch.randn(*shape, 7)
        return TensorDict(entries, list(shape))

    return TensorDict(expert=side(n_expert), policy=side(*policy_shape), batch_size=[])


# ---------------------------------------------------------------- the GAIL reward


def test_gail_reward_on_hand_set_logits():
    logits = torch.tensor([-3.0, 0.0, 2.0, 9.9, 10.5, 15.0])
    expected = [_softplus(-3.0), math.log(2.0), _softplus(2.0), _softplus(9.9), 10.0, 10.0]
    torch.testing.assert_close(gail_reward(logits), torch.tensor(expected))
    assert gail_reward(torch.tensor(12.0), clip=None).item() == pytest.approx(_softplus(12.0))


def test_gail_reward_equals_minus_log_one_minus_d_where_that_is_representable():
    logits = torch.linspace(-8, 8, 33, dtype=torch.float64)
    torch.testing.assert_close(gail_reward(logits, clip=None), -torch.log1p(-torch.sigmoid(logits)))


def test_gail_reward_is_stable_where_d_rounds_to_zero_or_one():
    logits = torch.tensor([-50.0, -30.0, 30.0, 50.0], requires_grad=True)
    naive = -torch.log(1 - torch.sigmoid(logits.detach()))
    assert naive[0] == 0 and torch.isinf(naive[-1])  # D near 0 loses every digit, D near 1 overflows
    unclipped = gail_reward(logits, clip=None)
    torch.testing.assert_close(unclipped[:2], torch.exp(logits[:2].detach()), rtol=1e-6, atol=0)
    torch.testing.assert_close(unclipped[2:], logits[2:].detach())
    clipped = gail_reward(logits)
    torch.testing.assert_close(clipped, torch.tensor([math.exp(-50.0), math.exp(-30.0), 10.0, 10.0]))
    clipped.sum().backward()
    assert torch.isfinite(logits.grad).all() and torch.all(logits.grad[2:] == 0)  # the clip holds the reward


def test_gail_reward_rejects_a_non_positive_clip():
    with pytest.raises(ValueError, match="clip must be positive"):
        gail_reward(torch.zeros(2), clip=0.0)


# ---------------------------------------------------------------- the discriminator loss


def test_bce_from_logits_on_hand_set_values():
    loss = GAILDiscriminatorLoss(LogitStub())
    out = loss(_logit_batches([2.0, -1.0], [0.5, -3.0, 1.0]))
    expected = (_softplus(-2.0) + _softplus(1.0)) / 2 + (_softplus(0.5) + _softplus(-3.0) + _softplus(1.0)) / 3
    assert out["loss_discriminator"].item() == pytest.approx(expected, rel=1e-6)
    assert out["expert_accuracy"].item() == pytest.approx(0.5)
    assert out["policy_accuracy"].item() == pytest.approx(1 / 3)
    assert out["expert_d_mean"].item() == pytest.approx((_sigmoid(2.0) + _sigmoid(-1.0)) / 2, rel=1e-6)
    assert out["policy_d_mean"].item() == pytest.approx((_sigmoid(0.5) + _sigmoid(-3.0) + _sigmoid(1.0)) / 3, rel=1e-6)
    assert set(out.keys()) == set(loss.out_keys)


def test_bce_is_exact_and_keeps_its_gradient_at_logit_50():
    stub = LogitStub()
    loss = GAILDiscriminatorLoss(stub)
    out = loss(_logit_batches([-50.0, 50.0], [50.0, -50.0]))  # one confident mistake on each side
    assert out["loss_discriminator"].item() == pytest.approx(50.0 / 2 + 50.0 / 2, rel=1e-6)
    out["loss_discriminator"].backward()
    # d/db = mean(sigmoid(l_E) - 1) + mean(sigmoid(l_pi)) = -1/2 + 1/2 with every term finite
    grad = torch.autograd.grad(loss(_logit_batches([-50.0], [-50.0]))["loss_discriminator"], stub.module.bias)[0]
    assert grad.item() == pytest.approx(-1.0, abs=1e-6)
    assert torch.isfinite(stub.module.bias.grad)


def test_gradient_penalty_of_a_linear_discriminator_is_known():
    # logit = w . [a, x] + b has input gradient w everywhere: penalty (||w|| - 1)^2 for any interpolate
    disc = Discriminator({OBJECT: (10,)}, action_dim=7, hidden_dims=())
    with torch.no_grad():
        weight = torch.zeros(17)
        weight[0], weight[7] = 3.0, 4.0  # one action weight and one object weight: the norm spans both inputs
        disc.mlp[0].weight.copy_(weight)
    loss = GAILDiscriminatorLoss(disc, gradient_penalty_coeff=10.0)
    out = loss(_object_batches(8, (2, 3), action=True))
    assert out["loss_gradient_penalty"].item() == pytest.approx(10.0 * (5.0 - 1.0) ** 2, rel=1e-5)
    out["loss_gradient_penalty"].backward()
    expected = 10.0 * 2 * (5.0 - 1.0) * weight / 5.0  # d/dw of 10 (||w|| - 1)^2
    torch.testing.assert_close(disc.mlp[0].weight.grad.squeeze(0), expected)


def test_gradient_penalty_matches_a_per_sample_jacobian():
    disc = Discriminator({OBJECT: (10,)}, action_dim=7, hidden_dims=(16, 8))
    loss = GAILDiscriminatorLoss(disc, gradient_penalty_coeff=1.0)
    batches = _object_batches(5, (7,), action=True)
    torch.manual_seed(3)
    value = loss.gradient_penalty(loss._inputs(batches, "expert"), loss._inputs(batches, "policy"))
    torch.manual_seed(3)
    eps = torch.rand(5, 1)
    expert, policy = batches["expert"][:5], batches["policy"][:5]
    norms = []
    for i in range(5):
        a = (eps[i] * expert["action"][i] + (1 - eps[i]) * policy["action"][i]).requires_grad_(True)
        x = (eps[i] * expert[OBJECT][i] + (1 - eps[i]) * policy[OBJECT][i]).requires_grad_(True)
        logit = disc.mlp(torch.cat([a, x]))
        grads = torch.autograd.grad(logit.sum(), (a, x))
        norms.append(torch.cat(grads).norm())
    expected = torch.stack([(n - 1) ** 2 for n in norms]).mean()
    torch.testing.assert_close(value, expected)


def test_entropy_bonus_on_hand_set_logits():
    loss = GAILDiscriminatorLoss(LogitStub(), entropy_coeff=0.1)
    out = loss(_logit_batches([0.0, 2.0], [-1.0]))

    def entropy(logit: float) -> float:
        p = _sigmoid(logit)
        return -p * math.log(p) - (1 - p) * math.log(1 - p)

    expected = (entropy(0.0) + entropy(2.0) + entropy(-1.0)) / 3
    assert out["entropy"].item() == pytest.approx(expected, rel=1e-6)
    assert out["loss_entropy"].item() == pytest.approx(-0.1 * expected, rel=1e-6)
    assert set(out.keys()) == set(loss.out_keys)


@pytest.mark.parametrize("gp, entropy", [(0.0, 0.0), (10.0, 0.0), (0.0, 0.01), (10.0, 0.01)])
def test_out_keys_and_in_keys(gp, entropy):
    loss = GAILDiscriminatorLoss(Discriminator({OBJECT: (10,)}), gradient_penalty_coeff=gp, entropy_coeff=entropy)
    out = loss(_object_batches(6, (6,)))
    assert sorted(out.keys()) == sorted(loss.out_keys)
    assert ("loss_gradient_penalty" in out.keys()) == bool(gp) and ("loss_entropy" in out.keys()) == bool(entropy)
    assert all(not value.requires_grad for key, value in out.items() if not key.startswith("loss_"))
    assert loss.in_keys == [("expert", *OBJECT), ("policy", *OBJECT)]


def test_only_discriminator_parameters_get_gradients():
    disc = Discriminator({OBJECT: (10,)}, action_dim=7)
    policy_net = nn.Linear(10, 7)
    batches = _object_batches(6, (6,), action=True)
    for side in ("expert", "policy"):
        batches[side][ARM].requires_grad_(True)
    batches["policy"]["action"] = policy_net(batches["policy"][OBJECT])  # actions that carry the policy's graph
    loss = GAILDiscriminatorLoss(disc, gradient_penalty_coeff=10.0, entropy_coeff=0.01)
    out = loss(batches)
    output_bias = disc.mlp[-1].bias  # shifts the logit, not its input gradient: the penalty cannot reach it
    for name in ("loss_discriminator", "loss_gradient_penalty", "loss_entropy"):
        disc.zero_grad()
        out[name].backward(retain_graph=True)
        reached = {p for p in disc.parameters() if p.grad is not None and p.grad.abs().sum() > 0}
        expected = set(disc.parameters()) - ({output_bias} if name == "loss_gradient_penalty" else set())
        assert reached == expected, name
    assert all(p.grad is None for p in policy_net.parameters())
    assert batches["expert"][ARM].grad is None and batches["policy"][ARM].grad is None


def test_masked_arm_features_do_not_change_the_loss():
    loss = GAILDiscriminatorLoss(Discriminator({OBJECT: (10,)}))
    batches = _object_batches(6, (2, 3))
    changed = batches.clone()
    changed["expert"][ARM] = torch.randn(6, 3) * 100
    changed["policy"][ARM] = torch.randn(2, 3, 3) * 100
    assert torch.equal(loss(batches)["loss_discriminator"], loss(changed)["loss_discriminator"])


def test_set_keys_renames_the_batches():
    loss = GAILDiscriminatorLoss(Discriminator({OBJECT: (10,)}))
    loss.set_keys(expert="demo", policy="rollout")
    batches = _object_batches(4, (4,))
    renamed = TensorDict(demo=batches["expert"], rollout=batches["policy"], batch_size=[])
    assert loss.in_keys == [("demo", *OBJECT), ("rollout", *OBJECT)]
    torch.testing.assert_close(
        loss(renamed)["loss_discriminator"],
        GAILDiscriminatorLoss(loss.discriminator)(batches)["loss_discriminator"],
    )


def test_bad_input_is_named():
    loss = GAILDiscriminatorLoss(Discriminator({OBJECT: (10,)}))
    batches = _object_batches(4, (4,))
    batches["expert"] = batches["expert"].exclude(OBJECT)
    with pytest.raises(KeyError, match=r"expert batch lacks \[\('observation', 'object'\)\].*robot0_eef_pos"):
        loss(batches)
    with pytest.raises(KeyError, match="policy batch as a sub-TensorDict at 'policy'"):
        loss(TensorDict(expert=_object_batches(4, (4,))["expert"], batch_size=[]))
    with pytest.raises(ValueError, match="gradient_penalty_coeff must be non-negative, got -1"):
        GAILDiscriminatorLoss(loss.discriminator, gradient_penalty_coeff=-1)


# ---------------------------------------------------------------- against TorchRL's GAILLoss


def _torchrl_pair(disc: Discriminator) -> GAILLoss:
    """TorchRL's loss on the same network, turned into probabilities as `GAILLoss` expects."""
    probabilities = TensorDictSequential(disc, TensorDictModule(torch.sigmoid, ["disc_logit"], ["d_logits"]))
    return GAILLoss(probabilities)


def _flat_and_nested(n: int) -> tuple[TensorDict, TensorDict]:
    obs_e, act_e, obs_p, act_p = torch.randn(n, 5), torch.randn(n, 2), torch.randn(n, 5), torch.randn(n, 2)
    flat = TensorDict(
        {"observation": obs_e, "action": act_e, "collector_observation": obs_p, "collector_action": act_p}, [n]
    )
    nested = TensorDict(
        expert=TensorDict({"observation": obs_e, "action": act_e}, [n]),
        policy=TensorDict({"observation": obs_p, "action": act_p}, [n]),
        batch_size=[],
    )
    return flat, nested


def _grads(module: nn.Module) -> list[torch.Tensor]:
    grads = [p.grad.clone() for p in module.parameters()]
    module.zero_grad()
    return grads


def test_equals_torchrl_gail_loss_for_moderate_logits():
    disc = Discriminator({"observation": (5,)}, action_dim=2)
    theirs, ours = _torchrl_pair(disc), GAILDiscriminatorLoss(disc)
    flat, nested = _flat_and_nested(32)
    loss_theirs, loss_ours = theirs(flat)["loss"], ours(nested)["loss_discriminator"]
    torch.testing.assert_close(loss_ours, loss_theirs)
    loss_theirs.backward()
    grads_theirs = _grads(disc)
    loss_ours.backward()
    for g_ours, g_theirs in zip(_grads(disc), grads_theirs):
        torch.testing.assert_close(g_ours, g_theirs)


def test_differs_from_torchrl_where_the_sigmoid_saturates():
    # a discriminator that is confidently wrong on the policy batch: logit 50 everywhere
    disc = Discriminator({"observation": (5,)}, action_dim=2)
    with torch.no_grad():
        disc.mlp[-1].weight.zero_()
        disc.mlp[-1].bias.fill_(50.0)
    theirs, ours = _torchrl_pair(disc), GAILDiscriminatorLoss(disc)
    flat, nested = _flat_and_nested(8)
    loss_theirs, loss_ours = theirs(flat)["loss"], ours(nested)["loss_discriminator"]
    assert loss_ours.item() == pytest.approx(50.0, rel=1e-6)  # exact: softplus(50) on the policy side
    assert loss_theirs.item() == pytest.approx(100.0)  # log(1 - 1) clamped at -100 by BCELoss
    loss_theirs.backward()
    assert disc.mlp[-1].bias.grad.item() == 0.0  # saturated: the wrong discriminator would never recover
    disc.zero_grad()
    loss_ours.backward()
    assert disc.mlp[-1].bias.grad.item() == pytest.approx(1.0, abs=1e-6)  # sigmoid(50) - 0 on the policy side


# ---------------------------------------------------------------- the hybrid reward


class _Unusable(TensorDictModule):
    """A discriminator that fails when evaluated."""

    def __init__(self) -> None:
        super().__init__(lambda x: pytest.fail("the discriminator was evaluated"), ["x"], ["disc_logit"])


def _transitions() -> TensorDict:
    return TensorDict(
        {
            "x": torch.tensor([[-50.0], [0.0], [3.0], [50.0]]),
            ("next", "x"): torch.zeros(4, 1),
            ("next", "reward"): torch.tensor([[1.0], [2.0], [0.0], [0.5]]),
        },
        [4],
    )


GAIL_TERMS = torch.tensor([[math.exp(-50.0)], [math.log(2.0)], [_softplus(3.0)], [10.0]])
TASK = torch.tensor([[1.0], [2.0], [0.0], [0.5]])


@pytest.mark.parametrize("lam", [0.0, 0.5, 1.0])
def test_hybrid_reward_on_hand_values(lam):
    disc = _Unusable() if lam == 0 else LogitStub()
    out = HybridReward(disc, lam=lam)(_transitions())["next"]
    torch.testing.assert_close(out["reward_task"], TASK)
    torch.testing.assert_close(out["reward_gail"], GAIL_TERMS if lam else torch.zeros(4, 1))
    torch.testing.assert_close(out["reward"], lam * GAIL_TERMS + (1 - lam) * TASK)


def test_hybrid_reward_at_half_is_the_mean_of_the_terms():
    out = HybridReward(LogitStub())(_transitions())["next"]
    expected = [(math.exp(-50.0) + 1.0) / 2, (math.log(2.0) + 2.0) / 2, _softplus(3.0) / 2, (10.0 + 0.5) / 2]
    torch.testing.assert_close(out["reward"].squeeze(-1), torch.tensor(expected))


def test_lam_zero_needs_no_discriminator():
    out = HybridReward(None, lam=0.0)(_transitions())
    torch.testing.assert_close(out["next", "reward"], TASK)
    with pytest.raises(ValueError, match="lam = 0.5 weights the GAIL reward"):
        HybridReward(None, lam=0.5)


@pytest.mark.parametrize("lam", [-0.1, 1.5, float("nan")])
def test_lam_outside_the_unit_interval_is_rejected(lam):
    with pytest.raises(ValueError, match=f"got {lam}"):
        HybridReward(LogitStub(), lam=lam)


def test_scoring_twice_keeps_the_task_reward():
    reward = HybridReward(LogitStub(), lam=0.5)
    once = reward(_transitions())
    twice = reward(once.clone())
    torch.testing.assert_close(twice["next", "reward_task"], TASK)
    torch.testing.assert_close(twice["next", "reward"], once["next", "reward"])


def test_the_reward_scores_s_t_not_s_t_plus_1_and_has_no_gradient():
    disc = Discriminator({OBJECT: (10,)})
    reward = HybridReward(disc, lam=1.0)
    batch = TensorDict(
        {
            OBJECT: torch.randn(3, 5, 10),
            ("next", *OBJECT): torch.randn(3, 5, 10),
            ("next", "reward"): torch.zeros(3, 5, 1),
        },
        [3, 5],
    )
    first = reward(batch.clone())["next", "reward"]
    assert not first.requires_grad
    with torch.no_grad():
        expected = gail_reward(disc(batch.clone())["disc_logit"])
    torch.testing.assert_close(first, expected)
    other_next = batch.clone()
    other_next[("next", *OBJECT)] = torch.randn(3, 5, 10)
    torch.testing.assert_close(reward(other_next)["next", "reward"], first)


def test_missing_discriminator_key_is_named():
    batch = TensorDict({ARM: torch.zeros(4, 3), ("next", "reward"): torch.zeros(4, 1)}, [4])
    message = r"HybridReward: the discriminator reads \('observation', 'object'\).*robot0_eef_pos"
    with pytest.raises(KeyError, match=message):
        HybridReward(Discriminator({OBJECT: (10,)}))(batch)
    with pytest.raises(KeyError, match=r"task reward at \('next', 'reward'\)"):
        HybridReward(LogitStub())(_transitions().exclude(("next", "reward")))


def test_composes_as_a_replay_buffer_transform():
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=4, transform=HybridReward(LogitStub()))
    buffer.extend(_transitions())
    sample = buffer.sample()
    expected = 0.5 * gail_reward(sample["x"]) + 0.5 * sample["next", "reward_task"]
    torch.testing.assert_close(sample["next", "reward"], expected)
    assert "reward_gail" not in buffer.storage[:]["next"].keys()  # stored transitions keep the env's reward only


def test_composes_with_a_collector_on_lift():
    from torchrl.collectors import Collector

    from manipagents.envs import make_env

    env = make_env("Lift", num_envs=2, reward="staged", seed=0)
    disc = Discriminator({OBJECT: env.observation_spec[OBJECT].shape[-1:]})
    collector = Collector(env, None, frames_per_batch=8, total_frames=8, postproc=HybridReward(disc, lam=0.5))
    (batch,) = list(collector)
    collector.shutdown()
    with torch.no_grad():
        expected_gail = gail_reward(disc(batch.clone())["disc_logit"])
    torch.testing.assert_close(batch["next", "reward_gail"], expected_gail)
    torch.testing.assert_close(batch["next", "reward"], 0.5 * expected_gail + 0.5 * batch["next", "reward_task"])


# ---------------------------------------------------------------- learning


def _train(disc: Discriminator, expert_sampler, policy_sampler, steps: int = 300) -> tuple[float, float]:
    loss = GAILDiscriminatorLoss(disc)
    optim = torch.optim.Adam(disc.parameters(), lr=1e-3)
    for _ in range(steps):
        out = loss(TensorDict(expert=expert_sampler(128), policy=policy_sampler(128), batch_size=[]))
        optim.zero_grad()
        out["loss_discriminator"].backward()
        optim.step()
    with torch.no_grad():
        held_out = loss(TensorDict(expert=expert_sampler(4000), policy=policy_sampler(4000), batch_size=[]))
    return held_out["expert_accuracy"].item(), held_out["policy_accuracy"].item()


def _blob(object_mean: float, arm_mean: float):
    def sample(n: int) -> TensorDict:
        entries = {OBJECT: object_mean + 0.5 * torch.randn(n, 10), ARM: arm_mean + 0.5 * torch.randn(n, 3)}
        return TensorDict(entries, [n])

    return sample


def test_discriminator_separates_two_blobs_of_object_features():
    expert_acc, policy_acc = _train(Discriminator({OBJECT: (10,)}), _blob(0.5, 0.0), _blob(-0.5, 0.0))
    assert expert_acc > 0.95 and policy_acc > 0.95


def test_masked_discriminator_cannot_separate_blobs_that_differ_only_in_the_arm():
    expert, policy = _blob(0.0, 1.0), _blob(0.0, -1.0)
    expert_acc, policy_acc = _train(Discriminator({OBJECT: (10,)}), expert, policy)
    assert (expert_acc + policy_acc) / 2 < 0.6  # chance: the arm entries are never read
    expert_acc, policy_acc = _train(Discriminator({OBJECT: (10,), ARM: (3,)}), expert, policy)
    assert expert_acc > 0.95 and policy_acc > 0.95  # the unmasked control sees the difference
