import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from manipagents.modules import (
    IMAGE_FEATURES_KEY,
    PRIVILEGED_STATE_KEY,
    LSTM,
    make_ppo_policy,
    make_privileged_value,
    make_state_value,
)
from tests.modules.target_env import OBS_KEY, TargetEnv

IMAGE = ("observation", "images", "front")
PROPRIO = {
    ("observation", "robot0_eef_pos"): (3,),
    ("observation", "robot0_eef_quat"): (4,),
    ("observation", "robot0_gripper_qpos"): (2,),
}
PIXEL_SHAPES = {IMAGE: (84, 84, 3), **PROPRIO}
LOW_DIM_SHAPES = {**PROPRIO, ("observation", "object"): (10,)}


def _observations(shapes, batch=(5,)):
    data = TensorDict({}, list(batch))
    for key, shape in shapes.items():
        if len(shape) == 3:
            data[key] = torch.randint(0, 256, (*batch, *shape), dtype=torch.uint8)
        else:
            data[key] = torch.randn(*batch, *shape)
    data[PRIVILEGED_STATE_KEY] = torch.randn(*batch, 20, dtype=torch.float64)
    data["is_init"] = torch.ones(*batch, 1, dtype=torch.bool)
    return data


def _perturbed(data, keys):
    out = data.clone()
    for key in keys:
        value = out[key]
        out[key] = (255 - value) if value.dtype == torch.uint8 else value + 1.0 + value.abs()
    return out


