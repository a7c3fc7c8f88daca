"""Arrow columns ↔ numpy arrays for LeRobot features.

LeRobot stores a feature of shape `(1,)` as one scalar per row, a vector as a
(fixed-size) list, a `d`-dimensional array as `d` nested lists and an `image`
feature as a struct `{"bytes": PNG bytes, "path": file name}`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .errors import DatasetError, suggest
from .format import FeatureSpec

__all__ = ["check_schema", "column_to_numpy", "numpy_to_arrow", "arrow_type", "IMAGE_TYPE"]

IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _unwrap(t: pa.DataType) -> pa.DataType:
    return t.storage_type if isinstance(t, pa.ExtensionType) else t


def _is_list(t: pa.DataType) -> bool:
    return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)


def _describe(t: pa.DataType) -> tuple[int, pa.DataType]:
    """Nesting depth of list types and the leaf type."""
    depth, t = 0, _unwrap(t)
    while _is_list(t):
        depth, t = depth + 1, _unwrap(t.value_type)
    return depth, t


def _expected_depths(spec: FeatureSpec) -> tuple[int, ...]:
    return (0, 1) if spec.is_scalar else (len(spec.shape),)


def check_schema(schema: pa.Schema, features: dict[str, FeatureSpec], path: Path) -> None:
    """Check that every column feature is present in `schema` with its declared
    dtype and number of dimensions (vector lengths are checked when reading)."""
    for name, spec in features.items():
        if spec.dtype in ("video", "string"):
            continue
        if name not in schema.names:
            raise DatasetError(
                f"{path}: feature {name!r} is declared in meta/info.json but has no column in "
                f"this file{suggest(name, schema.names)}; columns are {schema.names}"
            )
        t = _unwrap(schema.field(name).type)
        if spec.dtype == "image":
            if not (pa.types.is_struct(t) and t.get_field_index("bytes") >= 0):
                raise DatasetError(
                    f"{path}: image feature {name!r} has column type {t}; expected a struct "
                    "{bytes: binary, path: string} holding PNG bytes"
                )
            continue
        depth, leaf = _describe(t)
        try:
            leaf_dtype = np.dtype(leaf.to_pandas_dtype())
        except (NotImplementedError, TypeError):
            leaf_dtype = None
        if depth not in _expected_depths(spec) or leaf_dtype != spec.numpy_dtype:
            raise DatasetError(
                f"{path}: feature {name!r} is declared as {spec.dtype} of shape {spec.shape} "
                f"in meta/info.json but its column has type {t}"
            )


def column_to_numpy(arr: pa.Array | pa.ChunkedArray, spec: FeatureSpec, path: Path) -> np.ndarray:
    """Decode a non-image column to a numpy array of shape `[n, *spec.row_shape]`."""
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    n = len(arr)
    values = arr.storage if isinstance(arr, pa.ExtensionArray) else arr
    dims = list(spec.shape) if _is_list(_unwrap(values.type)) else []
    for size in dims:
        if values.null_count:
            break
        if pa.types.is_fixed_size_list(values.type):
            lengths = np.array([values.type.list_size])
        else:
            lengths = pc.list_value_length(values).to_numpy(zero_copy_only=False)
        if len(values) and (lengths.min() != size or lengths.max() != size):
            bad = int(np.flatnonzero(lengths != size)[0])
            raise DatasetError(
                f"{path}: feature {spec.name!r} is declared with shape {spec.shape} in "
                f"meta/info.json but a row holds {int(lengths[bad])} values where {size} "
                "were expected"
            )
        values = values.flatten()
        if isinstance(values, pa.ExtensionArray):
            values = values.storage
    if values.null_count:
        raise DatasetError(f"{path}: feature {spec.name!r} has missing (null) values")
    out = values.to_numpy(zero_copy_only=False)
    if out.dtype != spec.numpy_dtype:
        out = out.astype(spec.numpy_dtype)
    return out.reshape(n, *spec.row_shape)


def arrow_type(spec: FeatureSpec) -> pa.DataType:
    """The column type LeRobot uses for a feature (scalars for shape `(1,)`)."""
    if spec.dtype == "image":
        return IMAGE_TYPE
    t = pa.from_numpy_dtype(spec.numpy_dtype)
    if not spec.is_scalar:
        for size in reversed(spec.shape):
            t = pa.list_(t, size)
    return t


def numpy_to_arrow(values: np.ndarray, spec: FeatureSpec) -> pa.Array:
    """Encode `values` of shape `[n, *shape]` as the column type of `arrow_type`."""
    values = np.ascontiguousarray(values, dtype=spec.numpy_dtype)
    n = values.shape[0]
    if spec.is_scalar:
        return pa.array(values.reshape(n))
    arr: pa.Array = pa.array(values.reshape(-1))
    for size in reversed(spec.shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, size)
    return arr
