import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss, KLPENPPOLoss
from torchrl.objectives.value import GAE, TD1Estimator

from manipagents.losses import AuxiliaryStateLoss, make_ppo_loss
from manipagents.modules import make_ppo_policy, make_privileged_value
from tests.modules.target_env import OBS_KEY, STATE_KEY, TargetEnv

IMAGE = ("observation", "images", "front")
OBJECT = ("observation", "object")


def _window(batch=3, steps=6, state_dim=4, seed=0):
    """A `[B, K]` window with a truncation in row 0 and a termination in row 1."""
    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(batch, steps, 1, dtype=torch.bool)
    terminated = done.clone()
    done[0, 2] = True  # truncated: bootstrap from its own next state
    done[1, 3] = terminated[1, 3] = True  # terminated: no bootstrap
    return TensorDict(
        {
            OBS_KEY: torch.randn(batch, steps, 3, generator=g),
            STATE_KEY: torch.randn(batch, steps, state_dim, generator=g),
            "is_init": torch.zeros(batch, steps, 1, dtype=torch.bool),
            "next": TensorDict(
                {
                    OBS_KEY: torch.randn(batch, steps, 3, generator=g),
                    STATE_KEY: torch.randn(batch, steps, state_dim, generator=g),
                    "reward": torch.randn(batch, steps, 1, generator=g),
                    "done": done,
                    "terminated": terminated,
                },
                [batch, steps],
            ),
        },
        [batch, steps],
    )


def _hand_k_step_returns(reward, value_next, done, terminated, gamma):
    """`G_t = sum_{i=t}^{e} gamma^{i-t} r_i + gamma^{e-t+1} V(s'_e) [not terminated at e]`, with `e` the
    first step at or after `t` that ends its episode, or the window's last step."""
    batch, steps = reward.shape
    out = torch.zeros(batch, steps)
    for b in range(batch):
        for t in range(steps):
            total, discount, i = 0.0, 1.0, t
            while True:
                total += discount * reward[b, i].item()
                discount *= gamma
                if done[b, i] or i == steps - 1:
                    if not terminated[b, i]:
                        total += discount * value_next[b, i].item()
                    break
                i += 1
            out[b, t] = total
    return out


def _policy_and_value(lstm_hidden=8):
    return make_ppo_policy({OBS_KEY: (3,)}, 2, lstm_hidden=lstm_hidden), make_privileged_value(4)


def test_factory_builds_torchrl_losses_with_the_chosen_estimator():
    policy, value = _policy_and_value()
    default = make_ppo_loss(policy, value)
    assert type(default) is KLPENPPOLoss and isinstance(default.value_estimator, TD1Estimator)
    assert default.tensor_keys.sample_log_prob == "sample_log_prob"
    clip = make_ppo_loss(policy, value, loss="clip", estimator="gae", lmbda=0.8, clip_epsilon=0.1)
    assert type(clip) is ClipPPOLoss and isinstance(clip.value_estimator, GAE)
    assert clip.value_estimator.lmbda == pytest.approx(0.8)
    assert clip._clip_bounds[1].item() == pytest.approx(torch.tensor(0.1).log1p().item())
    with pytest.raises(ValueError, match="unknown PPO loss 'ppo2'"):
        make_ppo_loss(policy, value, loss="ppo2")
    with pytest.raises(ValueError, match="unknown value estimator 'vtrace'"):
        make_ppo_loss(policy, value, estimator="vtrace")
    with pytest.raises(ValueError, match="gamma"):
        make_ppo_loss(policy, value, gamma=1.5)


