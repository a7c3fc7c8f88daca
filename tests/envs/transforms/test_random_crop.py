"""RandomCrop: crop bounds, uniform offsets, centre crop for evaluation, replay-buffer batches."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from manipagents.envs.transforms import RandomCrop, crop_images
from tests.envs.transforms.toy_env import IMAGE, ToyEnv

# ToyEnv images: channel 0 = row, channel 1 = column, so a crop's first pixel is its offset.


def offsets(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return images[..., 0, 0, 0].long(), images[..., 0, 0, 1].long()


def assert_exact_crops(images: torch.Tensor, size: int) -> None:
    """Every crop is the contiguous size x size window at its own offset."""
    top, left = offsets(images)
    rows = top[..., None, None] + torch.arange(size)[:, None]
    cols = left[..., None, None] + torch.arange(size)[None, :]
    assert torch.equal(images[..., 0].long(), rows.expand_as(images[..., 0]))
    assert torch.equal(images[..., 1].long(), cols.expand_as(images[..., 1]))


def test_crop_images_cuts_each_image_at_its_own_offset_in_both_layouts():
    images = torch.arange(2 * 3 * 5 * 6 * 2, dtype=torch.float32).reshape(2, 3, 5, 6, 2)
    top = torch.tensor([[0, 1, 2], [2, 0, 1]])
    left = torch.tensor([[3, 0, 1], [0, 2, 3]])
    crops = crop_images(images, top, left, (3, 3))
    chw = crop_images(images.movedim(-1, -3), top, left, (3, 3), channels_last=False)
    for i in range(2):
        for j in range(3):
            t, l = top[i, j], left[i, j]
            assert torch.equal(crops[i, j], images[i, j, t : t + 3, l : l + 3])
            assert torch.equal(chw[i, j], images[i, j, t : t + 3, l : l + 3].movedim(-1, 0))


def test_env_crops_are_in_bounds_exact_and_uniform_per_step():
    env = TransformedEnv(ToyEnv(horizon=1000, image_size=12), RandomCrop([IMAGE], size=8))
    rollout = env.rollout(999)
    images = torch.cat([rollout[IMAGE][:1], rollout[("next", *IMAGE)]])
    assert images.shape == (1000, 8, 8, 3)
    assert_exact_crops(images, 8)
    top, left = offsets(images)
    # 5 possible offsets per axis, each with probability 1/5: 4-sigma binomial bounds
    for axis in (top, left):
        counts = torch.bincount(axis, minlength=5)
        assert counts.numel() == 5
        sigma = (1000 * 0.2 * 0.8) ** 0.5
        assert torch.all((counts - 200).abs() < 4 * sigma), counts
    # rows and columns are drawn independently
    assert abs(torch.corrcoef(torch.stack([top.double(), left.double()]))[0, 1]) < 4 / 1000**0.5


def test_evaluation_crops_are_the_centre_crop_and_random_crops_come_back():
    crop = RandomCrop([IMAGE], size=(8, 6), random=False)
    env = TransformedEnv(ToyEnv(horizon=50, image_size=12), crop)
    rollout = env.rollout(20)
    full = ToyEnv(image_size=12).reset()[IMAGE]
    centre = full[2:10, 3:9]
    for images in (rollout[IMAGE], rollout[("next", *IMAGE)]):
        assert torch.equal(images[..., :2], centre[..., :2].expand(20, 8, 6, 2))
    crop.random = True
    top, _ = offsets(env.rollout(40)[("next", *IMAGE)])
    assert len(top.unique()) > 1


def test_specs_are_cropped_and_pass_check_env_specs():
    env = TransformedEnv(ToyEnv(image_size=12), RandomCrop([IMAGE], size=8))
    spec = env.observation_spec[IMAGE]
    assert isinstance(spec, Bounded) and spec.shape == (8, 8, 3) and spec.dtype == torch.uint8
    assert spec.space.low.shape == (8, 8, 3)
    check_env_specs(env)
    env.transform.random = False
    check_env_specs(env)


def test_channels_first_images():
    from torchrl.envs import Compose, PermuteTransform

    to_chw = PermuteTransform((-1, -3, -2), in_keys=[IMAGE])
    env = TransformedEnv(ToyEnv(image_size=12), Compose(to_chw, RandomCrop([IMAGE], 8, channels_last=False)))
    assert env.observation_spec[IMAGE].shape == (3, 8, 8)
    check_env_specs(env)
    images = env.rollout(30)[("next", *IMAGE)]
    assert_exact_crops(images.movedim(-3, -1), 8)
    assert len(offsets(images.movedim(-3, -1))[0].unique()) > 1


def test_out_keys_keep_the_full_image():
    out = ("observation", "images", "agentview_crop")
    env = TransformedEnv(ToyEnv(image_size=12), RandomCrop([IMAGE], size=8, out_keys=[out]))
    td = env.reset()
    assert td[IMAGE].shape == (12, 12, 3) and td[out].shape == (8, 8, 3)
    check_env_specs(env)


def test_sub_envs_of_a_batched_env_get_independent_crops():
    env = TransformedEnv(SerialEnv(3, lambda: ToyEnv(horizon=7, image_size=12)), RandomCrop([IMAGE], size=8))
    rollout = env.rollout(60, break_when_any_done=False)
    top, _ = offsets(rollout[("next", *IMAGE)])
    assert rollout[("next", *IMAGE)].shape == (3, 60, 8, 8, 3)
    assert not torch.equal(top[0], top[1]) and not torch.equal(top[1], top[2])
    assert_exact_crops(rollout[("next", *IMAGE)], 8)
    check_env_specs(env)


def test_replay_buffer_batches_get_independent_crops_per_sample_and_step():
    image = ToyEnv(image_size=12).reset()[IMAGE]
    batch = TensorDict({IMAGE: image.expand(64, 10, 12, 12, 3).clone()}, batch_size=[64, 10])
    crop = RandomCrop([IMAGE], size=8, seed=0)
    images = crop(batch.clone())[IMAGE]
    assert images.shape == (64, 10, 8, 8, 3)
    assert_exact_crops(images, 8)
    top, left = offsets(images)
    assert top.min() == 0 and top.max() == 4 and left.min() == 0 and left.max() == 4
    # offsets vary along both the sample and the time dimension
    assert (top != top[:, :1]).any(dim=1).float().mean() > 0.9
    assert (top != top[:1, :]).any(dim=0).all()
    # seeded: reproducible; eval: the centre crop for every entry
    assert torch.equal(RandomCrop([IMAGE], size=8, seed=0)(batch.clone())[IMAGE], images)
    crop.random = False
    assert torch.equal(crop(batch.clone())[IMAGE], image[2:10, 2:10].expand(64, 10, 8, 8, 3))


def test_as_a_replay_buffer_transform_sampled_sequences_are_cropped():
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    image = ToyEnv(image_size=12).reset()[IMAGE]
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=16)
    buffer.append_transform(RandomCrop([IMAGE], size=8, seed=0))
    buffer.extend(TensorDict({IMAGE: image.expand(100, 10, 12, 12, 3).clone()}, batch_size=[100, 10]))
    assert buffer[:][IMAGE].shape == (100, 10, 8, 8, 3)  # reads go through the transform
    assert buffer._storage[:][IMAGE].shape == (100, 10, 12, 12, 3)  # storage keeps full images
    batch = buffer.sample()
    assert batch[IMAGE].shape == (16, 10, 8, 8, 3)
    assert_exact_crops(batch[IMAGE], 8)


def test_crop_larger_than_the_image_is_rejected_with_the_key():
    env = TransformedEnv(ToyEnv(image_size=12), RandomCrop([IMAGE], size=13))
    with pytest.raises(ValueError, match="agentview"):
        _ = env.observation_spec
    with pytest.raises(KeyError, match="wrist"):
        _ = TransformedEnv(
            ToyEnv(), RandomCrop([("observation", "images", "wrist")], size=8)
        ).observation_spec


class DotPolicy(torch.nn.Module):
    """Linear read-out of the dot's (row, column) from the row and column profiles of a crop."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.linear = torch.nn.Linear(2 * size, 2)

    @staticmethod
    def features(images: torch.Tensor) -> torch.Tensor:
        pixels = images[..., 0].float() / 255
        return torch.cat([pixels.mean(-1), pixels.mean(-2)], dim=-1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.linear(self.features(images))


def test_policy_trained_on_random_crops_is_evaluated_correctly_on_centre_crops():
    """robomimic's protocol: train on random 28x28 crops of 32x32 images, evaluate on the centre crop.

    The target is the dot's position in the full image, which a crop only reveals up to
    its unknown offset; trained on random crops (offset ~ U{0..4}) the policy learns
    "crop position + mean offset", which is exact on the centre crop (offset 2) and off
    by |offset - 2| (1.2 px on average) on random crops.
    """
    from tensordict.nn import TensorDictModule

    from tests.envs.transforms.toy_env import DOT, WRIST

    size = 28
    data_env = ToyEnv(horizon=1, image_size=32)
    data = data_env.rollout(2000, break_when_any_done=False).select(WRIST, DOT)
    train_crop = RandomCrop([WRIST], size=size, seed=0)
    crops = torch.cat([train_crop(data.clone()) for _ in range(3)])
    assert crops[WRIST].shape == (6000, size, size, 3)

    policy = DotPolicy(size)
    features = torch.cat([DotPolicy.features(crops[WRIST]), torch.ones(len(crops), 1)], dim=-1)
    solution = torch.linalg.lstsq(features, crops[DOT]).solution
    with torch.no_grad():
        policy.linear.weight.copy_(solution[:-1].T)
        policy.linear.bias.copy_(solution[-1])
    actor = TensorDictModule(policy, in_keys=[WRIST], out_keys=["action"])

    def evaluation_error(random: bool) -> float:
        env = TransformedEnv(
            ToyEnv(horizon=1, image_size=32, action_dim=2), RandomCrop([WRIST], size, random=random)
        )
        env.set_seed(1)
        rollout = env.rollout(300, actor, break_when_any_done=False)
        assert rollout[WRIST].shape == (300, size, size, 3)
        return (rollout["action"] - rollout[DOT]).abs().mean().item()

    centre_error, random_error = evaluation_error(random=False), evaluation_error(random=True)
    assert centre_error < 0.35, centre_error
    assert random_error > 0.9, random_error
