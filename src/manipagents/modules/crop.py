"""Pixel-shift randomisation: random crops in training, centre crops in evaluation.

robomimic App. E.3 ("Additional Details for Pixel Shift Randomization"): every image
of size `(H, W)` is cropped to `(h, w)` with `H - h` and `W - w` small —
84 → 76, 120 → 108, 240 → 216. The crop position is drawn independently for every
image (every sample and every time step of a window); evaluation uses the centre crop.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, TensorSpec
from torchrl.envs.transforms import ObservationTransform

__all__ = ["CropRandomizer", "center_crop", "crop_images", "random_crop"]


def _pair(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    h, w = size
    return int(h), int(w)


def _check_fits(images: torch.Tensor, h: int, w: int) -> None:
    if images.ndim < 3 or images.shape[-3] < h or images.shape[-2] < w:
        raise ValueError(
            f"cannot crop images of shape {tuple(images.shape)} (expected [..., H, W, C] "
            f"with H >= {h} and W >= {w}) to ({h}, {w})"
        )


def center_crop(images: torch.Tensor, size: int | Sequence[int]) -> torch.Tensor:
    """Centre crop of `[..., H, W, C]` images to `[..., h, w, C]` (offset `(H-h)//2`)."""
    h, w = _pair(size)
    _check_fits(images, h, w)
    top = (images.shape[-3] - h) // 2
    left = (images.shape[-2] - w) // 2
    return images[..., top : top + h, left : left + w, :]


def random_crop(
    images: torch.Tensor,
    size: int | Sequence[int],
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Independent uniform random crop of every `[H, W, C]` image in `[..., H, W, C]`.

    Each image over all leading dimensions gets its own top-left corner, drawn
    uniformly from `{0..H-h} x {0..W-w}`; the crop is one gather.
    """
    h, w = _pair(size)
    _check_fits(images, h, w)
    height, width, channels = images.shape[-3:]
    lead = images.shape[:-3]
    flat = images.reshape(-1, height, width, channels)
    n = flat.shape[0]
    device = images.device
    top = torch.randint(0, height - h + 1, (n, 1), device=device, generator=generator)
    left = torch.randint(0, width - w + 1, (n, 1), device=device, generator=generator)
    rows = (top + torch.arange(h, device=device)).unsqueeze(-1)  # [n, h, 1]
    cols = (left + torch.arange(w, device=device)).unsqueeze(-2)  # [n, 1, w]
    batch = torch.arange(n, device=device).view(n, 1, 1)
    return flat[batch, rows, cols].reshape(*lead, h, w, channels)


def crop_images(images: torch.Tensor, size: int | Sequence[int], *, random: bool) -> torch.Tensor:
    """Random crop when `random` (training), centre crop otherwise (evaluation)."""
    return random_crop(images, size) if random else center_crop(images, size)


class CropRandomizer(ObservationTransform):
    """Crops HWC image entries of a TensorDict: random crops in `train()`, centre in `eval()`.

    Works on any batch shape (a `[B, T]` window of a replay buffer gets an
    independent crop per sample and per time step), as a replay-buffer transform
    (`TensorDictReplayBuffer(transform=CropRandomizer(...))`) and as an environment
    transform (the observation spec shrinks to the crop size).

    Args:
        in_keys: image entries, each `[..., H, W, C]` (uint8 or float).
        size: crop size `h` (square) or `(h, w)`; 76 for 84x84 images.
        out_keys: where to write the crops (default: in place).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> key = ("observation", "images", "agentview")
        >>> td = TensorDict({key: torch.zeros(4, 10, 84, 84, 3, dtype=torch.uint8)}, [4, 10])
        >>> CropRandomizer([key], 76)(td)[key].shape
        torch.Size([4, 10, 76, 76, 3])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey],
        size: int | Sequence[int],
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        in_keys = list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=list(out_keys) if out_keys else list(in_keys))
        self.size = _pair(size)

    def _apply_transform(self, images: torch.Tensor) -> torch.Tensor:
        return crop_images(images, self.size, random=self.training)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            if in_key in observation_spec.keys(True, True):
                observation_spec[out_key] = self._crop_spec(observation_spec[in_key])
        return observation_spec

    def _crop_spec(self, spec: TensorSpec) -> TensorSpec:
        spec = spec.clone()
        space = spec.space
        if hasattr(space, "low"):
            space.low = center_crop(space.low, self.size)
            space.high = center_crop(space.high, self.size)
        spec.shape = torch.Size([*spec.shape[:-3], *self.size, spec.shape[-1]])
        return spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, size={self.size})"
