"""A ``torch.utils.data.Dataset`` over one split of a dataset folder (the only torch import).

Each item is a dict: float tensors ``trajectory (T, 2)``, ``expert_future (T, 2)``,
``history (H, 2)``, ``path (P, 2)``, ``target_point (2,)``, ``target_point_next (2,)``,
``speed ()``, ``agents (max_agents, F)``, ``topn_weights (N,)``, ``anchor_dist ()``; long tensors
``anchor_id ()``, ``topn_ids (N,)``, ``command ()``; bool ``agents_mask (max_agents,)``; strings
``prompt``, ``answer``, ``kind``, ``sample_id``, ``log_id``; and ``frame_ref`` flattened to
``frame_source``, ``frame_sensor`` (empty strings) and ``frame_t_ns`` (-1) where there is none.

A dataset made with ``--images`` (an ``image`` column, ``info.json["images"]``) adds, unless
``images=False``: ``image`` uint8 ``(F, 3, H, W)`` RGB, ``F = 1 + history_frames`` frames
oldest first (the ``history_images``, then the row's own frame last), and ``image_valid`` bool
``(F,)``, False for a frame ``image_missing`` marks or that is black (the blank frame
``--on-missing-image blank`` stores). The encoded bytes stay in memory and each item decodes
its frames (:func:`anchortools.images.decode_image`), so a large dataset costs its JPEG bytes,
not its pixels.

``torch.utils.data.default_collate`` batches these as they are; :meth:`AnchorDataset.batch`
gives the same collated batch of a list of rows in one gather per column (no per-item tensors).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from anchortools.dataset.reader import read_info, split_files, table_to_numpy
from anchortools.errors import InputError, one_line
from anchortools.images import decode_image, resize
from anchortools.store import parquet_schema, read_parquet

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
#: A frame whose every pixel is at most this is black: a blank (missing) frame.
BLANK_MAX = 2


def _bytes_of(structs: pa.Array, path: Path, column: str) -> pa.Array:
    """The ``bytes`` field of an image-struct array as one ``large_binary`` array."""
    if not pa.types.is_struct(structs.type) or structs.type.get_field_index("bytes") < 0:
        raise InputError(path, f"column {column!r} is not an image (struct<bytes, path>)")
    data = pc.struct_field(structs, "bytes") if structs.null_count == 0 else None
    if data is None or data.null_count:
        raise InputError(path, f"column {column!r} has row(s) without image bytes")
    return data.cast(pa.large_binary())


def _read_images(path: Path, history_frames: int) -> tuple[pa.Array, pa.Array | None,
                                                           np.ndarray]:
    """One part's encoded frames: the rows' own (``image``), the history frames flattened
    (``history_images``, ``history_frames`` per row) and ``image_missing``."""
    cols = ["image", "image_missing"] + (["history_images"] if history_frames else [])
    table = read_parquet(path, cols)
    cur = _bytes_of(table.column("image").combine_chunks(), path, "image")
    missing = np.asarray(table.column("image_missing").fill_null(False)
                         .to_numpy(zero_copy_only=False), bool)
    hist = None
    if history_frames:
        col = table.column("history_images").combine_chunks()
        if not pa.types.is_list(col.type) and not pa.types.is_large_list(col.type):
            raise InputError(path, "column 'history_images' is not a list of images")
        lengths = pc.list_value_length(col).fill_null(0).to_numpy(zero_copy_only=False)
        if len(lengths) and (lengths != history_frames).any():
            raise InputError(path, f"column 'history_images' has rows without "
                             f"{history_frames} frames (info.json images.history_frames)")
        hist = _bytes_of(col.flatten(), path, "history_images")
    return cur, hist, missing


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
        images: items carry the camera frames where the dataset has them (``False``: neither
            read nor decoded, for a model that reads no images).
    """

    def __init__(self, dataset_dir: str | Path, split: str = "train",
                 images: bool = True) -> None:
        self.info = read_info(dataset_dir)
        self.where = f"{Path(dataset_dir) / split}"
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
        spec = self.info.get("images")
        #: frames per item (1 + history_frames); 0 where the items carry none
        self.num_frames = 0
        self.image_size: tuple[int, int] | None = None
        self._image: pa.Array | None = None
        self._history: pa.Array | None = None
        self._missing = np.zeros(0, bool)
        if images and isinstance(spec, dict) and files:
            if "image" not in parquet_schema(files[0]).names:
                raise InputError(files[0], "info.json has images, the part has no 'image' column")
            hf = int(spec.get("history_frames") or 0)
            size = spec.get("size") or [224, 224]
            self.image_size = (int(size[0]), int(size[1]))
            got = [_read_images(f, hf) for f in files]
            self._image = pa.concat_arrays([g[0] for g in got])
            hists = [g[1] for g in got if g[1] is not None]
            self._history = pa.concat_arrays(hists) if hf else None
            self._missing = np.concatenate([g[2] for g in got])
            self.num_frames = 1 + hf

    @property
    def has_images(self) -> bool:
        """The items carry ``image`` and ``image_valid``."""
        return self.num_frames > 0

    def _frame(self, data: bytes, i: int) -> np.ndarray:
        try:
            arr = decode_image(data)
        except ValueError as err:
            raise InputError(self.where, f"row {i} ({self.data['sample_id'][i]}): {err}"
                             ) from None
        size = self.image_size
        if size is not None and (arr.shape[1], arr.shape[0]) != size:
            arr = resize(arr, size)
        return arr

    def _images(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        assert self._image is not None
        hf = self.num_frames - 1
        raw = ([] if self._history is None else
               [self._history[i * hf + j].as_py() for j in range(hf)])
        raw.append(self._image[i].as_py())
        frames = [self._frame(b, i) for b in raw]
        valid = [bool(f.max(initial=0) > BLANK_MAX) for f in frames]
        valid[-1] = valid[-1] and not bool(self._missing[i])
        img = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()
        return img, torch.tensor(valid, dtype=torch.bool)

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
        if self.has_images:
            item["image"], item["image_valid"] = self._images(i)
        return item

    def batch(self, rows: list[int] | np.ndarray) -> dict[str, Any]:
        """The collated batch of ``rows``: what ``default_collate([self[i] for i in rows])``
        gives (the same keys, dtypes, shapes and values), gathered column by column."""
        idx = np.asarray(rows, dtype=np.int64).reshape(-1)
        if len(idx) == 0:
            raise ValueError("a batch needs at least one row")
        if idx.min() < 0 or idx.max() >= self._n:
            raise IndexError(f"rows outside [0, {self._n})")
        d = self.data
        out: dict[str, Any] = {k: torch.from_numpy(np.asarray(d[k])[idx].astype(np.float32))
                               for k in _FLOAT}
        out.update({k: torch.from_numpy(np.asarray(d[k])[idx].astype(np.int64)) for k in _LONG})
        out["agents_mask"] = torch.from_numpy(np.asarray(d["agents_mask"])[idx].astype(bool))
        out.update({k: [str(d[k][i]) for i in idx] for k in _TEXT})
        refs = [d["frame_ref"][i] for i in idx]
        out["frame_source"] = [r["source"] if r else "" for r in refs]
        out["frame_sensor"] = [r["sensor"] if r else "" for r in refs]
        out["frame_t_ns"] = torch.tensor([int(r["t_ns"]) if r else -1 for r in refs],
                                         dtype=torch.int64)
        if self.has_images:
            got = [self._images(int(i)) for i in idx]
            out["image"] = torch.stack([g[0] for g in got])
            out["image_valid"] = torch.stack([g[1] for g in got])
        return out
