import math

import pytest
import torch

from manipagents.modules import SpatialSoftmax


@pytest.mark.parametrize("row,col", [(0, 0), (2, 6), (4, 3), (1, 0)])
def test_single_hot_pixel_gives_its_grid_coordinate(row, col):
    height, width = 5, 7  # non-square, so swapped axes would show
    layer = SpatialSoftmax(2, height, width, num_keypoints=None)
    feature = torch.full((1, 2, height, width), -1e4)
    feature[0, 0, row, col] = 0.0
    feature[0, 1, height - 1 - row, col] = 0.0
    keypoints = layer(feature)
    x = -1 + 2 * col / (width - 1)
    expected = torch.tensor([[[x, -1 + 2 * row / (height - 1)], [x, -1 + 2 * (height - 1 - row) / (height - 1)]]])
    torch.testing.assert_close(keypoints, expected)


def test_uniform_map_gives_the_centre():
    keypoints = SpatialSoftmax(3, 4, 6, num_keypoints=None)(torch.zeros(2, 3, 4, 6))
    torch.testing.assert_close(keypoints, torch.zeros(2, 3, 2))


def test_temperature_scales_the_softmax():
    """Two active pixels at the left and right ends of a 1x2 map: x = tanh((b - a) / (2T))."""
    layer = SpatialSoftmax(1, 1, 2, num_keypoints=None, temperature=0.5)
    feature = torch.tensor([[[[0.3, 1.1]]]])
    expected_x = math.tanh((1.1 - 0.3) / (2 * 0.5))
    torch.testing.assert_close(layer(feature)[0, 0, 0], torch.tensor(expected_x))


def test_temperature_is_learned_only_when_asked():
    fixed = SpatialSoftmax(4, 3, 3, num_keypoints=8)
    assert "log_temperature" not in dict(fixed.named_parameters())
    learned = SpatialSoftmax(4, 3, 3, num_keypoints=8, learnable_temperature=True, temperature=2.0)
    assert learned.temperature.item() == pytest.approx(2.0)
    out = learned(torch.randn(5, 4, 3, 3))
    assert out.shape == (5, 8, 2) and out.abs().max() <= 1
    out[..., 0].sum().backward()
    assert learned.log_temperature.grad.abs() > 0
    assert learned.keypoint_maps.weight.grad.abs().sum() > 0


def test_wrong_feature_size_is_reported():
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        SpatialSoftmax(4, 3, 3)(torch.zeros(1, 4, 4, 4))
