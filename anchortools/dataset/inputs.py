"""What a dataset is made from, read and checked: sample parts grouped by log, log-store
partitions, and the finite numeric columns the rows need (a bad one refused, naming its file)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from anchortools.errors import InputError, squash
from anchortools.schema import AGENTS_SCHEMA, FRAMES_SCHEMA, is_xy_type, xy_numpy
from anchortools.store import file_sha256, read_json, read_manifest, read_parquet, table_logs

__all__ = [
    "AGENT_COLUMNS",
    "FRAME_COLUMNS",
    "SAMPLE_COLUMNS",
    "finite_agents",
    "finite_column",
    "log_partitions",
    "read_parts",
    "read_residual_scales",
    "sample_groups",
    "vector_column",
    "xy_column",
]


def sample_groups(samples_dir: Path) -> dict[str, list[Path]]:
    """``{log_id: [parquet part, ...]}`` of a sample store (:func:`anchortools.store.table_logs`).
    """
    return table_logs(samples_dir, "samples")


def log_partitions(logs_dir: Path, table: str) -> dict[str, list[Path]]:
    """``{log_id: [parquet part, ...]}`` of one table of a log store (empty if it has none)."""
    return table_logs(logs_dir, table, optional=True)


#: The residual-stats scales a dataset carries (``info.json`` ``residuals.scales``) and a run
#: uses to scale its flow targets.
RESIDUAL_SCALES = ("residual_std", "full_std")


def read_residual_scales(path: str | Path, codebook_sha256: str) -> dict[str, Any]:
    """A ``residual-stats`` output (its folder or its ``residuals.json``), checked: made for
    the codebook ``codebook_sha256``, with positive finite :data:`RESIDUAL_SCALES`.

    Returns ``{"path", "residuals_json_sha256", "codebook_sha256", "scales"}`` (the scales
    :data:`RESIDUAL_SCALES` only), what ``info.json`` records under ``residuals``.

    Raises:
        InputError: no residuals.json, another kind, another codebook, or no positive scales.
    """
    file = Path(path) / "residuals.json" if Path(path).is_dir() else Path(path)
    if not file.is_file():
        raise InputError(path, "no residuals.json (a residual-stats output folder)")
    read_manifest(file.parent, kind="residuals")
    res = read_json(file, kind="residuals")
    if res.get("codebook_sha256") != codebook_sha256:
        raise InputError(file, "residual statistics were computed for another codebook")
    scales = res.get("scales")
    if not isinstance(scales, dict) or not all(
        isinstance(scales.get(k), (int, float)) and math.isfinite(scales[k]) and scales[k] > 0
        for k in RESIDUAL_SCALES
    ):
        raise InputError(file, "residuals.json has no positive scales.residual_std / full_std")
    return {"path": str(file.absolute()), "residuals_json_sha256": file_sha256(file),
            "codebook_sha256": codebook_sha256,
            "scales": {k: float(scales[k]) for k in RESIDUAL_SCALES}}


#: Columns of the inputs every row is made from (a part lacking one is refused, naming it).
SAMPLE_COLUMNS = ("sample_id", "t0_ns", "history", "future", "path", "speed", "accel",
                   "yaw_rate", "target_point", "target_point_next", "command")
AGENT_COLUMNS = tuple(n for n in AGENTS_SCHEMA.names if n != "log_id")
FRAME_COLUMNS = tuple(n for n in FRAMES_SCHEMA.names if n != "log_id")


def finite_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    """A numeric column as float64; NaN, inf or nulls (which would reach prompts) refused."""
    arr = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)  # null -> NaN
    bad = int((~np.isfinite(arr)).sum())
    if bad:
        raise InputError(path, f"column {name!r} has {bad} NaN, inf or null value(s)")
    return arr


def finite_agents(table: pa.Table, log: str, warnings: list[str]) -> pa.Table:
    """Agent rows with a finite position and heading (the rest dropped and counted: a NaN there
    would reach the rows' agents and their prompts)."""
    ok = np.ones(table.num_rows, bool)
    for name in ("x", "y", "yaw"):
        ok &= np.isfinite(table.column(name).to_numpy(zero_copy_only=False).astype(np.float64))
    if ok.all():
        return table
    warnings.append(f"log {log}: dropped {int((~ok).sum())} agent row(s) with NaN or inf "
                    "x, y or yaw")
    return table.filter(pa.array(ok))


def read_parts(
    files: list[Path], columns: list[str] | None = None, required: tuple[str, ...] = ()
) -> pa.Table:
    """The parts as one table (parts whose columns differ refused, naming the first)."""
    tables = [read_parquet(f, columns, required=required) for f in files]
    try:
        return pa.concat_tables(tables)
    except (pa.ArrowInvalid, KeyError) as err:
        raise InputError(files[0], f"parts differ: {squash(err)}") from None


def xy_column(table: pa.Table, name: str, points: int, path: Path) -> np.ndarray:
    """An (x, y) column of ``points`` points (:func:`anchortools.schema.xy_type`) as float64
    ``(rows, points, 2)``; another type, nulls, NaN or inf refused."""
    col = table.column(name)
    if not is_xy_type(col.type, points):
        raise InputError(path, f"column {name!r} is {col.type}, expected "
                         f"fixed_size_list<fixed_size_list<float>[2]>[{points}]")
    arr = xy_numpy(col).astype(np.float64)
    if not np.isfinite(arr).all():
        raise InputError(path, f"column {name!r} has nulls, NaN or inf")
    return arr


def vector_column(table: pa.Table, name: str, width: int, path: Path) -> np.ndarray:
    """A ``fixed_size_list[width]`` column as float64 ``(rows, width)``; another type, NaN or
    inf refused."""
    col = table.column(name).combine_chunks()
    if not pa.types.is_fixed_size_list(col.type) or col.type.list_size != width:
        raise InputError(path, f"column {name!r} is {col.type}, expected fixed_size_list[{width}]")
    arr = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(table), width)
    if not np.isfinite(arr).all():
        raise InputError(path, f"column {name!r} has NaN or inf")
    return arr
