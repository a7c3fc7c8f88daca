"""Spatial softmax keypoints (Finn et al. 2016; robomimic App. D.1).

For every keypoint map `f_k` (`[H, W]`) a softmax over the pixels gives an
attention `a_k(i, j) = exp(f_k(i, j) / T) / sum_{i', j'} exp(f_k(i', j') / T)`, and the
keypoint is its expected position on a `[-1, 1]` grid:
`x_k = sum_ij a_k(i, j) * x_j` with `x_j = -1 + 2 j / (W - 1)`, and likewise `y_k`
over the rows.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["SpatialSoftmax"]


class SpatialSoftmax(nn.Module):
    """Maps a feature map `[N, C, H, W]` to `num_keypoints` expected (x, y) pairs `[N, K, 2]`.

    Args:
        in_channels: channels `C` of the input feature map.
        height, width: spatial size of the input feature map.
        num_keypoints: number of keypoints `K`; a 1x1 convolution maps the `C`
            channels to `K` keypoint maps. `None` uses the `C` channels directly.
        temperature: softmax temperature `T` (initial value when learnable).
        learnable_temperature: learn `log T` (keeps `T` positive) instead of
            keeping `T` fixed.

    Examples:
        >>> import torch
        >>> layer = SpatialSoftmax(1, 3, 5, num_keypoints=None)
        >>> feature = torch.full((1, 1, 3, 5), -1e4)
        >>> feature[0, 0, 2, 4] = 0.0  # bottom-right pixel
        >>> layer(feature)
        tensor([[[1., 1.]]])
    """

    def __init__(
        self,
        in_channels: int,
        height: int,
        width: int,
        *,
        num_keypoints: int | None = 32,
        temperature: float = 1.0,
        learnable_temperature: bool = False,
    ) -> None:
        super().__init__()
        if temperature <= 0:
            raise ValueError(f"temperature must be positive, got {temperature}")
        self.keypoint_maps = (
            nn.Conv2d(in_channels, num_keypoints, kernel_size=1) if num_keypoints is not None else None
        )
        self.num_keypoints = num_keypoints if num_keypoints is not None else in_channels
        self.height, self.width = height, width
        log_temperature = torch.tensor([math.log(temperature)])
        if learnable_temperature:
            self.log_temperature = nn.Parameter(log_temperature)
        else:
            self.register_buffer("log_temperature", log_temperature)
        pos_y, pos_x = torch.meshgrid(
            torch.linspace(-1.0, 1.0, height), torch.linspace(-1.0, 1.0, width), indexing="ij"
        )
        self.register_buffer("grid", torch.stack([pos_x.reshape(-1), pos_y.reshape(-1)], dim=-1))

    @property
    def temperature(self) -> torch.Tensor:
        return self.log_temperature.exp()

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        if feature.shape[-2:] != (self.height, self.width):
            raise ValueError(
                f"SpatialSoftmax expected feature maps of size {(self.height, self.width)}, "
                f"got {tuple(feature.shape[-2:])}"
            )
        if self.keypoint_maps is not None:
            feature = self.keypoint_maps(feature)
        logits = feature.flatten(-2) / self.temperature  # [N, K, H*W]
        attention = torch.softmax(logits, dim=-1)
        return attention @ self.grid  # [N, K, 2] as (x, y)
