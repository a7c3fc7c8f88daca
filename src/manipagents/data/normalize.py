"""Dataset statistics and invertible normalisers built from them.

Observations are standardised, `x̂ = (x - mean) / std`; actions are mapped from their
dataset range to `[-1, 1]`, `â = 2 (a - min) / (max - min) - 1`. A
`Normalizer` is an `nn.Module` whose statistics are buffers, so it is saved in
checkpoints with the policy, runs as a replay-buffer transform and wraps a policy at
rollout time (`Normalizer.inverse` maps actions back to the env's range).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from .errors import DatasetError, suggest
from .keys import NestedKey, feature_to_key, key_to_feature

__all__ = ["compute_stats", "Normalizer", "NormMode"]

NormMode = Literal["mean_std", "min_max"]

_MIN_SCALE = 1e-6


def compute_stats(
    data: TensorDictBase, keys: Iterable[NestedKey], *, chunk_size: int = 65536
) -> dict[str, dict[str, np.ndarray]]:
    """Per-feature `mean`/`std`/`min`/`max`/`count` over the leading dim of `data`.

    Streams `data` in chunks (it may be a memory-mapped dataset larger than RAM) and
    accumulates in float64. Returns LeRobot's `stats.json` layout keyed by feature name.
    """
    stats: dict[str, dict[str, np.ndarray]] = {}
    n = data.shape[0]
    for key in keys:
        tensor = data.get(key)
        total = torch.zeros(tensor.shape[1:], dtype=torch.float64)
        total_sq = torch.zeros_like(total)
        low = torch.full_like(total, float("inf"))
        high = torch.full_like(total, float("-inf"))
        for start in range(0, n, chunk_size):
            chunk = torch.as_tensor(tensor[start : start + chunk_size]).to(torch.float64)
            total += chunk.sum(0)
            total_sq += (chunk * chunk).sum(0)
            low = torch.minimum(low, chunk.amin(0))
            high = torch.maximum(high, chunk.amax(0))
        mean = total / max(n, 1)
        var = (total_sq / max(n, 1) - mean * mean).clamp_min(0.0)
        stats[key_to_feature(key)] = {
            "mean": mean.numpy(),
            "std": var.sqrt().numpy(),
            "min": low.numpy(),
            "max": high.numpy(),
            "count": np.array([n]),
        }
    return stats


class Normalizer(nn.Module):
    """Normalise chosen TensorDict entries in place, and invert it.

    Args:
        stats: LeRobot-style statistics `{feature_name: {"mean", "std", "min", "max"}}`
            (e.g. `source.stats`).
        modes: `{feature_name_or_key: "mean_std" | "min_max"}`.
        extra_prefixes: nested prefixes under which the same features are normalised too
            (by default next observations and goals: `("next",)`, `("goal",)`), so
            a transition or subgoal batch is normalised consistently.

    `mean_std` maps `x` to `(x - mean) / std`; `min_max` maps `[min, max]` to
    `[-1, 1]`. Scales below 1e-6 (constant features) are replaced by 1.

    >>> import numpy as np, torch
    >>> from tensordict import TensorDict
    >>> stats = {"action": {"min": np.array([0.0]), "max": np.array([4.0]),
    ...                     "mean": np.array([2.0]), "std": np.array([1.0])}}
    >>> norm = Normalizer(stats, {"action": "min_max"})
    >>> td = norm(TensorDict({"action": torch.tensor([[0.0], [3.0]])}, [2]))
    >>> td["action"].squeeze(-1).tolist()
    [-1.0, 0.5]
    >>> norm.inverse(td)["action"].squeeze(-1).tolist()
    [0.0, 3.0]
    """

    def __init__(
        self,
        stats: Mapping[str, Mapping[str, Any]],
        modes: Mapping[Any, NormMode],
        *,
        extra_prefixes: Iterable[tuple[str, ...]] = (("next",), ("goal",)),
    ) -> None:
        super().__init__()
        self.keys: list[NestedKey] = []
        self.modes: dict[str, NormMode] = {}
        self.extra_prefixes = [tuple(p) for p in extra_prefixes]
        for name, mode in modes.items():
            feature = name if isinstance(name, str) and "." in name else key_to_feature(name)
            if feature not in stats:
                raise DatasetError(
                    f"no statistics for {feature!r}{suggest(feature, stats)}; available: {sorted(stats)}"
                )
            if mode not in ("mean_std", "min_max"):
                raise ValueError(f"normalisation mode for {feature!r} must be 'mean_std' or 'min_max', got {mode!r}")
            entry = stats[feature]
            if mode == "mean_std":
                shift, scale = entry["mean"], entry["std"]
            else:
                low, high = np.asarray(entry["min"], dtype=np.float64), np.asarray(entry["max"], dtype=np.float64)
                shift, scale = (high + low) / 2.0, (high - low) / 2.0
            shift = torch.as_tensor(np.asarray(shift, dtype=np.float32))
            scale = torch.as_tensor(np.asarray(scale, dtype=np.float32))
            scale = torch.where(scale.abs() < _MIN_SCALE, torch.ones_like(scale), scale)
            index = len(self.keys)
            self.register_buffer(f"shift_{index}", shift)
            self.register_buffer(f"scale_{index}", scale)
            self.keys.append(feature_to_key(feature))
            self.modes[feature] = mode

    def _affine(self) -> Iterable[tuple[NestedKey, torch.Tensor, torch.Tensor]]:
        for index, key in enumerate(self.keys):
            yield key, getattr(self, f"shift_{index}"), getattr(self, f"scale_{index}")

    def _targets(self, td: TensorDictBase, key: NestedKey) -> Iterable[NestedKey]:
        base = (key,) if isinstance(key, str) else tuple(key)
        for prefix in [()] + self.extra_prefixes:
            full = prefix + base
            if full in td.keys(True, True):
                yield full

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Normalise every configured entry of `td` (and its next/goal copies)."""
        for key, shift, scale in self._affine():
            for target in self._targets(td, key):
                value = td.get(target)
                td.set(target, (value.to(scale.dtype) - shift) / scale)
        return td

    def inverse(self, td: TensorDictBase) -> TensorDictBase:
        """Undo `forward` (e.g. map a policy's `[-1, 1]` action to the env's range)."""
        for key, shift, scale in self._affine():
            for target in self._targets(td, key):
                td.set(target, td.get(target) * scale + shift)
        return td

    def extra_repr(self) -> str:
        return ", ".join(f"{k}: {m}" for k, m in self.modes.items())
