"""Per-episode feature statistics and their aggregation, as LeRobot records them.

For a feature with values `x` over the `n` frames of an episode: `min`, `max`,
`mean`, `std` (population) per dimension and `count = [n]`. Images are reduced
per channel over all pixels, scaled to `[0, 1]` and shaped `(C, 1, 1)`. Episodes
combine by the parallel-variance rule (LeRobot `aggregate_stats`):
`mean = Σ n_i mean_i / N` and `var = Σ n_i (std_i² + (mean_i − mean)²) / N`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["feature_stats", "episode_stats", "aggregate_stats"]


def _columns_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """min / max / mean / population std of each column of the float64 matrix `x`."""
    with np.errstate(invalid="ignore"):  # NaN / inf in the data give NaN statistics
        mean = x.mean(axis=0)
        centred = x - mean
        return {
            "min": x.min(axis=0),
            "max": x.max(axis=0),
            "mean": mean,
            "std": np.sqrt(np.einsum("ij,ij->j", centred, centred) / len(x)),
        }


def feature_stats(values: np.ndarray, *, visual: bool = False) -> dict[str, np.ndarray]:
    """Statistics of one feature over the first axis of `values`.

    `values` is `[n, *shape]`; images are `[n, H, W, C]` uint8.
    """
    n = values.shape[0]
    if visual:
        out = _image_stats(values)
    else:
        shape = values.shape[1:] if values.ndim > 1 else (1,)
        x = values.reshape(n, -1).astype(np.float64)
        out = {k: v.reshape(shape) for k, v in _columns_stats(x).items()}
    out["count"] = np.array([n], dtype=np.int64)
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of uint8 `[n, H, W, C]` frames in `[0, 1]`, computed
    exactly from each channel's 256-bin histogram."""
    levels = np.arange(256) / 255.0
    stats: dict[str, list[float]] = {"min": [], "max": [], "mean": [], "std": []}
    for c in range(frames.shape[-1]):
        hist = np.bincount(frames[..., c].ravel(), minlength=256).astype(np.float64)
        p = hist / hist.sum()
        mean = float(p @ levels)
        present = np.flatnonzero(hist)
        stats["min"].append(levels[present[0]])
        stats["max"].append(levels[present[-1]])
        stats["mean"].append(mean)
        stats["std"].append(float(np.sqrt(p @ (levels - mean) ** 2)))
    return {k: np.array(v).reshape(-1, 1, 1) for k, v in stats.items()}


def episode_stats(values: dict[str, np.ndarray], visual: set[str]) -> dict[str, dict[str, np.ndarray]]:
    """`feature_stats` of every feature of one episode (`[n, *shape]` arrays).

    The non-visual features are reduced together, as the columns of one matrix.
    """
    out = {name: feature_stats(values[name], visual=True) for name in values if name in visual}
    names = [name for name in values if name not in visual]
    if not names:
        return out
    n = len(values[names[0]])
    blocks = [values[name].reshape(n, -1) for name in names]
    stats = _columns_stats(np.concatenate(blocks, axis=1, dtype=np.float64))
    start = 0
    for name, block in zip(names, blocks, strict=True):
        shape = values[name].shape[1:] or (1,)
        stop = start + block.shape[1]
        out[name] = {k: v[start:stop].reshape(shape) for k, v in stats.items()}
        out[name]["count"] = np.array([n], dtype=np.int64)
        start = stop
    return {name: out[name] for name in values}


def aggregate_stats(
    per_episode: Iterable[dict[str, dict[str, np.ndarray]]],
) -> dict[str, dict[str, np.ndarray]]:
    """Combine per-episode statistics `{feature: {stat: array}}` into dataset statistics."""
    grouped: dict[str, list[dict[str, np.ndarray]]] = {}
    for stats in per_episode:
        for name, s in stats.items():
            grouped.setdefault(name, []).append(s)
    out = {}
    for name, items in grouped.items():
        counts = np.array([float(np.asarray(s["count"]).reshape(-1)[0]) for s in items])
        total = counts.sum()
        means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in items])
        var = np.stack([np.asarray(s["std"], dtype=np.float64) ** 2 for s in items])
        w = counts.reshape(-1, *([1] * (means.ndim - 1)))
        with np.errstate(invalid="ignore"):
            mean = (means * w).sum(axis=0) / total
            variance = ((var + (means - mean) ** 2) * w).sum(axis=0) / total
        out[name] = {
            "min": np.min(np.stack([np.asarray(s["min"], dtype=np.float64) for s in items]), axis=0),
            "max": np.max(np.stack([np.asarray(s["max"], dtype=np.float64) for s in items]), axis=0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": np.array([int(total)], dtype=np.int64),
        }
    return out
