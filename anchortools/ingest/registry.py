"""Format name -> reader function. Readers are imported lazily, so a missing optional
dependency only matters for the format that needs it."""

from __future__ import annotations

import importlib
from pathlib import Path

from anchortools.errors import InputError
from anchortools.ingest.base import ReadFn

__all__ = ["CHUNK_PARALLEL", "READERS", "reader_for"]

#: ``format -> "module:function"``; every function follows :class:`~anchortools.ingest.base.ReadFn`.
READERS: dict[str, str] = {
    "mcap": "anchortools.ingest.mcap_reader:read_mcap",
    "ros1": "anchortools.ingest.bag_reader:read_ros1",
    "ros2": "anchortools.ingest.bag_reader:read_ros2",
    "parquet": "anchortools.ingest.table_reader:read_table_file",
    "csv": "anchortools.ingest.table_reader:read_table_file",
    "feather": "anchortools.ingest.table_reader:read_table_file",
    "kitti": "anchortools.ingest.pose_files:read_kitti",
    "comma2k19": "anchortools.ingest.pose_files:read_comma2k19",
}

#: Formats whose reader splits one file between worker processes (a ``workers`` keyword).
CHUNK_PARALLEL: frozenset[str] = frozenset({"mcap"})


def reader_for(fmt: str, path: str | Path) -> ReadFn:
    """The reader function of a format.

    Raises:
        InputError: the format is not known.
    """
    target = READERS.get(fmt)
    if target is None:
        raise InputError(path, f"unknown format {fmt!r} (known: {', '.join(sorted(READERS))})")
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)  # type: ignore[no-any-return]
