"""Read a dataset folder as numpy batches (no torch needed).

Fixed-size list columns come back as arrays of their shape: the nested (x, y) columns
``trajectory``, ``expert_future`` and ``dream_trajectory`` as ``(B, T, 2)`` (NaN rows where a
row has no dream), ``history`` ``(B, H, 2)``, ``path`` ``(B, P, 2)``; the points
``target_point`` / ``target_point_next`` ``(B, 2)``, ``agents`` ``(B, max_agents, F)``;
strings as object arrays; ``frame_ref`` and ``image`` as lists of dicts (or None),
``history_images`` as a list of lists of them.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchortools.dataset.split import SPLITS
from anchortools.errors import InputError, one_line
from anchortools.schema import is_xy_type, xy_numpy
from anchortools.store import parquet_schema, read_manifest

__all__ = ["iter_batches", "read_info", "split_files", "table_to_numpy"]


def read_info(dataset_dir: str | Path) -> dict[str, Any]:
    """The checked ``info.json`` of a dataset folder (its ``manifest.json`` is checked too).

    Raises:
        InputError: no or unreadable ``info.json`` / ``manifest.json``, or not a dataset.
        CompatibilityError: a format version this release does not know.
    """
    info = read_manifest(dataset_dir, kind="dataset", name="info.json")
    read_manifest(dataset_dir, kind="dataset")
    ipath = Path(dataset_dir) / "info.json"
    for key, typ in (("spec", dict), ("codebook", dict), ("splits", dict),
                     ("max_agents", int), ("agent_features", list)):
        if not isinstance(info.get(key), typ):
            raise InputError(ipath, f"has no {key!r} {typ.__name__}")
    if not isinstance(info["codebook"].get("sha256"), str):
        raise InputError(ipath, "has no codebook.sha256")
    return info


def split_files(dataset_dir: str | Path, split: str) -> list[Path]:
    """The split's Parquet files in order (empty for an empty split)."""
    if split not in SPLITS:
        raise InputError(dataset_dir, f"unknown split {split!r} (known: {', '.join(SPLITS)})")
    d = Path(dataset_dir) / split
    return (
        sorted(d.glob("part-*.parquet"), key=lambda p: int(p.stem.split("-")[1]))
        if d.is_dir()
        else []
    )


def table_to_numpy(table: pa.Table, info: dict[str, Any]) -> dict[str, Any]:
    """Convert a table of dataset rows to a dict of numpy arrays (see the module docstring)."""
    out: dict[str, Any] = {}
    n = table.num_rows
    shapes = {"agents": (int(info["max_agents"]), len(info["agent_features"]))}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type) and pa.types.is_struct(col.type.value_type):
            out[name] = col.to_pylist()  # history_images: per row a list of image cells
        elif is_xy_type(col.type):
            out[name] = xy_numpy(col)  # (n, points, 2); NaN rows where null
        elif pa.types.is_fixed_size_list(col.type):
            width = col.type.list_size
            flat = (
                col.flatten()
                if col.null_count == 0
                else col.values.slice(col.offset * width, n * width)
            )
            arr = flat.to_numpy(zero_copy_only=False).reshape(n, width)
            if col.null_count:
                arr = arr.astype(np.float32)
                arr[~col.is_valid().to_numpy(zero_copy_only=False)] = np.nan
            if name in shapes:
                arr = arr.reshape(n, *shapes[name])
            out[name] = arr
        elif pa.types.is_struct(col.type):
            out[name] = col.to_pylist()
        elif pa.types.is_string(col.type) or (pa.types.is_boolean(col.type) and col.null_count):
            out[name] = np.array(col.to_pylist(), dtype=object)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def iter_batches(
    dataset_dir: str | Path,
    split: str,
    batch_size: int,
    columns: Sequence[str] | None = None,
) -> Iterator[dict[str, Any]]:
    """Yield dicts of numpy arrays of at most ``batch_size`` rows, in file order."""
    if batch_size < 1:
        raise InputError(dataset_dir, f"batch_size must be >= 1, got {batch_size}")
    info = read_info(dataset_dir)
    cols = list(columns) if columns is not None else None
    for f in split_files(dataset_dir, split):
        parquet_schema(f, cols or ())
        try:
            it = pq.ParquetFile(f).iter_batches(batch_size=batch_size, columns=cols)
            while (rb := next(it, None)) is not None:
                yield table_to_numpy(pa.Table.from_batches([rb]), info)
        except (OSError, pa.ArrowException) as err:
            raise InputError(f, f"unreadable Parquet file: {one_line(err)}") from None
