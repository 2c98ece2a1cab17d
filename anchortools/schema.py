"""Column contracts of every store (see DESIGN.md, "Stores").

The pyarrow schemas here are the single source of truth for column names and types. Readers
may glob ``TABLE/**/*.parquet`` with polars, pyarrow, DuckDB or HF datasets.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from anchortools.arrow_numpy import numpy_from_arrow

__all__ = [
    "AGENTS_SCHEMA",
    "FORMAT_VERSION",
    "FRAMES_SCHEMA",
    "NAV_SOURCES",
    "POSES_SCHEMA",
    "ROUTES_SCHEMA",
    "is_point_type",
    "is_xy_type",
    "point_array",
    "point_field",
    "samples_schema",
    "targets_schema",
    "xy_array",
    "xy_field",
    "xy_numpy",
    "xy_type",
]

#: Version of every on-disk format written by this release (manifest.json, info.json, tables).
#: 2: the ego-frame trajectory columns are nested fixed-size lists ``(T, 2)`` (1 stored them
#: flat, ``x0, y0, x1, y1, ...``); a folder of another version is refused, to be rebuilt.
FORMAT_VERSION = 2

#: Ego poses in the log's own world frame. ``segment`` numbers the gap-free runs of a log.
POSES_SCHEMA = pa.schema(
    [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("segment", pa.int32(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("x", pa.float64(), nullable=False),
        pa.field("y", pa.float64(), nullable=False),
        pa.field("z", pa.float64(), nullable=False),
        pa.field("yaw", pa.float64(), nullable=False),
        pa.field("speed", pa.float32(), nullable=True),
    ]
)

#: Other road users, world frame, SI units; heading counter-clockwise from +x.
AGENTS_SCHEMA = pa.schema(
    [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("agent_id", pa.string(), nullable=False),
        pa.field("category", pa.string(), nullable=False),
        pa.field("x", pa.float64(), nullable=False),
        pa.field("y", pa.float64(), nullable=False),
        pa.field("yaw", pa.float64(), nullable=False),
        pa.field("length", pa.float32(), nullable=True),
        pa.field("width", pa.float32(), nullable=True),
        pa.field("vx", pa.float32(), nullable=True),
        pa.field("vy", pa.float32(), nullable=True),
    ]
)

#: References to camera frames (never the pixels): where to find the frame logged at ``t_ns``.
#: ``source`` is the log's absolute path, ``sensor`` the topic or camera name, ``format`` the
#: encoding (``jpeg``, ``png``, a raw encoding such as ``rgb8``), ``offset`` the message's index
#: within its topic in the reader's order (:mod:`anchortools.ingest.frame_sources`), or -1 when
#: ``source`` is an image file. :func:`anchortools.ingest.frame_decode.read_frames` decodes them.
FRAMES_SCHEMA = pa.schema(
    [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("sensor", pa.string(), nullable=False),
        pa.field("source", pa.string(), nullable=False),
        pa.field("format", pa.string(), nullable=False),
        pa.field("offset", pa.int64(), nullable=False),
    ]
)


#: Route messages of a log (``nav_msgs/Path`` and the like), one row per route point, in the
#: log's world frame (the poses' frame: the same transform as the poses). ``t_ns`` is the time
#: of the message (the log's clock), ``seq`` numbers the messages in time order, ``point`` is the
#: point's index within its message (the order of the polyline).
ROUTES_SCHEMA = pa.schema(
    [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("seq", pa.int32(), nullable=False),
        pa.field("point", pa.int32(), nullable=False),
        pa.field("x", pa.float64(), nullable=False),
        pa.field("y", pa.float64(), nullable=False),
    ]
)

#: Values of the sample store's ``nav_source``: target points and command from the log's
#: route, or from the driven path (the fallback where the log has no usable route).
NAV_SOURCES: tuple[str, ...] = ("route", "driven")


#: What the ego-frame geometry columns' metadata says their frame is, per export frame.
FRAME_TEXT: dict[str, str] = {
    "rep103": "ego at t0, ROS REP-103: x forward, y left",
    "carla": "ego at t0, CARLA: x forward, y right",
}


def _meta(meta: dict[str, str]) -> dict[bytes, bytes]:
    return {k.encode(): v.encode() for k, v in meta.items()}


def xy_type(points: int) -> pa.DataType:
    """The type of a column of ``points`` (x, y) points per row: a fixed-size list of
    ``points`` fixed-size lists of 2 float32, shape ``(points, 2)``.

    The child fields stay nullable (Arrow's default): a pickled fixed-size list type loses
    its children's nullability, so tables sent back from worker processes would not match a
    stricter schema (non-null children would decode ~5-10 % faster from Parquet)."""
    if points < 1:
        raise ValueError(f"an xy column needs at least one point, got {points}")
    return pa.list_(pa.list_(pa.float32(), 2), points)


def xy_field(name: str, points: int, frame: str = "rep103", nullable: bool = False
             ) -> pa.Field:
    """A column of ``points`` ego-frame (x, y) points in metres, shape ``(points, 2)``
    (:func:`xy_type`; :func:`xy_numpy` reads it as ``(rows, points, 2)`` without a copy),
    with field metadata ``unit``, ``frame``, ``shape`` and ``layout``."""
    meta = {"unit": "m", "frame": FRAME_TEXT[frame], "shape": f"[{points}, 2]",
            "layout": "points x (x, y): [[x0, y0], [x1, y1], ...]"}
    return pa.field(name, xy_type(points), nullable=nullable, metadata=_meta(meta))


def point_field(name: str, frame: str = "rep103", nullable: bool = False) -> pa.Field:
    """A column of one ego-frame (x, y) point in metres: a fixed-size list of 2 float32, with
    the same metadata as :func:`xy_field` (shape ``[2]``)."""
    meta = {"unit": "m", "frame": FRAME_TEXT[frame], "shape": "[2]", "layout": "x, y"}
    return pa.field(name, pa.list_(pa.float32(), 2), nullable=nullable, metadata=_meta(meta))


def is_xy_type(typ: pa.DataType, points: int | None = None) -> bool:
    """Whether ``typ`` is an :func:`xy_type` (of ``points`` points when given; any float
    width)."""
    return (pa.types.is_fixed_size_list(typ) and (points is None or typ.list_size == points)
            and pa.types.is_fixed_size_list(typ.value_type)
            and typ.value_type.list_size == 2
            and pa.types.is_floating(typ.value_type.value_type))


def is_point_type(typ: pa.DataType) -> bool:
    """Whether ``typ`` is a :func:`point_field`'s type (a fixed-size list of 2 floats)."""
    return (pa.types.is_fixed_size_list(typ) and typ.list_size == 2
            and pa.types.is_floating(typ.value_type))


def xy_array(values: np.ndarray, mask: np.ndarray | None = None) -> pa.FixedSizeListArray:
    """An ``(rows, points, 2)`` array as an :func:`xy_type` column (``mask`` True: a null
    row)."""
    v = np.ascontiguousarray(values, dtype=np.float32)
    if v.ndim != 3 or v.shape[2] != 2:
        raise ValueError(f"xy values must be (rows, points, 2), got {v.shape}")
    inner = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), 2)
    nulls = None if mask is None else pa.array(np.asarray(mask, dtype=bool))
    return pa.FixedSizeListArray.from_arrays(inner, type=xy_type(v.shape[1]), mask=nulls)


