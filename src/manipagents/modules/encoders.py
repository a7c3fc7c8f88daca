"""Observation encoders: an observation dict → one flat feature vector (robomimic App. D.1).

Low-dimensional entries are flattened and concatenated in a fixed, recorded order;
every image entry goes through its own visual core:

* `"resnet18"` — the convolutional trunk of torchvision's ResNet-18 (randomly
  initialised, nothing downloaded), a [`SpatialSoftmax`][manipagents.modules.SpatialSoftmax]
  (32 or 64 keypoints) and a linear layer to `image_feature_dim` (64), as in
  robomimic App. D.1 and Tables 7 and 9;
* `"shallow_conv"` — the two-layer network of Zhu et al. 2018, App. A: 16 filters
  8x8 stride 4, 32 filters 4x4 stride 2, then a fully connected layer, with tanh
  nonlinearities.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torchvision
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from manipagents.modules.crop import crop_images
from manipagents.modules.spatial_softmax import SpatialSoftmax

__all__ = ["ObservationEncoder", "ResNet18Conv", "ShallowConv", "VisualCore", "IMAGE_CORES", "encode_observation"]

IMAGE_CORES = ("resnet18", "shallow_conv")
IMAGE_POOLS = ("spatial_softmax", "flatten")


class ResNet18Conv(nn.Sequential):
    """ResNet-18 without its pooling and classification layers: `[N, C, H, W]` → `[N, 512, ⌈H/32⌉, ⌈W/32⌉]`."""

    out_channels = 512

    def __init__(self, in_channels: int = 3) -> None:
        net = torchvision.models.resnet18(weights=None)
        if in_channels != 3:
            net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        super().__init__(*list(net.children())[:-2])


class ShallowConv(nn.Sequential):
    """Zhu et al. 2018, App. A: conv 16@8x8/4 → tanh → conv 32@4x4/2 → tanh."""

    out_channels = 32

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__(
            nn.Conv2d(in_channels, 16, kernel_size=8, stride=4),
            nn.Tanh(),
            nn.Conv2d(16, 32, kernel_size=4, stride=2),
            nn.Tanh(),
        )


class VisualCore(nn.Module):
    """One image `[N, C, H, W]` (float in [0, 1]) → `[N, feature_dim]`.

    `core="resnet18"`: ResNet-18 trunk → SpatialSoftmax(`num_keypoints`) → flatten
    (`2K` values) → Linear(`feature_dim`). `core="shallow_conv"`: Zhu et al.'s two
    convolutions → flatten → Linear(`feature_dim`) → tanh. `pool` overrides the
    core's own pooling: `"spatial_softmax"` (keypoints → Linear) or `"flatten"`
    (flatten → Linear → tanh).
    """

    def __init__(
        self,
        image_shape: Sequence[int],
        *,
        core: str = "resnet18",
        feature_dim: int = 64,
        num_keypoints: int = 32,
        learnable_temperature: bool = False,
        pool: str | None = None,
    ) -> None:
        super().__init__()
        channels, height, width = image_shape
        pool = pool or ("spatial_softmax" if core == "resnet18" else "flatten")
        if pool not in IMAGE_POOLS:
            raise ValueError(f"unknown image pool {pool!r}: expected one of {IMAGE_POOLS}")
        if core == "resnet18":
            self.trunk = ResNet18Conv(channels)
        elif core == "shallow_conv":
            self.trunk = ShallowConv(channels)
        else:
            raise ValueError(f"unknown image_core {core!r}: expected one of {IMAGE_CORES}")
        with torch.no_grad():
            _, trunk_channels, trunk_h, trunk_w = self.trunk(torch.zeros(1, channels, height, width)).shape
        if pool == "spatial_softmax":
            self.pool = SpatialSoftmax(
                trunk_channels,
                trunk_h,
                trunk_w,
                num_keypoints=num_keypoints,
                learnable_temperature=learnable_temperature,
            )
            self.project = nn.Linear(2 * self.pool.num_keypoints, feature_dim)
        else:
            self.pool = None
            self.project = nn.Sequential(nn.Linear(trunk_channels * trunk_h * trunk_w, feature_dim), nn.Tanh())
        self.feature_dim = feature_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        features = self.trunk(images)
        if self.pool is not None:
            features = self.pool(features)
        return self.project(features.flatten(1))


def _sort_key(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class ObservationEncoder(nn.Module):
    """Encodes an observation dict into one flat vector (robomimic App. D.1).

    Entries whose shape has 3 dimensions are images, stored HWC (uint8 or float in
    [0, 1]); every other entry is low-dimensional. `in_keys` is fixed at
    construction: the low-dim keys sorted, then the image keys sorted; the output is
    the low-dim values flattened and concatenated in that order, followed by one
    `image_feature_dim` vector per image. Images are converted to float in [0, 1]
    on whatever device they arrive on, then cropped to `crop_size` (random crop per
    image in training, centre crop in `eval()`) when `crop_size` is given. All
    inputs are cast to float32.

    Args:
        obs_shapes: shape of one observation per key (without batch dimensions).
        image_core: `"resnet18"` (ResNet-18 + SpatialSoftmax + linear) or
            `"shallow_conv"` (Zhu et al. App. A).
        image_feature_dim: output size of each visual core (64).
        num_keypoints: SpatialSoftmax keypoints (32; 64 in Tables 7 and 9).
        learnable_temperature: learn the SpatialSoftmax temperature.
        crop_size: crop images to this size (76 for 84x84 images); `None` to feed
            them whole.
        image_pool: `"spatial_softmax"` or `"flatten"` instead of the core's own
            (ResNet-18: spatial softmax; shallow convolutions: flatten).

    Examples:
        >>> import torch
        >>> encoder = ObservationEncoder({("observation", "robot0_eef_pos"): (3,),
        ...                               ("observation", "object"): (10,)})
        >>> encoder.in_keys
        [('observation', 'object'), ('observation', 'robot0_eef_pos')]
        >>> encoder(torch.zeros(8, 10, 10), torch.zeros(8, 10, 3)).shape
        torch.Size([8, 10, 13])
    """

    def __init__(
        self,
        obs_shapes: Mapping[NestedKey, Sequence[int]],
        *,
        image_core: str = "resnet18",
        image_feature_dim: int = 64,
        num_keypoints: int = 32,
        learnable_temperature: bool = False,
        crop_size: int | None = None,
        image_pool: str | None = None,
    ) -> None:
        super().__init__()
        if not obs_shapes:
            raise ValueError("obs_shapes is empty: an encoder needs at least one observation key")
        shapes = {unravel_key(key): tuple(int(s) for s in shape) for key, shape in obs_shapes.items()}
        self.low_dim_keys: list[NestedKey] = sorted((k for k, s in shapes.items() if len(s) != 3), key=_sort_key)
        self.image_keys: list[NestedKey] = sorted((k for k, s in shapes.items() if len(s) == 3), key=_sort_key)
        self.in_keys: list[NestedKey] = self.low_dim_keys + self.image_keys
        self.obs_shapes: dict[NestedKey, tuple[int, ...]] = {k: shapes[k] for k in self.in_keys}
        self.crop_size = crop_size
        self.image_cores = nn.ModuleList()
        for key in self.image_keys:
            height, width, channels = shapes[key]
            if crop_size is not None:
                if crop_size > min(height, width):
                    raise ValueError(f"crop_size {crop_size} is larger than image {key} of shape {shapes[key]}")
                height = width = crop_size
            self.image_cores.append(
                VisualCore(
                    (channels, height, width),
                    core=image_core,
                    feature_dim=image_feature_dim,
                    num_keypoints=num_keypoints,
                    learnable_temperature=learnable_temperature,
                    pool=image_pool,
                )
            )
        low_dim = sum(int(torch.Size(shapes[k]).numel()) for k in self.low_dim_keys)
        self.out_dim: int = low_dim + image_feature_dim * len(self.image_keys)

    def _check(self, key: NestedKey, value: torch.Tensor) -> torch.Size:
        shape = self.obs_shapes[key]
        if value.ndim < len(shape) or tuple(value.shape[value.ndim - len(shape) :]) != shape:
            raise ValueError(
                f"observation {key} has shape {tuple(value.shape)}; expected [..., {', '.join(map(str, shape))}]"
            )
        return value.shape[: value.ndim - len(shape)]

    def forward(self, *obs: torch.Tensor) -> torch.Tensor:
        if len(obs) != len(self.in_keys):
            raise ValueError(f"ObservationEncoder expects {len(self.in_keys)} inputs ({self.in_keys}), got {len(obs)}")
        features = []
        for key, value in zip(self.low_dim_keys, obs):
            lead = self._check(key, value)
            if value.ndim != len(lead) + 1:
                value = value.reshape(*lead, -1)
            features.append(value if value.dtype == torch.float32 else value.to(torch.float32))
        for key, value, core in zip(self.image_keys, obs[len(self.low_dim_keys) :], self.image_cores):
            lead = self._check(key, value)
            images = value.reshape(-1, *value.shape[-3:])
            if self.crop_size is not None:
                images = crop_images(images, self.crop_size, random=self.training)
            images = images.permute(0, 3, 1, 2)
            images = images.float() / 255.0 if images.dtype == torch.uint8 else images.to(torch.float32)
            features.append(core(images).reshape(*lead, -1))
        return torch.cat(features, dim=-1)


def encode_observation(encoder: ObservationEncoder, observation: TensorDictBase) -> torch.Tensor:
    """`phi(s)`: `encoder` applied to its entries read from `observation` (a TensorDict).

    Raises a `KeyError` naming the missing entry and the encoder's keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> encoder = ObservationEncoder({("observation", "state"): (3,)})
        >>> encode_observation(encoder, TensorDict({("observation", "state"): torch.zeros(4, 3)}, [4])).shape
        torch.Size([4, 3])
    """
    values = []
    for key in encoder.in_keys:
        value = observation.get(key, None)
        if value is None:
            raise KeyError(f"observation entry {key} is missing: expected keys {encoder.in_keys}")
        values.append(value)
    return encoder(*values)