def test_td1_estimator_gives_the_k_step_returns_of_a_hand_loop():
    policy, value = _policy_and_value()
    gamma = 0.9
    loss = make_ppo_loss(policy, value, gamma=gamma)
    data = _window()
    with torch.no_grad():
        loss.value_estimator(data)
        v = value(data.clone())["state_value"].squeeze(-1)
        v_next = value(data["next"].clone())["state_value"].squeeze(-1)
    nxt = data["next"]
    expected = _hand_k_step_returns(
        nxt["reward"].squeeze(-1), v_next, nxt["done"].squeeze(-1), nxt["terminated"].squeeze(-1), gamma
    )
    torch.testing.assert_close(data["value_target"].squeeze(-1), expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(data["advantage"].squeeze(-1), expected - v, atol=1e-5, rtol=1e-5)
    # the window start bootstraps with gamma^K, spelled out for row 2 (no episode end)
    r = nxt["reward"][2].squeeze(-1)
    k = r.shape[0]
    by_hand = sum(gamma**i * r[i] for i in range(k)) + gamma**k * v_next[2, -1]
    torch.testing.assert_close(data["value_target"][2, 0, 0], by_hand, atol=1e-5, rtol=1e-5)


def test_gae_estimator_matches_a_hand_loop():
    policy, value = _policy_and_value()
    gamma, lmbda = 0.9, 0.8
    loss = make_ppo_loss(policy, value, estimator="gae", gamma=gamma, lmbda=lmbda)
    data = _window()
    with torch.no_grad():
        loss.value_estimator(data)
        v = value(data.clone())["state_value"].squeeze(-1)
        v_next = value(data["next"].clone())["state_value"].squeeze(-1)
    nxt = data["next"]
    reward, done, term = nxt["reward"].squeeze(-1), nxt["done"].squeeze(-1), nxt["terminated"].squeeze(-1)
    expected = torch.zeros_like(reward)
    for b in range(reward.shape[0]):
        running = 0.0
        for t in reversed(range(reward.shape[1])):
            delta = reward[b, t] + gamma * v_next[b, t] * (~term[b, t]) - v[b, t]
            running = delta + gamma * lmbda * running * (~done[b, t])
            expected[b, t] = running
    torch.testing.assert_close(data["advantage"].squeeze(-1), expected, atol=1e-5, rtol=1e-5)


def test_on_the_collecting_policy_the_ratio_is_one_and_the_kl_zero():
    """Recomputing the window in recurrent mode from the stored state reproduces the rollout exactly."""
    policy, value = _policy_and_value()
    env = TransformedEnv(TargetEnv(3, horizon=5), Compose(InitTracker(), policy.make_tensordict_primer()))
    collector = Collector(env, policy, frames_per_batch=3 * 8, total_frames=3 * 8 * 2)
    batch = [b.clone() for b in collector][-1]
    collector.shutdown()
    loss = make_ppo_loss(policy, value, reduction="none")
    with torch.no_grad():
        loss.value_estimator(batch)
    out = loss(batch.clone())
    torch.testing.assert_close(out["kl"], torch.zeros_like(out["kl"]), atol=1e-6, rtol=0)
    # loss_objective = -(ratio * A - beta * KL) with ratio 1 and KL 0
    torch.testing.assert_close(out["loss_objective"], -batch["advantage"].squeeze(-1), atol=1e-5, rtol=1e-5)


def test_recurrent_loss_rejects_a_flat_batch():
    policy, value = _policy_and_value()
    loss = make_ppo_loss(policy, value)
    flat = _window().reshape(-1)
    with torch.no_grad():
        flat = policy(flat)
    with pytest.raises(ValueError, match=r"needs \[B, K\] windows"):
        loss(flat)


def _grads(module):
    return {name: p.grad is not None and bool(p.grad.abs().sum() > 0) for name, p in module.named_parameters()}


@pytest.mark.parametrize("kind", ["klpen", "clip"])
def test_policy_terms_train_the_actor_and_the_value_term_the_critic(kind):
    policy, value = _policy_and_value()
    loss = make_ppo_loss(policy, value, loss=kind, entropy_coeff=0.01)
    data = _window()
    with torch.no_grad():
        data = policy(data)
        data["action"] = data["action"] + 0.1 * torch.randn_like(data["action"])  # ratio != 1
    for terms, owner, other in (
        (("loss_objective", "loss_entropy"), policy, value),
        (("loss_critic",), value, policy),
    ):
        policy.zero_grad(set_to_none=True)
        value.zero_grad(set_to_none=True)
        out = loss(data.clone())
        sum(out[t] for t in terms).backward()
        assert all(_grads(owner).values()), (terms, _grads(owner))
        assert not any(_grads(other).values()), terms


def _pixel_policy():
    shapes = {IMAGE: (32, 32, 3), ("observation", "robot0_eef_pos"): (3,)}
    return make_ppo_policy(shapes, 7, lstm_hidden=8, image_feature_dim=16)


def test_auxiliary_loss_known_value():
    policy = _pixel_policy()
    aux = AuxiliaryStateLoss(policy, target_dims=(0, 1, 2))
    last = aux.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.5, -1.0, 2.0]))
    target = torch.randn(4, 10)
    data = TensorDict({IMAGE: torch.zeros(4, 32, 32, 3, dtype=torch.uint8), OBJECT: target}, [4])
    out = aux(data)
    squared = ((torch.tensor([0.5, -1.0, 2.0]) - target[:, :3]) ** 2).sum(-1)
    torch.testing.assert_close(out["loss_aux"], squared.mean())
    torch.testing.assert_close(out["aux_position_error"], squared.sqrt().mean())
    stack = AuxiliaryStateLoss(policy, target_dims=(0, 1, 2, 7, 8, 9))
    assert stack(data)["loss_aux"].shape == ()