def point_array(values: np.ndarray) -> pa.FixedSizeListArray:
    """An ``(rows, 2)`` array as a :func:`point_field` column."""
    v = np.ascontiguousarray(values, dtype=np.float32)
    if v.ndim != 2 or v.shape[1] != 2:
        raise ValueError(f"points must be (rows, 2), got {v.shape}")
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), 2)


def _leaf(values: pa.Array, size: int, length: int, offset: int) -> pa.Array:
    # the child slots of rows [offset, offset + length), null rows included (flatten() would
    # drop them and shift every later row)
    return values.slice(offset * size, length * size)


def _float_numpy(flat: pa.Array) -> np.ndarray:
    # float32 without nulls: a read-only view of the buffer (no pandas import); nulls NaN
    arr = numpy_from_arrow(flat)
    if arr.dtype != np.float32:
        return np.asarray(arr, dtype=np.float32)
    if not flat.null_count:
        arr.flags.writeable = False  # the table's memory: read it, never write through it
    return arr


def xy_numpy(col: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """An :func:`xy_type` column as ``(rows, points, 2)`` float32 (null rows, points and
    values NaN).

    A single chunk without nulls is a read-only view of the Arrow buffer (no copy); several
    chunks are joined in one copy.
    """
    if isinstance(col, pa.ChunkedArray):
        if col.num_chunks == 1:
            return xy_numpy(col.chunk(0))
        if col.num_chunks == 0:
            return np.zeros((0, col.type.list_size, 2), np.float32)
        return np.concatenate([xy_numpy(c) for c in col.chunks])
    if not is_xy_type(col.type):
        raise TypeError(f"not an xy column (fixed_size_list<fixed_size_list<float>[2]>[N]): "
                        f"{col.type}")
    n, points = len(col), col.type.list_size
    inner = _leaf(col.values, points, n, col.offset)
    flat = _leaf(inner.values, 2, len(inner), inner.offset)
    arr = _float_numpy(flat).reshape(n, points, 2)
    if col.null_count or inner.null_count:
        arr = np.array(arr, dtype=np.float32, copy=True)
        arr[inner.is_null().to_numpy(zero_copy_only=False).reshape(n, points)] = np.nan
        arr[col.is_null().to_numpy(zero_copy_only=False)] = np.nan
    return arr


def samples_schema(history_steps: int, steps: int, path_points: int) -> pa.Schema:
    """Schema of the sample store for a trajectory spec (fixed-size lists map to numpy; the
    geometry columns carry unit / frame / shape metadata, :func:`xy_field`)."""

    return pa.schema(
        [
            pa.field("sample_id", pa.string(), nullable=False),
            pa.field("log_id", pa.string(), nullable=False),
            pa.field("segment", pa.int32(), nullable=False),
            pa.field("t0_ns", pa.int64(), nullable=False),
            xy_field("history", history_steps),
            xy_field("future", steps),
            xy_field("path", path_points),
            pa.field("speed", pa.float32(), nullable=False),
            pa.field("accel", pa.float32(), nullable=False),
            pa.field("yaw_rate", pa.float32(), nullable=False),
            point_field("target_point"),
            point_field("target_point_next"),
            pa.field("command", pa.int8(), nullable=False),
            pa.field("nav_source", pa.string(), nullable=False),
            pa.field("split", pa.string(), nullable=False),
        ]
    )


def targets_schema(top_n: int) -> pa.Schema:
    """Schema of the soft-target table for the top-N nearest anchors."""
    return pa.schema(
        [
            pa.field("sample_id", pa.string(), nullable=False),
            pa.field("anchor_id", pa.int16(), nullable=False),
            pa.field("anchor_dist", pa.float32(), nullable=False),
            pa.field("topn_ids", pa.list_(pa.int16(), top_n), nullable=False),
            pa.field("topn_weights", pa.list_(pa.float32(), top_n), nullable=False),
        ]
    )
