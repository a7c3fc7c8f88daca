import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, LazyTensorStorage, TensorDictReplayBuffer

from manipagents.modules import CropRandomizer, center_crop, random_crop

KEY = ("observation", "images", "agentview")


def _coordinate_images(*lead, size=84):
    """Images whose pixel (i, j) holds i * size + j in every channel: a crop reveals its offset."""
    grid = torch.arange(size * size, dtype=torch.float32).reshape(size, size, 1).expand(size, size, 3)
    return grid.expand(*lead, size, size, 3).clone()


def _offsets(crops, size=84):
    corner = crops[..., 0, 0, 0].long()
    return corner // size, corner % size


def test_center_crop_is_the_middle_slice():
    images = _coordinate_images(2)
    crop = center_crop(images, 76)
    torch.testing.assert_close(crop, images[:, 4:80, 4:80, :])
    assert center_crop(images, (80, 70)).shape == (2, 80, 70, 3)


def test_random_crops_are_slices_at_independent_offsets():
    images = _coordinate_images(16, 10)
    crops = random_crop(images, 76)
    assert crops.shape == (16, 10, 76, 76, 3)
    top, left = _offsets(crops)
    assert top.min() >= 0 and top.max() <= 8 and left.min() >= 0 and left.max() <= 8
    for b, t in [(0, 0), (5, 3), (15, 9)]:
        i, j = top[b, t].item(), left[b, t].item()
        torch.testing.assert_close(crops[b, t], images[b, t, i : i + 76, j : j + 76])
    # offsets differ across time steps of one sample and across samples at one step
    assert len(set(zip(top[0].tolist(), left[0].tolist()))) > 3
    assert len(set(zip(top[:, 0].tolist(), left[:, 0].tolist()))) > 3
    # all 9 offsets per axis are reachable
    assert set(top.flatten().tolist()) == set(range(9))


def test_crop_randomizer_train_and_eval_on_a_window():
    images = _coordinate_images(4, 10)
    td = TensorDict({KEY: images}, [4, 10])
    crop = CropRandomizer([KEY], 76)
    trained = crop(td.clone())[KEY]
    assert trained.shape == (4, 10, 76, 76, 3)
    top, left = _offsets(trained)
    assert len(set(zip(top.flatten().tolist(), left.flatten().tolist()))) > 3
    crop.eval()
    torch.testing.assert_close(crop(td.clone())[KEY], images[..., 4:80, 4:80, :])
    uint8 = TensorDict({KEY: torch.zeros(2, 84, 84, 3, dtype=torch.uint8)}, [2])
    assert crop.train()(uint8)[KEY].dtype == torch.uint8


def test_crop_randomizer_as_replay_buffer_transform():
    images = _coordinate_images(20)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(20), transform=CropRandomizer([KEY], 76), batch_size=8)
    buffer.extend(TensorDict({KEY: images, "index": torch.arange(20)}, [20]))
    sample = buffer.sample()
    assert sample[KEY].shape == (8, 76, 76, 3)
    top, left = _offsets(sample[KEY])
    for n in range(8):
        i, j = top[n].item(), left[n].item()
        torch.testing.assert_close(sample[KEY][n], images[sample["index"][n], i : i + 76, j : j + 76])


def test_crop_randomizer_shrinks_the_observation_spec():
    spec = Composite({KEY: Bounded(0, 255, shape=(84, 84, 3), dtype=torch.uint8)})
    out = CropRandomizer([KEY], 76).transform_observation_spec(spec)
    assert out[KEY].shape == (76, 76, 3) and out[KEY].dtype == torch.uint8
    assert out[KEY].space.low.shape == (76, 76, 3)


def test_crop_larger_than_image_is_reported():
    with pytest.raises(ValueError, match="H >= 90"):
        random_crop(torch.zeros(2, 84, 84, 3), 90)