def test_auxiliary_gradient_reaches_only_the_visual_trunk_and_its_head():
    policy = _pixel_policy()
    value = make_privileged_value(4)
    aux = AuxiliaryStateLoss(policy)
    data = TensorDict(
        {IMAGE: torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8), OBJECT: torch.randn(4, 10)}, [4]
    )
    aux(data)["loss_aux"].backward()
    trunk = {name for name, _ in aux.features.named_parameters()}
    assert trunk and all(_grads(aux.features).values())
    assert all(_grads(aux.head).values())
    reached = {name for name, hit in _grads(policy).items() if hit}
    assert len(reached) == len(trunk)  # the conv + FC 128 trunk, nothing else of the policy
    assert not any(_grads(value).values())
    assert set(dict(aux.named_parameters())) == {f"features.{n}" for n in trunk} | {
        f"head.{n}" for n, _ in aux.head.named_parameters()
    }


def test_auxiliary_loss_rejects_bad_input():
    with pytest.raises(ValueError, match="needs a policy with image inputs"):
        AuxiliaryStateLoss(make_ppo_policy({OBS_KEY: (3,)}, 2))
    aux = AuxiliaryStateLoss(_pixel_policy(), target_dims=(0, 1, 12))
    data = TensorDict({IMAGE: torch.zeros(2, 32, 32, 3, dtype=torch.uint8), OBJECT: torch.zeros(2, 10)}, [2])
    with pytest.raises(ValueError, match="index past the last dimension"):
        aux(data)
    with pytest.raises(KeyError, match="target entry"):
        aux(data.exclude(OBJECT))


def _patch_images(n):
    """Images with a bright 4x4 patch at a random place; the target is its (row, column) in [-1, 1]."""
    rows, cols = torch.randint(0, 28, (n,)), torch.randint(0, 28, (n,))
    images = torch.zeros(n, 32, 32, 3, dtype=torch.uint8)
    for i in range(n):
        images[i, rows[i] : rows[i] + 4, cols[i] : cols[i] + 4] = 255
    target = torch.stack([rows / 27.0, cols / 27.0, torch.zeros(n)], -1) * 2 - 1
    return TensorDict({IMAGE: images, OBJECT: target}, [n])


def test_auxiliary_head_learns_object_positions_from_images():
    """On held-out images the position error falls far below that of predicting the mean."""
    train, held_out = _patch_images(128), _patch_images(128)
    aux = AuxiliaryStateLoss(_pixel_policy(), target_dims=(0, 1))
    positions = held_out[OBJECT][:, :2]
    mean_predictor = (positions - positions.mean(0)).pow(2).sum(-1).mean()
    untrained = aux(held_out)["loss_aux"].item()
    optimizer = torch.optim.Adam(aux.parameters(), lr=3e-3)
    for _ in range(100):
        optimizer.zero_grad()
        aux(train)["loss_aux"].backward()
        optimizer.step()
    assert untrained > 0.5 * mean_predictor  # the control: no better than the mean before training
    assert aux(held_out)["loss_aux"] < 0.15 * mean_predictor


def _mean_action_error(env, policy, target):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(4, policy, break_when_any_done=False)
    return (rollout["action"] - target).norm(dim=-1).mean().item()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["klpen", "clip"])
def test_ppo_moves_the_recurrent_policy_to_the_rewarded_action(kind):
    """Reward `-||a - target||^2` on 4-step episodes: the mean action must reach the target."""
    torch.manual_seed(0)
    policy = make_ppo_policy({OBS_KEY: (3,)}, 2, lstm_hidden=16, low_dim_dims=(16,))
    value = make_privileged_value(4, hidden_dims=(32,))
    loss = make_ppo_loss(policy, value, loss=kind, gamma=0.9)
    groups = [{"params": policy.parameters(), "lr": 3e-3}, {"params": value.parameters(), "lr": 1e-2}]
    optimizer = torch.optim.Adam(groups)
    env = TransformedEnv(TargetEnv(16, horizon=4), Compose(InitTracker(), policy.make_tensordict_primer()))
    target = env.base_env.target
    untrained = _mean_action_error(env, policy, target)
    collector = Collector(env, policy, frames_per_batch=16 * 8, total_frames=16 * 8 * 30)
    for batch in collector:
        with torch.no_grad():
            loss.value_estimator(batch)
        for _ in range(10):
            out = loss(batch)
            optimizer.zero_grad()
            (out["loss_objective"] + out["loss_critic"]).backward()
            optimizer.step()
    collector.shutdown()
    trained = _mean_action_error(env, policy, target)
    assert untrained > 0.6  # the control: the untrained mean is far from the target
    assert trained < 0.3, (untrained, trained)
