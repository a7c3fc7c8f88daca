import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import GymEnv, InitTracker, TransformedEnv
from torchrl.envs.utils import step_mdp

from manipagents.modules import (
    LOW_NOISE_STD,
    DeterministicActor,
    RNNHorizonPolicy,
    StochasticActor,
    make_actor,
    set_recurrent_mode,
)

EEF = ("observation", "robot0_eef_pos")
OBJ = ("observation", "object")
AGENT = ("observation", "images", "agentview")
SHAPES = {EEF: (3,), OBJ: (10,)}


def _data(batch=(6,)):
    return TensorDict({EEF: torch.randn(*batch, 3), OBJ: torch.randn(*batch, 10)}, list(batch))


@pytest.mark.parametrize(
    "head,keys", [("gmm", {"loc", "scale", "logits"}), ("gaussian", {"loc", "scale"}), ("deterministic", set())]
)
def test_actor_outputs(head, keys):
    actor = make_actor(SHAPES, 7, head=head, mlp_dims=(16, 16))
    assert isinstance(actor, DeterministicActor if head == "deterministic" else StochasticActor)
    assert set(actor.in_keys) == {EEF, OBJ}
    out = actor(_data())
    assert out["action"].shape == (6, 7)
    assert keys <= set(out.keys())
    if head == "deterministic":
        assert out["action"].abs().max() < 1


def test_gmm_actor_acting_modes():
    actor = make_actor(SHAPES, 2, mlp_dims=(16,), num_modes=3)
    data = _data((200,))
    sampled = actor(data.clone())  # training mode: samples spread around the modes
    spread = (sampled["action"].unsqueeze(-2) - sampled["loc"]).abs().amin(-2)
    assert spread.max() > 1e-2
    actor.eval()
    out = actor(data.clone())  # low-noise evaluation: a mode's mean
    torch.testing.assert_close(out["scale"], torch.full_like(out["scale"], LOW_NOISE_STD))
    assert (out["action"].unsqueeze(-2) - out["loc"]).abs().amax(-1).amin(-1).max() < 1e-3
    with set_interaction_type(InteractionType.DETERMINISTIC):
        det = actor(data.clone())
    best = det["logits"].argmax(-1)
    torch.testing.assert_close(det["action"], det["loc"][torch.arange(200), best])


def test_goal_conditioned_actor_reads_goal_entries():
    actor = make_actor(SHAPES, 7, head="deterministic", mlp_dims=(16,), goal_shapes={OBJ: (10,)})
    goal_key = ("goal", "observation", "object")
    assert goal_key in actor.in_keys and EEF in actor.in_keys
    data = _data()
    data[goal_key] = torch.randn(6, 10)
    first = actor(data.clone())["action"]
    data[goal_key] = torch.randn(6, 10)
    assert not torch.allclose(first, actor(data.clone())["action"])
    same = make_actor(SHAPES, 7, head="deterministic", goal_shapes={goal_key: (10,)})
    assert goal_key in same.in_keys


def test_image_actor_with_encoder_options():
    actor = make_actor(
        {EEF: (3,), AGENT: (84, 84, 3)},
        7,
        mlp_dims=(),
        rnn={"num_layers": 1},
        encoder_kwargs={"image_core": "shallow_conv", "crop_size": 76},
    )
    lstm = actor.module[0].module[1].rnn
    assert lstm.hidden_size == 1000  # Table 9 default for image observations
    images = torch.randint(0, 256, (2, 5, 84, 84, 3), dtype=torch.uint8)
    data = TensorDict({EEF: torch.randn(2, 5, 3), AGENT: images}, [2, 5])
    data["is_init"] = torch.zeros(2, 5, 1, dtype=torch.bool)
    with set_recurrent_mode(True):
        assert actor(data)["action"].shape == (2, 5, 7)


def test_recurrent_primer_and_bad_options():
    assert len(make_actor(SHAPES, 7).make_tensordict_primer()) == 0
    actor = make_actor(SHAPES, 7, mlp_dims=(), rnn={"hidden_size": 24, "num_layers": 2})
    (primer,) = actor.make_tensordict_primer()
    assert primer.primers["recurrent_state_h"].shape == (2, 24)
    assert primer.primers["recurrent_state_c"].shape == (2, 24)
    with pytest.raises(ValueError, match="hidden_dim"):
        make_actor(SHAPES, 7, rnn={"hidden_dim": 400})
    with pytest.raises(ValueError, match="unknown head"):
        make_actor(SHAPES, 7, head="vae")


def _horizon_actor():
    return make_actor({EEF: (3,)}, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": 8, "num_layers": 1})


def test_rnn_horizon_resets_every_horizon_steps_per_env():
    actor, horizon, steps = _horizon_actor(), 5, 13
    policy = RNNHorizonPolicy(actor, rnn_horizon=horizon)
    obs = torch.randn(2, steps, 3)
    episode_start = torch.zeros(2, steps, 1, dtype=torch.bool)
    episode_start[:, 0] = True
    episode_start[1, 3] = True  # env 1 starts a new episode at step 3
    td = TensorDict({"rnn_horizon_step": torch.zeros(2, 1, dtype=torch.long)}, [2])
    actions, counters = [], []
    for t in range(steps):
        td.update({EEF: obs[:, t], "is_init": episode_start[:, t]})
        out = policy(td)
        assert torch.equal(out["is_init"], episode_start[:, t])  # the data's own flag is untouched
        actions.append(out["action"])
        counters.append(out["next", "rnn_horizon_step"].squeeze(-1))
        td = step_mdp(out, keep_other=True, exclude_action=False)
    refresh = torch.zeros(2, steps, 1, dtype=torch.bool)
    refresh[0, [0, 5, 10]] = True
    refresh[1, [0, 3, 8]] = True
    with set_recurrent_mode(True):
        expected = actor(TensorDict({EEF: obs, "is_init": refresh}, [2, steps]))["action"]
    torch.testing.assert_close(torch.stack(actions, 1), expected, atol=1e-5, rtol=0)
    assert torch.stack(counters, 1)[1].tolist() == [1, 2, 3, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
    with set_recurrent_mode(True):
        no_refresh = actor(TensorDict({EEF: obs, "is_init": episode_start}, [2, steps]))["action"]
    assert not torch.allclose(no_refresh[0, 5:], expected[0, 5:], atol=1e-4)


def test_rnn_horizon_policy_needs_its_state_entries():
    policy = RNNHorizonPolicy(_horizon_actor())
    td = TensorDict({EEF: torch.zeros(2, 3), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        policy(td)
    with pytest.raises(KeyError, match="InitTracker"):
        policy(TensorDict({EEF: torch.zeros(2, 3), "rnn_horizon_step": torch.zeros(2, 1, dtype=torch.long)}, [2]))


def test_rnn_horizon_policy_in_an_environment_rollout():
    actor = make_actor({"observation": (3,)}, 1, mlp_dims=(), rnn={"hidden_size": 8, "num_layers": 1})
    policy = RNNHorizonPolicy(actor, rnn_horizon=4)
    env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    with set_interaction_type(InteractionType.DETERMINISTIC):
        rollout = env.rollout(10, policy)
    assert rollout["rnn_horizon_step"].squeeze(-1).tolist() == list(range(10))
    refresh = (torch.arange(10) % 4 == 0).unsqueeze(-1)
    replay = TensorDict({"observation": rollout["observation"], "is_init": refresh}, [10])
    with set_recurrent_mode(True):
        expected = actor.get_dist(replay).deterministic_sample
    torch.testing.assert_close(rollout["action"], expected, atol=1e-5, rtol=0)
