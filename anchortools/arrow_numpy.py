"""numpy <-> Arrow through buffers, for the columns the stores hold (fixed-width numbers,
strings). pyarrow's own conversions (``pa.array``, ``to_numpy``, even zero-copy) import pandas
on first use (0.3-0.4 s of CPU a process); a stage that only moves such columns needs none of it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import pyarrow as pa

__all__ = ["arrow_from_numpy", "arrow_strings", "numpy_from_arrow"]

_NP_ARROW: dict[np.dtype[Any], pa.DataType] = {
    np.dtype(t): f() for t, f in (
        (np.int8, pa.int8), (np.int16, pa.int16), (np.int32, pa.int32), (np.int64, pa.int64),
        (np.uint8, pa.uint8), (np.uint16, pa.uint16), (np.uint32, pa.uint32),
        (np.uint64, pa.uint64), (np.float16, pa.float16), (np.float32, pa.float32),
        (np.float64, pa.float64))
}
_ARROW_NP = {t: d for d, t in _NP_ARROW.items()}


def arrow_from_numpy(a: np.ndarray, mask: np.ndarray | None = None) -> pa.Array:
    """A 1-D numeric numpy array as an Arrow array (its buffer shared); ``mask``: True where
    the value is null (none: no nulls)."""
    a = np.ascontiguousarray(a)
    if a.ndim != 1 or a.dtype not in _NP_ARROW:
        raise TypeError(f"a 1-D array of a fixed-width number type, got {a.dtype} {a.shape}")
    if mask is None or not np.any(mask):
        return pa.Array.from_buffers(_NP_ARROW[a.dtype], len(a), [None, pa.py_buffer(a)],
                                     null_count=0)
    valid = np.packbits(~np.asarray(mask, bool), bitorder="little")
    return pa.Array.from_buffers(_NP_ARROW[a.dtype], len(a),
                                 [pa.py_buffer(valid), pa.py_buffer(a)],
                                 null_count=int(np.count_nonzero(mask)))


def numpy_from_arrow(arr: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """An Arrow array as numpy: a view of its buffer for a fixed-width number type without
    nulls (chunks joined), pyarrow's ``to_numpy`` for anything else."""
    dtype = _ARROW_NP.get(arr.type)
    if isinstance(arr, pa.ChunkedArray):
        if dtype is not None and arr.num_chunks != 1:  # (combine_chunks of none: pa.array)
            return (np.concatenate([numpy_from_arrow(c) for c in arr.chunks])
                    if arr.num_chunks else np.zeros(0, dtype))
        arr = arr.chunk(0) if arr.num_chunks == 1 else arr.combine_chunks()
    if dtype is None or arr.null_count:
        return np.asarray(arr.to_numpy(zero_copy_only=False))
    buf = arr.buffers()[1]
    if buf is None or not len(arr):
        return np.zeros(0, dtype)
    return np.frombuffer(buf, dtype, count=len(arr), offset=arr.offset * dtype.itemsize)


def arrow_strings(values: Iterable[str]) -> pa.Array:
    """Python strings as an Arrow ``string`` array."""
    data = [v.encode() for v in values]
    offsets = np.zeros(len(data) + 1, np.int64)
    offsets[1:] = np.cumsum(np.fromiter(map(len, data), np.int64, len(data)))
    if offsets[-1] >= 2**31 - 1:  # more than a string array's int32 offsets hold
        return pa.array([d.decode() for d in data], pa.string())
    return pa.Array.from_buffers(pa.string(), len(data),
                                 [None, pa.py_buffer(offsets.astype(np.int32)),
                                  pa.py_buffer(b"".join(data))], null_count=0)
