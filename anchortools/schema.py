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
#: ``source`` is the log file's absolute path, ``sensor`` the topic or camera name, ``format``
#: the encoding (``jpeg``, ``png`` ...), ``offset`` a reader-specific locator (e.g. the MCAP
#: message's log time, or -1).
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


def samples_schema(history_steps: int, steps: int, path_points: int) -> pa.Schema:
    """Schema of the sample store for a trajectory spec (fixed-size lists map to numpy)."""

    def vec(n: int) -> pa.DataType:
        return pa.list_(pa.float32(), n)

    return pa.schema(
        [
            pa.field("sample_id", pa.string(), nullable=False),
            pa.field("log_id", pa.string(), nullable=False),
            pa.field("segment", pa.int32(), nullable=False),
            pa.field("t0_ns", pa.int64(), nullable=False),
            pa.field("history", vec(history_steps * 2), nullable=False),
            pa.field("future", vec(steps * 2), nullable=False),
            pa.field("path", vec(path_points * 2), nullable=False),
            pa.field("speed", pa.float32(), nullable=False),
            pa.field("accel", pa.float32(), nullable=False),
            pa.field("yaw_rate", pa.float32(), nullable=False),
            pa.field("target_point", vec(2), nullable=False),
            pa.field("target_point_next", vec(2), nullable=False),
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
