"""Random crops of image observations (pixel-shift randomisation, robomimic App. E.3)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded

from manipagents.envs.transforms._random import RandomTransform, uniform

__all__ = ["RandomCrop", "crop_images"]


def crop_images(
    images: torch.Tensor,
    top: torch.Tensor,
    left: torch.Tensor,
    size: tuple[int, int],
    channels_last: bool = True,
) -> torch.Tensor:
    """Crop every image of a batch at its own offset.

    Args:
        images: `[*batch, H, W, C]` (`channels_last`) or `[*batch, C, H, W]`.
        top, left: integer offsets of shape `[*batch]` (or broadcastable to it).
        size: `(h, w)` of the crops.

    Returns:
        `[*batch, h, w, C]` (or `[*batch, C, h, w]`) crops, same dtype.
    """
    h, w = size
    batch = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    n = flat.shape[0]
    top = top.expand(batch).reshape(n, 1)
    left = left.expand(batch).reshape(n, 1)
    rows = (top + torch.arange(h, device=images.device))[:, :, None]
    cols = (left + torch.arange(w, device=images.device))[:, None, :]
    index = torch.arange(n, device=images.device)[:, None, None]
    if channels_last:
        crops = flat[index, rows, cols]
    else:
        crops = flat[index, :, rows, cols].permute(0, 3, 1, 2)
    return crops.reshape(*batch, *crops.shape[1:])


class RandomCrop(RandomTransform):
    """Crop image observations at a random offset (training) or at the centre (evaluation).

    Pixel-shift randomisation of robomimic (App. E.3): from an `H×W` image take a
    random `h×w` crop, with `(H, W) → (h, w)` = 84→76, 120→108, 240→216. While
    `random` is true the offsets `top ~ U{0..H-h}` and `left ~ U{0..W-w}` are
    drawn independently per image key, per sub-environment and per step; with
    `random=False` (evaluation) every crop is the centre crop `top = (H-h)//2`,
    `left = (W-w)//2`, so a policy trained on random crops is evaluated on images
    of the same size without them. (The flag is not the module's `training`
    attribute: TorchRL switches every transform it attaches to an env to `eval()`.)

    In an env the offsets come from a stream kept in the TensorDict (see
    [`manipagents.envs.transforms._random`][manipagents.envs.transforms._random]); as a replay-buffer transform
    (`forward`) every leading index of the sampled batch, e.g. each sample and
    step of a `[B, T]` batch, gets its own offsets from the transform's generator.

    Args:
        in_keys: image keys, uint8 `[..., H, W, C]` (`channels_last`) or
            `[..., C, H, W]`.
        size: crop size `h` (square) or `(h, w)`.
        out_keys: where the crops are written; defaults to `in_keys`.
        random: random crops (training) or centre crops (evaluation); can be changed
            later through the `random` attribute.
        channels_last: image layout.
        state_key: namespace of the stream state in the TensorDict.
        seed: seeds the transform's generator (stream states at reset,
            replay-buffer offsets); `None` uses torch's global generator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> crop = RandomCrop([("observation", "images", "agentview")], size=76)
        >>> batch = TensorDict(
        ...     {("observation", "images", "agentview"): torch.zeros(8, 10, 84, 84, 3, dtype=torch.uint8)},
        ...     batch_size=[8, 10],
        ... )
        >>> crop(batch)["observation", "images", "agentview"].shape
        torch.Size([8, 10, 76, 76, 3])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey],
        size: int | tuple[int, int],
        out_keys: Sequence[NestedKey] | None = None,
        *,
        random: bool = True,
        channels_last: bool = True,
        state_key: NestedKey = "random_crop",
        seed: int | None = None,
    ) -> None:
        super().__init__(in_keys=in_keys, out_keys=out_keys or in_keys, state_key=state_key, seed=seed)
        if len(self.in_keys) != len(self.out_keys):
            raise ValueError(f"RandomCrop: {len(self.in_keys)} in_keys but {len(self.out_keys)} out_keys.")
        self.size = (size, size) if isinstance(size, int) else tuple(size)
        if len(self.size) != 2 or min(self.size) < 1:
            raise ValueError(f"RandomCrop: size must be a positive int or (h, w), got {size!r}.")
        self.random = random
        self.channels_last = channels_last

    def _image_hw(self, shape: torch.Size, key: NestedKey) -> tuple[int, int]:
        """`(H, W)` of images of `shape`, checked against the crop size."""
        if len(shape) < 3:
            raise ValueError(
                f"RandomCrop: {key!r} has shape {tuple(shape)}, expected [..., H, W, C] or [..., C, H, W]."
            )
        height, width = (shape[-3], shape[-2]) if self.channels_last else (shape[-2], shape[-1])
        if self.size[0] > height or self.size[1] > width:
            raise ValueError(
                f"RandomCrop: crop {self.size} is larger than the {(height, width)} images of {key!r}."
            )
        return height, width

    def _crop(self, images: torch.Tensor, key: NestedKey, u: torch.Tensor | None) -> torch.Tensor:
        """Crop `images`; `u` holds two uniforms per image (`None`: centre crop)."""
        height, width = self._image_hw(images.shape, key)
        h, w = self.size
        if u is None:
            top = torch.tensor((height - h) // 2, device=images.device)
            left = torch.tensor((width - w) // 2, device=images.device)
        else:
            top = (u[..., 0] * (height - h + 1)).long()
            left = (u[..., 1] * (width - w + 1)).long()
        return crop_images(images, top, left, self.size, self.channels_last)

    def _crop_all(self, tensordict: TensorDictBase, offsets: Sequence[torch.Tensor] | None) -> TensorDictBase:
        """Crop every in_key; `offsets[i]`: `[*batch, 2]` uniforms for key `i` (`None`: centre)."""
        for i, (in_key, out_key) in enumerate(zip(self.in_keys, self.out_keys)):
            images = tensordict.get(in_key, None)
            if images is None:
                raise KeyError(f"RandomCrop: {in_key!r} not found in {list(tensordict.keys(True, True))}.")
            tensordict.set(out_key, self._crop(images, in_key, None if offsets is None else offsets[i]))
        return tensordict

    def _crop_from_stream(self, state: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """Crop `tensordict`'s images with offsets from the streams; returns the advanced states."""
        if not self.random:
            self._crop_all(tensordict, None)
            return state
        u, state = uniform(state, 2 * len(self.in_keys))
        self._crop_all(tensordict, u.split(2, dim=-1))
        return state

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        state = self._fresh_streams(tensordict, tensordict_reset)
        tensordict_reset.set(self.rng_key, self._crop_from_stream(state, tensordict_reset))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.rng_key)
        next_tensordict.set(self.rng_key, self._crop_from_stream(state, next_tensordict))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Crop a batch outside an env (e.g. replay-buffer samples): offsets per leading index.

        Returns a shallow copy: the input (possibly a view of a replay buffer's storage)
        keeps its full images.
        """
        tensordict = tensordict.clone(recurse=False)
        if not self.random:
            return self._crop_all(tensordict, None)
        shape = (*tensordict.batch_size, 2)
        return self._crop_all(
            tensordict, [self._draw_uniform(shape, tensordict.device) for _ in self.in_keys]
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            if in_key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"RandomCrop: {in_key!r} is not an observation of the env "
                    f"(observations: {list(observation_spec.keys(True, True))})."
                )
            observation_spec[out_key] = self._cropped_spec(observation_spec[in_key], in_key)
        return super().transform_observation_spec(observation_spec)

    def _cropped_spec(self, spec: TensorSpec, key: NestedKey) -> TensorSpec:
        shape = spec.shape
        self._image_hw(shape, key)
        h, w = self.size
        if self.channels_last:
            new_shape = (*shape[:-3], h, w, shape[-1])
        else:
            new_shape = (*shape[:-2], h, w)
        if isinstance(spec, Bounded):
            low = self._crop(spec.space.low, key, None)
            high = self._crop(spec.space.high, key, None)
            return Bounded(low=low, high=high, shape=new_shape, dtype=spec.dtype, device=spec.device)
        if isinstance(spec, Unbounded):
            return Unbounded(shape=new_shape, dtype=spec.dtype, device=spec.device)
        raise TypeError(
            f"RandomCrop: cannot crop a {type(spec).__name__} spec ({key!r}); expected Bounded or Unbounded."
        )

    def __repr__(self) -> str:
        return f"RandomCrop(in_keys={self.in_keys}, size={self.size}, random={self.random})"
