"""Export frames of dataset rows.

Internal data is REP-103 (x forward, y left, angles counter-clockwise). SimLingo and CARLA use
y to the right (``carla``): the export mirrors every ego-frame y, heading and lateral velocity of
a row. The anchor ids and soft targets do not change (they are computed in REP-103 against the
codebook; mirror the codebook's anchors the same way to use them in the CARLA frame).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from anchortools.dataset.scene import AGENT_FEATURES
from anchortools.schema import is_xy_type, xy_array, xy_numpy

__all__ = ["FRAMES", "XY_COLUMNS", "points_to_frame", "to_frame"]

#: Export frames ``make-dataset --frame`` accepts.
FRAMES = ("rep103", "carla")
#: Row columns holding ego-frame (x, y) points: nested ``(points, 2)`` lists
#: (:func:`anchortools.schema.xy_type`) and single ``[2]`` points (``target_point*``).
XY_COLUMNS = (
    "trajectory",
    "expert_future",
    "dream_trajectory",
    "target_point",
    "target_point_next",
    "history",
    "path",
)
#: Agent features that change sign under the y mirror.
_AGENT_MIRRORED = ("y", "heading", "vy")


def _mirror(col: pa.FixedSizeListArray | pa.ChunkedArray, sign: np.ndarray) -> pa.Array:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    width = arr.type.list_size
    # .values keeps the slots of null rows (flatten() would drop them)
    child = arr.values.slice(arr.offset * width, len(arr) * width)
    values = child.to_numpy(zero_copy_only=False).reshape(-1, width)
    mask = arr.is_null().to_numpy(zero_copy_only=False) if arr.null_count else None
    out = (values * sign[None, :]).astype(np.float32).reshape(-1)
    if mask is None:
        return pa.FixedSizeListArray.from_arrays(pa.array(out), width)
    return pa.FixedSizeListArray.from_arrays(pa.array(out), width, mask=pa.array(mask))


def _mirror_xy(col: pa.FixedSizeListArray | pa.ChunkedArray) -> pa.Array:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    xy = points_to_frame(np.nan_to_num(xy_numpy(arr)), "carla")
    return xy_array(xy, mask=arr.is_null().to_numpy(zero_copy_only=False)
                    if arr.null_count else None)


def _check(frame: str) -> None:
    if frame not in FRAMES:
        raise ValueError(f"unknown frame {frame!r} (one of {', '.join(FRAMES)})")


def points_to_frame(xy: np.ndarray, frame: str) -> np.ndarray:
    """Ego-frame points ``(..., 2)`` in the export ``frame`` (a copy; e.g. a codebook's anchors
    for a ``carla`` dataset)."""
    _check(frame)
    out = np.array(xy, copy=True)
    if frame == "carla":
        out[..., 1] *= -1.0
    return out


def to_frame(table: pa.Table, frame: str) -> pa.Table:
    """Rows in the export ``frame`` (``rep103``: unchanged; ``carla``: y to the right)."""
    _check(frame)
    if frame == "rep103":
        return table
    for name in XY_COLUMNS:
        i = table.schema.get_field_index(name)
        field = table.schema.field(name)
        if is_xy_type(field.type):
            table = table.set_column(i, field, _mirror_xy(table.column(i)))
        else:
            sign = np.tile([1.0, -1.0], field.type.list_size // 2)
            table = table.set_column(i, field, _mirror(table.column(i), sign))
    i = table.schema.get_field_index("agents")
    f = len(AGENT_FEATURES)
    per = np.array([-1.0 if a in _AGENT_MIRRORED else 1.0 for a in AGENT_FEATURES])
    sign = np.tile(per, table.schema.field("agents").type.list_size // f)
    return table.set_column(i, table.schema.field("agents"), _mirror(table.column(i), sign))
