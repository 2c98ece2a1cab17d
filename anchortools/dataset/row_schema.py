"""The columns of a dataset row (:func:`row_schema`) and the column groups readers rely on."""

from __future__ import annotations

import pyarrow as pa

from anchortools.dataset.scene import AGENT_FEATURES
from anchortools.schema import point_field, xy_field

__all__ = ["MODEL_COLUMNS", "NULLABLE_COLUMNS", "row_schema"]


#: Dataset columns that are null where they do not apply (outside dream rows; no camera).
NULLABLE_COLUMNS = ("dream_trajectory", "dream_mode", "instruction_type", "safe",
                    "unsafe_reason", "frame_ref")
#: The numeric columns the model reads; never null, so PyTorch's default collate batches them.
MODEL_COLUMNS = ("trajectory", "anchor_id", "topn_ids", "topn_weights", "target_point",
                 "target_point_next", "command", "speed", "history", "agents", "agents_mask")


def row_schema(
    steps: int, history_steps: int, path_points: int, max_agents: int, top_n: int,
    frame: str = "rep103",
) -> pa.Schema:
    """Columns of a dataset row (fixed-size lists map to numpy without copies; the geometry
    columns, nested ``(points, 2)`` lists and ``[2]`` points, carry unit / frame / shape
    metadata in the export ``frame``)."""

    def vec(n: int, t: pa.DataType = pa.float32()) -> pa.DataType:
        return pa.list_(t, n)

    frame_ref = pa.struct(
        [
            ("source", pa.string()),
            ("sensor", pa.string()),
            ("t_ns", pa.int64()),
            ("format", pa.string()),
            ("offset", pa.int64()),
        ]
    )
    f = len(AGENT_FEATURES)
    return pa.schema(
        [
            pa.field("sample_id", pa.string(), nullable=False),
            pa.field("log_id", pa.string(), nullable=False),
            pa.field("t0_ns", pa.int64(), nullable=False),
            pa.field("kind", pa.string(), nullable=False),
            pa.field("prompt", pa.string(), nullable=False),
            pa.field("answer", pa.string(), nullable=False),
            xy_field("trajectory", steps, frame),
            pa.field("anchor_id", pa.int16(), nullable=False),
            pa.field("anchor_dist", pa.float32(), nullable=False),
            pa.field("topn_ids", vec(top_n, pa.int16()), nullable=False),
            pa.field("topn_weights", vec(top_n), nullable=False),
            xy_field("expert_future", steps, frame),
            xy_field("dream_trajectory", steps, frame, nullable=True),
            point_field("target_point", frame),
            point_field("target_point_next", frame),
            pa.field("command", pa.int8(), nullable=False),
            pa.field("nav_source", pa.string(), nullable=False),
            pa.field("speed", pa.float32(), nullable=False),
            xy_field("history", history_steps, frame),
            xy_field("path", path_points, frame),
            pa.field("agents", vec(max_agents * f), nullable=False),
            pa.field("agents_mask", vec(max_agents, pa.bool_()), nullable=False),
            pa.field("frame_ref", frame_ref, nullable=True),
            pa.field("dream_mode", pa.string(), nullable=True),
            pa.field("instruction_type", pa.string(), nullable=True),
            pa.field("safe", pa.bool_(), nullable=True),
            pa.field("unsafe_reason", pa.string(), nullable=True),
        ]
    )