def test_pixel_policy_has_the_networks_of_appendix_a_and_writes_ppo_keys():
    policy = make_ppo_policy(PIXEL_SHAPES, 9)
    convs = [m for m in policy.modules() if isinstance(m, nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [(16, (8, 8), (4, 4)), (32, (4, 4), (2, 2))]
    (lstm,) = [m for m in policy.modules() if isinstance(m, LSTM)]
    assert (lstm.input_size, lstm.hidden_size, lstm.num_layers) == (128 + 100, 100, 1)
    out = policy(_observations(PIXEL_SHAPES))
    assert out[IMAGE_FEATURES_KEY].shape == (5, 128)
    assert out["embedding"].shape == (5, 228)
    for key in ("loc", "scale", "action"):
        assert out[key].shape == (5, 9)
    assert out["sample_log_prob"].shape == (5,)
    assert out["next", "recurrent_state_h"].shape == out["next", "recurrent_state_c"].shape == (5, 1, 100)
    assert out["loc"].abs().max() < 1  # tanh mean inside the action range
    expected = torch.distributions.Normal(out["loc"], out["scale"]).log_prob(out["action"]).sum(-1)
    torch.testing.assert_close(out["sample_log_prob"], expected)


@pytest.mark.parametrize("shapes", [PIXEL_SHAPES, LOW_DIM_SHAPES], ids=["pixels", "low_dim"])
def test_initial_std_is_exp_minus_one_whatever_the_input(shapes):
    policy = make_ppo_policy(shapes, 7)
    data = _observations(shapes, batch=(1000,))
    out = policy(data)
    torch.testing.assert_close(out["scale"], torch.full((1000, 7), math.exp(-1.0)))
    # the samples really have that spread: 7000 draws put the std within 5% (about 6 standard errors)
    spread = (out["action"] - out["loc"]).std()
    assert abs(spread.item() - math.exp(-1.0)) < 0.05 * math.exp(-1.0)


def test_deterministic_mode_returns_the_mean():
    policy = make_ppo_policy(LOW_DIM_SHAPES, 3, lstm_hidden=16)
    data = _observations(LOW_DIM_SHAPES)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(data)
    torch.testing.assert_close(out["action"], out["loc"])


def test_policy_reads_only_its_observations_and_the_value_only_the_privileged_state():
    policy = make_ppo_policy(PIXEL_SHAPES, 9, lstm_hidden=16)
    value = make_privileged_value(20)
    assert value.in_keys == [PRIVILEGED_STATE_KEY]
    assert set(policy.in_keys) == {*PIXEL_SHAPES, "recurrent_state_h", "recurrent_state_c", "is_init"}
    data = _observations(PIXEL_SHAPES)
    loc = policy(data.clone())["loc"]
    v = value(data.clone())["state_value"]

    torch.testing.assert_close(policy(_perturbed(data, [PRIVILEGED_STATE_KEY]))["loc"], loc, rtol=0, atol=0)
    torch.testing.assert_close(value(_perturbed(data, list(PIXEL_SHAPES)))["state_value"], v, rtol=0, atol=0)
    # controls: each network does react to its own inputs
    assert not torch.allclose(value(_perturbed(data, [PRIVILEGED_STATE_KEY]))["state_value"], v)
    for key in PIXEL_SHAPES:
        assert not torch.allclose(policy(_perturbed(data, [key]))["loc"], loc), key


def test_observation_value_for_the_ablation_reads_the_policys_keys():
    value = make_state_value(PIXEL_SHAPES)
    assert set(value.in_keys) == set(PIXEL_SHAPES)
    convs = [m for m in value.modules() if isinstance(m, nn.Conv2d)]
    assert len(convs) == 2  # its own shallow trunk
    data = _observations(PIXEL_SHAPES)
    v = value(data.clone())["state_value"]
    assert v.shape == (5, 1)
    torch.testing.assert_close(value(_perturbed(data, [PRIVILEGED_STATE_KEY]))["state_value"], v, rtol=0, atol=0)
    assert not torch.allclose(value(_perturbed(data, [IMAGE]))["state_value"], v)


def _collected_windows(policy, *, num_envs=3, horizon=5, window=8, batches=2):
    env = TransformedEnv(
        TargetEnv(num_envs, horizon=horizon, obs_dim=3, state_dim=4),
        Compose(InitTracker(), policy.make_tensordict_primer()),
    )
    collector = Collector(env, policy, frames_per_batch=num_envs * window, total_frames=num_envs * window * batches)
    out = [batch.clone() for batch in collector]
    collector.shutdown()
    return out


def test_recurrent_mode_log_probs_over_windows_equal_the_rollout_log_probs():
    policy = make_ppo_policy({OBS_KEY: (3,)}, 2, lstm_hidden=12, low_dim_dims=(16,))
    first, second = _collected_windows(policy)
    assert second.shape == (3, 8)
    # the second window starts mid-episode (stored state non-zero) and both restart mid-window
    assert second["recurrent_state_h"][:, 0].abs().sum() > 0
    assert first["is_init"][:, 1:].any() and second["is_init"][:, 1:].any()
    for window in (first, second):
        with torch.no_grad(), set_recurrent_mode(True):
            log_prob = policy.get_dist(window.clone()).log_prob(window["action"])
        torch.testing.assert_close(log_prob, window["sample_log_prob"], atol=1e-5, rtol=1e-5)
    # control: a window started from zero instead of its stored state scores differently
    zeroed = second.clone()
    zeroed["recurrent_state_h"].zero_()
    zeroed["recurrent_state_c"].zero_()
    with torch.no_grad(), set_recurrent_mode(True):
        log_prob = policy.get_dist(zeroed).log_prob(second["action"])
    assert (log_prob - second["sample_log_prob"])[:, 0].abs().max() > 1e-3


def test_feed_forward_variant_has_no_recurrent_state():
    policy = make_ppo_policy(LOW_DIM_SHAPES, 7, lstm_hidden=None)
    assert not any(isinstance(m, LSTM) for m in policy.modules())
    assert "is_init" not in policy.in_keys
    assert policy(_observations(LOW_DIM_SHAPES))["action"].shape == (5, 7)


def test_bad_arguments_are_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match="action_dim"):
        make_ppo_policy(LOW_DIM_SHAPES, 0)
    with pytest.raises(ValueError, match="obs_shapes is empty"):
        make_ppo_policy({}, 7)
    with pytest.raises(ValueError, match="state_dim"):
        make_privileged_value(0)
    policy = make_ppo_policy(LOW_DIM_SHAPES, 7)
    data = _observations(LOW_DIM_SHAPES)
    data[("observation", "object")] = torch.zeros(5, 9)
    with pytest.raises(ValueError, match=r"observation \('observation', 'object'\) has shape"):
        policy(data)
