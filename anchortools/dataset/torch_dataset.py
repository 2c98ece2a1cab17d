"""A ``torch.utils.data.Dataset`` over one split of a dataset folder (the only torch import).

Each item is a dict: float tensors ``trajectory (T, 2)``, ``expert_future (T, 2)``,
``history (H, 2)``, ``path (P, 2)``, ``target_point (2,)``, ``target_point_next (2,)``,
``speed ()``, ``agents (max_agents, F)``, ``topn_weights (N,)``, ``anchor_dist ()``; long tensors
``anchor_id ()``, ``topn_ids (N,)``, ``command ()``; bool ``agents_mask (max_agents,)``; strings
``prompt``, ``answer``, ``kind``, ``sample_id``, ``log_id``; and ``frame_ref`` flattened to
``frame_source``, ``frame_sensor`` (empty strings) and ``frame_t_ns`` (-1) where there is none.
``torch.utils.data.default_collate`` batches these as they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from anchortools.dataset.reader import read_info, split_files, table_to_numpy
from anchortools.errors import InputError, one_line
from anchortools.store import read_parquet

__all__ = ["AnchorDataset"]

_FLOAT = (
    "trajectory",
    "expert_future",
    "history",
    "path",
    "target_point",
    "target_point_next",
    "speed",
    "agents",
    "topn_weights",
    "anchor_dist",
)
_LONG = ("anchor_id", "topn_ids", "command")
_TEXT = ("prompt", "answer", "kind", "sample_id", "log_id")


def _read_part(path: Path, cols: list[str], info: dict[str, Any]) -> dict[str, Any]:
    """One part file as numpy arrays; unreadable, mis-shaped or non-finite model inputs are
    refused naming the file and the column."""
    table = read_parquet(path, cols)
    try:
        data = table_to_numpy(table, info)
    except (ValueError, TypeError, pa.ArrowException) as err:
        raise InputError(path, f"malformed dataset part: {one_line(err)}") from None
    for k in _FLOAT:
        arr = np.asarray(data[k])
        if arr.dtype.kind not in "iuf":
            raise InputError(path, f"column {k!r} is not numeric")
        bad = int((~np.isfinite(arr.reshape(len(arr), -1))).any(axis=1).sum())
        if bad:
            raise InputError(path, f"column {k!r} has {bad} row(s) with NaN or inf")
    return data


class AnchorDataset(torch.utils.data.Dataset):
    """Map-style dataset of one split, held in memory as numpy arrays.

    Args:
        dataset_dir: a ``make-dataset`` output folder.
        split: ``train``, ``val`` or ``test``.
    """

    def __init__(self, dataset_dir: str | Path, split: str = "train") -> None:
        self.info = read_info(dataset_dir)
        files = split_files(dataset_dir, split)
        cols = [*_FLOAT, *_LONG, *_TEXT, "agents_mask", "frame_ref"]
        if files:
            parts = [_read_part(f, cols, self.info) for f in files]
            self.data = {
                k: np.concatenate([p[k] for p in parts]) if isinstance(parts[0][k], np.ndarray)
                else [x for p in parts for x in p[k]]
                for k in parts[0]
            }
            self._n = sum(len(p["anchor_id"]) for p in parts)
        else:
            self.data, self._n = {}, 0

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not 0 <= i < self._n:
            raise IndexError(i)
        d = self.data
        item: dict[str, Any] = {k: torch.from_numpy(np.array(d[k][i], np.float32)) for k in _FLOAT}
        item.update({k: torch.from_numpy(np.array(d[k][i], np.int64)) for k in _LONG})
        item["agents_mask"] = torch.from_numpy(np.array(d["agents_mask"][i], bool))
        item.update({k: str(d[k][i]) for k in _TEXT})
        ref = d["frame_ref"][i]
        item["frame_source"] = ref["source"] if ref else ""
        item["frame_sensor"] = ref["sensor"] if ref else ""
        item["frame_t_ns"] = int(ref["t_ns"]) if ref else -1
        return item
