"""Column contracts of every store (see DESIGN.md, "Stores").

The pyarrow schemas here are the single source of truth for column names and types. Readers
may glob ``TABLE/**/*.parquet`` with polars, pyarrow, DuckDB or HF datasets.
"""

from __future__ import annotations

import pyarrow as pa

__all__ = [
    "AGENTS_SCHEMA",
    "FORMAT_VERSION",
    "FRAMES_SCHEMA",
    "NAV_SOURCES",
    "POSES_SCHEMA",
    "ROUTES_SCHEMA",
    "samples_schema",
    "targets_schema",
]

#: Version of every on-disk format written by this release (manifest.json, info.json, tables).
FORMAT_VERSION = 1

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


def xy_field(name: str, points: int, frame: str = "rep103", nullable: bool = False
             ) -> pa.Field:
    """A column of ``points`` ego-frame (x, y) points in metres, stored flat as a fixed-size list
    of ``points * 2`` float32 (``x0, y0, x1, y1, ...``; numpy reshapes it to ``(points, 2)``
    without a copy), with field metadata ``unit``, ``frame``, ``shape`` and ``layout``."""
    meta = {"unit": "m", "frame": FRAME_TEXT[frame], "shape": f"[{points}, 2]",
            "layout": "x0, y0, x1, y1, ... (points x 2, row-major)"}
    return pa.field(name, pa.list_(pa.float32(), 2 * points), nullable=nullable,
                    metadata={k.encode(): v.encode() for k, v in meta.items()})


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
            xy_field("target_point", 1),
            xy_field("target_point_next", 1),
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
