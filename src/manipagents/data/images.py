"""PNG images as LeRobot stores them in parquet (`image` features)."""

from __future__ import annotations

import io
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

from .boundary import reading
from .errors import DatasetError
from .format import FeatureSpec

__all__ = ["decode_image_column", "encode_png_column"]


_MODES = {1: "L", 3: "RGB", 4: "RGBA"}


def _decode_one(data: bytes | None, path: str | None, base: Path, channels: int) -> np.ndarray:
    from PIL import Image

    source = io.BytesIO(data) if data is not None else base / path
    with Image.open(source) as img:
        mode = _MODES.get(channels, "RGB")
        arr = np.asarray(img if img.mode == mode else img.convert(mode))
    return arr[..., None] if arr.ndim == 2 else arr


def decode_image_column(
    column: pa.Array | pa.ChunkedArray,
    spec: FeatureSpec,
    out: np.ndarray,
    *,
    base: Path,
    where: Callable[[int], str],
    threads: int = 2,
) -> None:
    """Decode a column of `{bytes, path}` structs into `out` (`[n, H, W, C]` uint8).

    A struct without bytes is read from `path` relative to `base` (the dataset root).
    `where(i)` names row `i` in error messages.
    """
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    data = column.field("bytes").to_pylist()
    paths = (
        column.field("path").to_pylist() if column.type.get_field_index("path") >= 0 else [None] * len(data)
    )

    def work(i: int) -> None:
        if data[i] is None and paths[i] is None:
            raise DatasetError(f"{where(i)}: image {spec.name!r} has neither bytes nor a path")
        with reading(where(i), f"image {spec.name!r}"):
            arr = _decode_one(data[i], paths[i], base, spec.shape[-1])
        if arr.shape != spec.shape:
            raise DatasetError(
                f"{where(i)}: image {spec.name!r} has shape {arr.shape} (H, W, C); "
                f"meta/info.json declares {spec.shape}"
            )
        out[i] = arr

    if threads > 1 and len(data) > 64:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(work, range(len(data))))
    else:
        for i in range(len(data)):
            work(i)


def encode_png_column(frames: np.ndarray, *, compress_level: int = 1) -> pa.Array:
    """Encode `[n, H, W, C]` uint8 frames as LeRobot's `{bytes, path}` PNG structs."""
    from PIL import Image

    blobs = []
    for frame in frames:
        buf = io.BytesIO()
        Image.fromarray(frame.squeeze(-1) if frame.shape[-1] == 1 else frame).save(
            buf, format="PNG", compress_level=compress_level
        )
        blobs.append(buf.getvalue())
    paths = [f"frame-{i:06d}.png" for i in range(len(blobs))]
    return pa.StructArray.from_arrays(
        [pa.array(blobs, pa.binary()), pa.array(paths, pa.string())], names=["bytes", "path"]
    )
