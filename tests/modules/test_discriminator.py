"""The object-centric GAIL discriminator (Zhu et al. 2018, App. A, App. C)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from manipagents.modules import Discriminator

OBJECT = ("observation", "object")
ARM = ("observation", "robot0_eef_pos")


def _batch(*batch_size: int, requires_grad: bool = False) -> TensorDict:
    return TensorDict(
        {
            OBJECT: torch.randn(*batch_size, 10, requires_grad=requires_grad),
            ARM: torch.randn(*batch_size, 3, requires_grad=requires_grad),
            ("observation", "robot0_gripper_qpos"): torch.randn(*batch_size, 2, requires_grad=requires_grad),
            "action": torch.randn(*batch_size, 7, requires_grad=requires_grad),
        },
        list(batch_size),
    )


def test_mlp_100_64_tanh_gives_the_hand_computed_logit():
    disc = Discriminator({OBJECT: (10,)}, action_dim=7)
    linears = [m for m in disc.mlp if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(17, 100), (100, 64), (64, 1)]
    assert sum(isinstance(m, nn.Tanh) for m in disc.mlp) == 2
    assert disc.in_keys == ["action", OBJECT] and disc.out_keys == ["disc_logit"]
    batch = _batch(5)
    x = torch.cat([batch["action"], batch[OBJECT]], dim=-1)  # sorted key order: action, then the object
    h = torch.tanh(linears[1](torch.tanh(linears[0](x))))
    torch.testing.assert_close(disc(batch)["disc_logit"], linears[2](h))


def test_output_is_a_logit_not_a_probability():
    disc = Discriminator({OBJECT: (10,)})
    with torch.no_grad():
        disc.mlp[-1].bias.fill_(-7.0)
        disc.mlp[-1].weight.zero_()
    assert torch.all(disc(_batch(3))["disc_logit"] == -7.0)


def test_masked_arm_features_get_no_gradient_and_change_nothing():
    disc = Discriminator({OBJECT: (10,)})
    batch = _batch(6, requires_grad=True)
    disc(batch)["disc_logit"].sum().backward()
    assert batch[OBJECT].grad is not None and batch[OBJECT].grad.abs().sum() > 0
    for key in (ARM, ("observation", "robot0_gripper_qpos"), "action"):
        assert batch.get(key).grad is None, f"gradient reached the masked entry {key}"
    changed = batch.detach().clone()
    changed[ARM] = torch.randn(6, 3) * 100
    changed[("observation", "robot0_gripper_qpos")] = torch.randn(6, 2) * 100
    changed["action"] = torch.randn(6, 7) * 100
    assert torch.equal(disc(changed)["disc_logit"], disc(batch.detach())["disc_logit"])


def test_the_action_is_read_only_when_configured():
    batch = _batch(4)
    other = batch.clone()
    other["action"] = other["action"] + 1.0
    with_action = Discriminator({OBJECT: (10,)}, action_dim=7)
    assert not torch.allclose(with_action(batch.clone())["disc_logit"], with_action(other.clone())["disc_logit"])
    states_only = Discriminator({OBJECT: (10,)})
    assert torch.equal(states_only(batch)["disc_logit"], states_only(other)["disc_logit"])


def test_leading_batch_dims_and_float64_inputs():
    disc = Discriminator({OBJECT: (10,)})
    batch = _batch(3, 4)
    logits = disc(batch.clone())["disc_logit"]
    assert logits.shape == (3, 4, 1) and logits.dtype == torch.float32
    torch.testing.assert_close(logits.reshape(12, 1), disc(batch.reshape(-1))["disc_logit"])
    double = batch.clone()
    double[OBJECT] = double[OBJECT].double()
    torch.testing.assert_close(disc(double)["disc_logit"], logits)


def test_missing_key_names_it_and_lists_what_is_there():
    disc = Discriminator({OBJECT: (10,)})
    batch = _batch(2).exclude(OBJECT)
    with pytest.raises(KeyError, match=r"reads \('observation', 'object'\).*robot0_eef_pos"):
        disc(batch)


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="image shapes"):
        Discriminator({("observation", "images", "front"): (84, 84, 3)})
    with pytest.raises(ValueError, match="empty"):
        Discriminator({})
    with pytest.raises(ValueError, match="both a feature and the action key"):
        Discriminator({"action": (7,)}, action_dim=7)
    with pytest.raises(ValueError, match=r"has shape \(2, 9\)"):
        Discriminator({OBJECT: (10,)})(TensorDict({OBJECT: torch.zeros(2, 9)}, [2]))


def test_standardize_uses_the_mean_and_floored_std_of_the_samples_and_travels_with_the_state_dict():
    disc = Discriminator({OBJECT: (3,)})
    samples = TensorDict({OBJECT: torch.tensor([[1.0, 10.0, 5.0], [3.0, 30.0, 5.001]])}, [2])
    disc.standardize(samples, min_scale=0.01)
    std = torch.tensor([2.0, 20.0, 0.001]).div(2).mul(2**0.5)  # sample std of two values: |a - b| / sqrt(2)
    torch.testing.assert_close(disc.feature_loc, torch.tensor([2.0, 20.0, 5.0005]))
    torch.testing.assert_close(disc.feature_scale, torch.stack([std[0], std[1], torch.tensor(0.01)]))  # third floored
    x = torch.tensor([[4.0, 0.0, 5.0]])
    linear = disc.mlp[0]
    expected = linear((x - disc.feature_loc) / disc.feature_scale)
    torch.testing.assert_close(linear.forward(disc.encoder(x)), linear(x))  # control: the encoder itself is identity
    h = disc.mlp[1](expected)
    for layer in list(disc.mlp)[2:]:
        h = layer(h)
    torch.testing.assert_close(disc.logits(TensorDict({OBJECT: x}, [1])), h)
    rebuilt = Discriminator({OBJECT: (3,)})
    rebuilt.load_state_dict(disc.state_dict())
    torch.testing.assert_close(rebuilt.logits(TensorDict({OBJECT: x}, [1])), h)


def test_standardize_rejects_samples_without_its_keys():
    with pytest.raises(KeyError, match="lack"):
        Discriminator({OBJECT: (10,)}).standardize(TensorDict({ARM: torch.zeros(4, 3)}, [4]))


def test_feature_dims_read_only_those_entries_and_standardise_them_alone():
    # App. C, block lifting: the discriminator reads the gripper-to-block displacement only
    disc = Discriminator({OBJECT: (10,)}, feature_dims=(7, 8, 9))
    assert disc.mlp[0].in_features == 3
    samples = _batch(8)
    disc.standardize(samples, min_scale=1e-3)
    displacement = samples[OBJECT][:, 7:10]
    torch.testing.assert_close(disc.feature_loc, displacement.mean(0))
    torch.testing.assert_close(disc.feature_scale, displacement.std(0))
    expected = disc.mlp((displacement - disc.feature_loc) / disc.feature_scale)
    torch.testing.assert_close(disc.logits(samples), expected)
    batch = _batch(5, requires_grad=True)
    disc(batch)["disc_logit"].sum().backward()
    grad = batch[OBJECT].grad
    assert grad[:, 7:10].abs().sum() > 0 and torch.all(grad[:, :7] == 0), "gradient reached the cube's pose"
    changed = batch.detach().clone()
    changed[OBJECT][:, :7] = torch.randn(5, 7) * 100
    assert torch.equal(disc(changed)["disc_logit"], disc(batch.detach())["disc_logit"])
    rebuilt = Discriminator({OBJECT: (10,)}, feature_dims=(7, 8, 9))
    rebuilt.load_state_dict(disc.state_dict())
    torch.testing.assert_close(rebuilt.logits(samples), expected)


@pytest.mark.parametrize("dims", [(), (7, 7), (10,), (-1,)])
def test_bad_feature_dims_are_rejected_with_the_input_width(dims):
    with pytest.raises(ValueError, match=r"distinct indices in \[0, 10\)"):
        Discriminator({OBJECT: (10,)}, feature_dims=dims)
