"""Per-episode feature statistics and their aggregation, as LeRobot records them.

For a feature with values ``x`` over the ``n`` frames of an episode: ``min``, ``max``,
``mean``, ``std`` (population) per dimension and ``count = [n]``. Images are reduced
per channel over all pixels, scaled to ``[0, 1]`` and shaped ``(C, 1, 1)``. Episodes
combine by the parallel-variance rule (LeRobot ``aggregate_stats``):
``mean = Σ n_i mean_i / N`` and ``var = Σ n_i (std_i² + (mean_i − mean)²) / N``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["feature_stats", "aggregate_stats"]


def feature_stats(values: np.ndarray, *, visual: bool = False) -> dict[str, np.ndarray]:
    """Statistics of one feature over the first axis of ``values``.

    ``values`` is ``[n, *shape]``; images are ``[n, H, W, C]`` uint8.
    """
    n = values.shape[0]
    if visual:
        x = values.reshape(-1, values.shape[-1]).astype(np.float64) / 255.0
        shape = (values.shape[-1], 1, 1)
    else:
        x = values.reshape(n, -1).astype(np.float64)
        shape = values.shape[1:] if values.ndim > 1 else (1,)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
    }
    out = {k: v.reshape(shape) for k, v in stats.items()}
    out["count"] = np.array([n], dtype=np.int64)
    return out


def aggregate_stats(
    per_episode: Iterable[dict[str, dict[str, np.ndarray]]],
) -> dict[str, dict[str, np.ndarray]]:
    """Combine per-episode statistics ``{feature: {stat: array}}`` into dataset statistics."""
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
